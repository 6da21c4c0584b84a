"""``balarm train`` (= ``python -m agents.train``): train a stable-baselines3 agent on a BalArm env.

Each run directory holds:

* ``model.zip`` (final), ``vecnormalize.pkl`` (when normalising), ``config.yml`` (the resolved
  hyperparameters, env, seed and versions) and ``command.txt`` (the exact command line);
* ``monitor.csv`` (VecMonitor) and ``tb/`` (TensorBoard);
* ``best/best_model.zip`` (+ ``best/vecnormalize.pkl``): EvalCallback's best, chosen on evaluation seeds
  ``EVAL_SEED0 + k``, disjoint from the training seeds ``TRAIN_SEED0 + 1000 * seed + i`` and from the
  benchmark's held-out seeds (0, 1, ...);
* ``checkpoints/``: CheckpointCallback checkpoints, with the replay buffer for off-policy algorithms and
  the VecNormalize statistics;
* ``learning_curve.png``.

``--resume DIR`` continues from the newest checkpoint: the timestep count, the learning-rate schedule and
the TensorBoard curve carry on. Ctrl-C (SIGINT) saves a checkpoint before exiting.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ALGOS = ("ppo", "sac", "td3", "tqc")
HYPERPARAMS_DIR = Path(__file__).with_name("hyperparams")
TRAIN_SEED0 = 200_000
EVAL_SEED0 = 500_000
OFF_POLICY = ("sac", "td3", "tqc")


def algo_class(name: str):
    name = name.lower()
    if name in ("ppo", "sac", "td3"):
        import stable_baselines3 as sb3
        return getattr(sb3, name.upper())
    if name == "tqc":
        try:
            from sb3_contrib import TQC
        except ImportError as e:
            raise SystemExit("TQC needs sb3-contrib: pip install sb3-contrib") from e
        return TQC
    raise ValueError(f"unknown algorithm {name!r}; choose from {ALGOS}")


def load_hyperparams(algo: str, env_id: str, path: str | Path | None = None) -> dict:
    """The rl-zoo3 style entry of ``env_id`` in ``agents/hyperparams/<algo>.yml`` (or ``path``)."""
    path = Path(path) if path else HYPERPARAMS_DIR / f"{algo}.yml"
    if not path.exists():
        raise FileNotFoundError(f"hyperparameter file {path} not found")
    data = yaml.safe_load(path.read_text())
    if env_id not in data:
        raise KeyError(f"{path} has no entry for {env_id!r}; entries: {sorted(k for k in data if k != 'default')}")
    return dict(data[env_id])


def _linear(initial: float):
    def schedule(progress_remaining: float) -> float:
        return progress_remaining * initial
    return schedule


def resolve(hp: dict, n_envs_override: int | None):
    """Split a zoo entry into (algo kwargs, n_timesteps, n_envs, normalize kwargs or None)."""
    import torch.nn as nn  # noqa: F401  (used by policy_kwargs strings)
    hp = dict(hp)
    n_timesteps = int(float(hp.pop("n_timesteps", 1e5)))
    n_envs = int(hp.pop("n_envs", 1))
    if n_envs_override:
        n_envs = n_envs_override
    normalize = hp.pop("normalize", False)
    if isinstance(normalize, str):
        normalize = eval(normalize, {"__builtins__": {}}, {"True": True, "False": False})  # zoo format
    norm = (normalize if isinstance(normalize, dict) else {}) if normalize else None
    if "policy_kwargs" in hp and isinstance(hp["policy_kwargs"], str):
        hp["policy_kwargs"] = eval(hp["policy_kwargs"], {"__builtins__": {}}, {"dict": dict, "nn": nn})
    for key in ("learning_rate", "clip_range"):
        v = hp.get(key)
        if isinstance(v, str) and v.startswith("lin_"):
            hp[key] = _linear(float(v[4:]))
    noise_type = hp.pop("noise_type", None)
    noise_std = hp.pop("noise_std", 0.1)
    return hp, n_timesteps, n_envs, norm, (noise_type, noise_std)


def _make_vec(env_id, n_envs, env_kwargs, seed, monitor_path=None, residual=None, residual_scale=1.0):
    from stable_baselines3.common.vec_env import VecMonitor

    from balarm_env.integrations.sb3 import make_sb3_vec_env
    venv = make_sb3_vec_env(env_id, n_envs, env_kwargs)
    venv.seed(seed)
    venv = VecMonitor(venv, filename=str(monitor_path) if monitor_path else None,
                      info_keywords=("failure",) if monitor_path else ())
    if residual:
        from .residual import ResidualVecEnv
        venv = ResidualVecEnv(venv, residual, env_id, residual_scale)
    return venv


def _latest_checkpoint(run: Path):
    ck = run / "checkpoints"
    best = None
    for f in ck.glob("ckpt_*_steps.zip"):
        m = re.match(r"ckpt_(\d+)_steps\.zip", f.name)
        if m and (best is None or int(m.group(1)) > best[0]):
            best = (int(m.group(1)), f)
    if best is None:
        raise FileNotFoundError(f"no checkpoint found in {ck}; nothing to resume")
    return best


def save_checkpoint(model, run: Path, off_policy: bool) -> Path:
    ck = run / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    steps = model.num_timesteps
    path = ck / f"ckpt_{steps}_steps.zip"
    model.save(path)
    if off_policy and getattr(model, "replay_buffer", None) is not None:
        model.save_replay_buffer(ck / f"ckpt_replay_buffer_{steps}_steps.pkl")
    venv = model.get_vec_normalize_env()
    if venv is not None:
        venv.save(str(ck / f"ckpt_vecnormalize_{steps}_steps.pkl"))
    return path


def plot_learning_curve(run: Path, title: str) -> Path | None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4))
    mon = run / "monitor.csv"
    plotted = False
    if mon.exists():
        import csv
        with mon.open() as fh:
            lines = [ln for ln in fh if not ln.startswith("#")]
        rows = list(csv.DictReader(lines))
        if rows:
            r = np.array([float(x["r"]) for x in rows])
            ln = np.array([float(x["l"]) for x in rows])
            steps = np.cumsum(ln)
            ax.plot(steps, r, ".", alpha=0.3, ms=3, label="training episodes")
            k = max(1, len(r) // 20)
            if len(r) >= k:
                smooth = np.convolve(r, np.ones(k) / k, mode="valid")
                ax.plot(steps[k - 1:], smooth, label=f"training (mean of {k})")
            plotted = True
    ev = run / "best" / "evaluations.npz"
    if ev.exists():
        d = np.load(ev)
        ax.errorbar(d["timesteps"], d["results"].mean(axis=1), yerr=d["results"].std(axis=1), fmt="o-",
                    ms=3, label="evaluation (held-out eval seeds)")
        plotted = True
    if not plotted:
        plt.close(fig)
        return None
    ax.set_xlabel("timesteps")
    ax.set_ylabel("episode return")
    ax.set_yscale("symlog")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = run / "learning_curve.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="balarm train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algo", choices=ALGOS, default="sac")
    ap.add_argument("--env", default="BalArm-v0")
    ap.add_argument("--env-kwargs", default="{}", help="JSON object of env keyword arguments")
    ap.add_argument("--timesteps", type=int, default=None, help="total timesteps (default: the yml's n_timesteps)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-envs", type=int, default=None, help="number of envs (default: the yml's n_envs)")
    ap.add_argument("--out", default=None, help="run directory (default runs/<algo>/<env>_<seed>)")
    ap.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR from its last checkpoint")
    ap.add_argument("--hyperparams", default=None, help="yml file (default agents/hyperparams/<algo>.yml)")
    ap.add_argument("--eval-freq", type=int, default=10_000, help="evaluate every this many timesteps")
    ap.add_argument("--eval-episodes", type=int, default=5)
    ap.add_argument("--checkpoint-freq", type=int, default=20_000, help="checkpoint every this many timesteps")
    ap.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (1 suits 2 cores)")
    ap.add_argument("--residual", default=None, metavar="CONTROLLER",
                    help="learn a residual on top of this baselines controller (e.g. passive); see agents/residual.py")
    ap.add_argument("--residual-scale", type=float, default=1.0, help="scale of the learned residual action")
    ap.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return ap


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    import torch
    torch.set_num_threads(args.threads)
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback, EvalCallback
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecNormalize

    import balarm_env

    resume = Path(args.resume) if args.resume else None
    if resume:
        if not (resume / "config.yml").exists():
            raise SystemExit(f"balarm train: --resume {resume}: no config.yml there (not a run directory)")
        cfg = yaml.safe_load((resume / "config.yml").read_text())
        args.algo, args.env, args.seed = cfg["algo"], cfg["env_id"], cfg["seed"]
        env_kwargs = cfg["env_kwargs"]
        total = int(args.timesteps or cfg["n_timesteps"])
        args.residual, args.residual_scale = cfg.get("residual"), cfg.get("residual_scale", 1.0)
        run = resume
        hp_raw = cfg["hyperparams"]
        n_envs_cli = cfg["n_envs"]
    else:
        try:
            env_kwargs = json.loads(args.env_kwargs)
        except json.JSONDecodeError as e:
            raise SystemExit(f"balarm train: --env-kwargs is not valid JSON: {e}")
        if args.env not in balarm_env.ENV_IDS:
            raise SystemExit(f"balarm train: unknown env {args.env!r}; choose from {list(balarm_env.ENV_IDS)}")
        hp_raw = load_hyperparams(args.algo, args.env, args.hyperparams)
        run = Path(args.out or f"runs/{args.algo}/{args.env}_{args.seed}")
        total = None
        n_envs_cli = args.n_envs
    hp, n_timesteps, n_envs, norm, (noise_type, noise_std) = resolve(hp_raw, n_envs_cli)
    total = total or int(args.timesteps or n_timesteps)
    if "learning_starts" in hp and hp["learning_starts"] >= total:  # tiny budgets (smoke runs) still learn
        hp["learning_starts"] = total // 2
    run.mkdir(parents=True, exist_ok=True)
    set_random_seed(args.seed)
    cls = algo_class(args.algo)
    train_seed = TRAIN_SEED0 + 1000 * args.seed
    venv = _make_vec(args.env, n_envs, env_kwargs, train_seed, run / "monitor.csv", args.residual,
                     args.residual_scale)
    eval_env = _make_vec(args.env, args.eval_episodes, env_kwargs, EVAL_SEED0, None, args.residual,
                         args.residual_scale)
    if norm is not None:
        venv = VecNormalize(venv, gamma=hp.get("gamma", 0.99), **norm)
        eval_env = VecNormalize(eval_env, training=False, norm_reward=False, **{k: v for k, v in norm.items()
                                                                               if k != "norm_reward"})
    if noise_type:
        from stable_baselines3.common.noise import NormalActionNoise
        n_act = venv.action_space.shape[0]
        hp["action_noise"] = NormalActionNoise(np.zeros(n_act), noise_std * np.ones(n_act))

    off = args.algo in OFF_POLICY
    if resume:
        steps, ck = _latest_checkpoint(run)
        vn = run / "checkpoints" / f"ckpt_vecnormalize_{steps}_steps.pkl"
        if norm is not None and vn.exists():
            venv = VecNormalize.load(str(vn), venv.venv)
        model = cls.load(ck, env=venv, device="cpu", tensorboard_log=str(run / "tb"))
        rb = run / "checkpoints" / f"ckpt_replay_buffer_{steps}_steps.pkl"
        if off and rb.exists():
            model.load_replay_buffer(rb)
        print(f"resuming {run} from {ck.name} ({model.num_timesteps} of {total} timesteps)")
    else:
        model = cls(env=venv, seed=args.seed, device="cpu", tensorboard_log=str(run / "tb"), verbose=0, **hp)
        config = {"algo": args.algo, "env_id": args.env, "env_kwargs": env_kwargs, "seed": args.seed,
                  "n_envs": n_envs, "n_timesteps": total, "hyperparams": hp_raw, "normalize": norm is not None,
                  "train_seed0": train_seed, "eval_seed0": EVAL_SEED0, "threads": args.threads,
                  "residual": args.residual, "residual_scale": args.residual_scale,
                  "versions": _versions()}
        (run / "config.yml").write_text(yaml.safe_dump(config, sort_keys=False))
    with (run / "command.txt").open("a") as fh:
        fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')}  balarm train {shlex.join(argv)}\n")

    per_env = max(1, n_envs)
    on_best = _SaveVecNormalize(run / "best" / "vecnormalize.pkl") if norm is not None else None
    eval_cb = _SeededEval(eval_env, EVAL_SEED0, callback_on_new_best=on_best,
                          best_model_save_path=str(run / "best"), log_path=str(run / "best"),
                          eval_freq=max(1, args.eval_freq // per_env), n_eval_episodes=args.eval_episodes,
                          deterministic=True, verbose=0)
    ck_cb = CheckpointCallback(save_freq=max(1, args.checkpoint_freq // per_env), save_path=str(run / "checkpoints"),
                               name_prefix="ckpt", save_replay_buffer=off, save_vecnormalize=norm is not None)
    remaining = total - model.num_timesteps
    t0 = time.perf_counter()
    interrupted = False
    if remaining > 0:
        try:
            model.learn(remaining, callback=CallbackList([ck_cb, eval_cb]), reset_num_timesteps=resume is None,
                        tb_log_name="run", progress_bar=not args.no_progress)
        except KeyboardInterrupt:
            interrupted = True
            path = save_checkpoint(model, run, off)
            print(f"\ninterrupted at {model.num_timesteps} timesteps; checkpoint saved to {path}; "
                  f"continue with: balarm train --resume {run}")
    wall = time.perf_counter() - t0
    if not interrupted:
        save_checkpoint(model, run, off)
        model.save(run / "model.zip")
        if norm is not None:
            model.get_vec_normalize_env().save(str(run / "vecnormalize.pkl"))
    with (run / "timing.json").open("a") as fh:
        fh.write(json.dumps({"timesteps": int(model.num_timesteps), "wall_s": round(wall, 1),
                             "interrupted": interrupted}) + "\n")
    plot_learning_curve(run, f"{args.algo.upper()} on {args.env}")
    venv.close()
    eval_env.close()
    print(f"{'stopped' if interrupted else 'done'}: {model.num_timesteps} timesteps in {wall:.0f} s -> {run}")
    return 130 if interrupted else 0


def _versions() -> dict:
    import gymnasium
    import stable_baselines3
    import torch

    import balarm_env
    return {"python": platform.python_version(), "balarm_env": balarm_env.__version__,
            "stable_baselines3": stable_baselines3.__version__, "gymnasium": gymnasium.__version__,
            "torch": str(torch.__version__)}


from stable_baselines3.common.callbacks import BaseCallback, EvalCallback  # noqa: E402


class _SaveVecNormalize(BaseCallback):
    """Saves the VecNormalize statistics next to a new best model, so the two always match."""

    def __init__(self, path: Path):
        super().__init__()
        self.path = path

    def _on_step(self) -> bool:
        vn = self.model.get_vec_normalize_env()
        if vn is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            vn.save(str(self.path))
        return True


class _SeededEval(EvalCallback):
    """EvalCallback that reseeds its env before every evaluation, so each one scores the same tasks."""

    def __init__(self, eval_env, seed: int, **kw):
        super().__init__(eval_env, **kw)
        self._eval_seed = seed

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.eval_env.seed(self._eval_seed)
        return super()._on_step()


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    raise SystemExit(main())

"""``python -m agents.distill``: DAgger from the ``mpc-oracle`` teacher into a plain stable-baselines3 policy.

The student is an SB3 ``PPO`` ``MlpPolicy`` that acts from the observation only (normalised by fixed
VecNormalize statistics); the teacher is the MPC that knows the true task (``baselines.mpc.MPCOracle``):
training may use what testing may not. Round 0 rolls out the teacher and records its actions (behaviour
cloning); every later round rolls out a mixture (the teacher's action with probability ``beta``, else the
student's, ``beta`` halving each round) and labels *every visited state* with the teacher's action, so the
student learns to recover from its own mistakes (DAgger). After each round the student is fitted to all
labels so far (mean squared error of its Gaussian's mean to the teacher's action).

A run directory (outside the work tree, e.g. ``~/runs/dagger_random``) holds ``data.npz`` (every label),
``model.zip`` + ``vecnormalize.pkl`` + ``config.yml`` (loadable by ``PPO.load`` / ``VecNormalize.load``,
the harness, and ``balarm train --resume``-free fine-tuning), ``progress.json`` (one line per round:
labels, the student's fit, its held-out evaluation score) and ``command.txt``. ``best/`` holds the round
with the best held-out score (``--best-by``; SB3 EvalCallback's layout, which ``agents.ship`` ships; the
evaluation seeds are the harness's EVAL_SEED0 + k, disjoint from the benchmark's). A round is committed as
one step (``runguard.Commit``): a kill at any moment leaves it complete in every file or absent from all of
them, so ``--resume`` continues after the last complete round and never duplicates labels or drops a round.
The run directory is locked while in use; an existing one is refused without ``--resume`` (``--move-aside``
renames it). SIGINT and SIGTERM stop the workers at once and exit 130 or 143 with one line saying which
rounds are saved.

    python -m agents.distill --env BalArmRandom-v0 --rounds 8 --episodes 10 --out ~/runs/dagger_random
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from . import runguard
from ._args import json_object, nonneg_int, pos_int
from .checkpoints import _atomic_write
from .runguard import RunDirError, Stop, exit_code, os_error_line
from .experiment import EVAL_SEED0, TRAIN_SEED0

__all__ = ["collect", "collect_parallel", "fit", "make_student", "main"]


def make_student(env, net_width: int = 128, seed: int = 0, log_std_init: float = -2.0):
    """A fresh PPO with a tanh MLP policy (what PPO fine-tuning starts from), on ``env``."""
    import torch.nn as nn
    from stable_baselines3 import PPO
    return PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0, n_steps=1024, batch_size=256,
               policy_kwargs=dict(net_arch=dict(pi=[net_width, net_width], vf=[net_width, net_width]),
                                  activation_fn=nn.Tanh, log_std_init=log_std_init, ortho_init=False))


def _normalizer(env_id: str, obs: np.ndarray, clip_obs: float = 10.0, env_kwargs: dict | None = None):
    """VecNormalize with statistics fixed from ``obs`` (observations only; rewards are not normalised)."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    vn = VecNormalize(DummyVecEnv([lambda: gym.make(env_id, **(env_kwargs or {}))]), norm_obs=True, norm_reward=False,
                      clip_obs=clip_obs)
    vn.obs_rms.mean = obs.mean(axis=0).astype(np.float64)
    vn.obs_rms.var = obs.var(axis=0).astype(np.float64) + 1e-8
    vn.obs_rms.count = float(len(obs))
    vn.training = False
    return vn


def collect(env_id: str, seeds, beta: float, rng_key, student=None, normalize=None,
            teacher_kwargs: dict | None = None, max_steps: int | None = None, log=print,
            teacher: str = "mpc-oracle", noise: float = 0.0, env_kwargs: dict | None = None):
    """Roll out one episode per seed and label every visited state with the teacher's action.

    The executed action is the teacher's with probability ``beta`` (each step), else the student's
    (deterministic, on normalised observations). A teacher's executed action gets Gaussian noise of a
    standard deviation drawn per episode from [0, ``noise``] (DART: the teacher shows how it recovers
    from the perturbed states a student will reach; the label stays its clean action). Random draws come
    from ``np.random.default_rng([*rng_key, seed])``, so an episode is the same whichever worker runs it.
    Returns (observations, teacher actions, per-episode returns of the executed mixture).
    """
    import gymnasium as gym

    import balarm_env  # noqa: F401
    from baselines import make_controller
    env = gym.make(env_id, **(env_kwargs or {}))
    obs_l, act_l, rets = [], [], []
    for seed in seeds:
        rng = np.random.default_rng([*rng_key, int(seed)])
        sigma = noise * rng.random()
        expert = make_controller(teacher, env_id, **(teacher_kwargs or {}))
        if callable(getattr(expert, "bind", None)):
            expert.bind(env)
        obs, _ = env.reset(seed=int(seed))
        state, start, ret, n = None, True, 0.0, 0
        while True:
            a_t, state = expert.predict(obs, state=state, episode_start=np.array([start]))
            start = False
            obs_l.append(obs)
            act_l.append(np.asarray(a_t, np.float32))
            if student is not None and rng.random() >= beta:
                a, _ = student.predict(normalize.normalize_obs(obs[None]), deterministic=True)
                a = a[0]
            else:
                a = np.clip(a_t + sigma * rng.standard_normal(a_t.shape), -1.0, 1.0).astype(np.float32)
            obs, r, te, tr, _ = env.step(a)
            ret += r
            n += 1
            if te or tr or (max_steps is not None and n >= max_steps):
                break
        rets.append(ret)
        log(f"  seed {seed}: {n} steps, return {ret:.1f}" + (" (terminated)" if te else ""))
    env.close()
    return np.array(obs_l, np.float32), np.array(act_l, np.float32), rets


def load_normalize(run: Path, env_id: str, env_kwargs: dict):
    """The frozen VecNormalize statistics saved in ``run``."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import balarm_env  # noqa: F401
    normalize = VecNormalize.load(str(run / "vecnormalize.pkl"), DummyVecEnv([lambda: gym.make(env_id, **env_kwargs)]))
    normalize.training = False
    return normalize


def held_out_score(policy_dir: Path, env_id: str, episodes: int) -> dict:
    """The saved policy's mean return, RMS pitch, max bounce and failures on the evaluation seeds EVAL_SEED0 + k."""
    from balarm_env.evaluation import evaluate

    from .policy import load_policy
    res = evaluate(load_policy(policy_dir), env_id, episodes, EVAL_SEED0)
    return {m: res["aggregate"][m]["mean"] for m in ("return", "rms_pitch", "max_abs_bounce", "failures")}


def _load_student(run: Path, env_id: str, env_kwargs: dict, env=None):
    """The student saved in ``run`` and its frozen VecNormalize statistics (``env``: the model's env, if any)."""
    from stable_baselines3 import PPO
    return PPO.load(run / "model.zip", env=env, device="cpu"), load_normalize(run, env_id, env_kwargs)


def _exit_with_parent(parent: int) -> None:
    """In a collecting worker: exit as soon as the distill process ``parent`` that spawned it is gone (a
    SIGTERM or a kill of that process alone would otherwise leave the workers labelling a round nobody will
    save). ``parent`` comes from that process, not from ``os.getppid()`` here: the worker may start after it
    has died."""
    import threading

    def watch():
        while os.getppid() == parent:
            time.sleep(0.2)
        os._exit(1)
    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _collect_worker(job: dict):
    """One worker process's share of a round (spawned: it loads the student from the run directory)."""
    import torch
    torch.set_num_threads(1)
    student = normalize = None
    if job["run"] is not None:
        student, normalize = _load_student(Path(job["run"]), job["env_id"], job["env_kwargs"])
    lines = []
    out = collect(job["env_id"], job["seeds"], job["beta"], job["rng_key"], student, normalize,
                  job["teacher_kwargs"], job["max_steps"], lines.append, job["teacher"], job["noise"],
                  job["env_kwargs"])
    return out, lines


class worker_pool:
    """A spawned ``ProcessPoolExecutor`` of ``n`` workers that exit with this process; leaving the block by
    an exception (a stop, a failed job) terminates the workers at once instead of waiting for their jobs."""

    def __init__(self, n: int) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        self.pool = ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"), initializer=_exit_with_parent,
                                        initargs=(os.getpid(),))

    def __enter__(self):
        return self.pool

    def __exit__(self, kind, exc, tb) -> None:
        if kind is None:
            self.pool.shutdown(wait=True)
            return
        procs = list(getattr(self.pool, "_processes", {}).values())
        for proc in procs:
            if proc.is_alive():
                proc.terminate()
        self.pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.join(5)


def collect_parallel(workers: int, env_id: str, seeds, beta: float, rng_key, run: Path | None, model, normalize,
                     teacher_kwargs: dict, max_steps, teacher: str, noise: float, env_kwargs: dict | None = None):
    """:func:`collect` over ``seeds``, split across ``workers`` spawned processes (one: in this process).
    The student (if any) is the one saved in ``run``; results come back in the order of ``seeds``."""
    seeds = [int(s) for s in seeds]
    if workers <= 1 or len(seeds) < 2:
        return collect(env_id, seeds, beta, rng_key, model, normalize, teacher_kwargs, max_steps,
                       teacher=teacher, noise=noise, env_kwargs=env_kwargs)
    chunks = [c.tolist() for c in np.array_split(np.array(seeds), min(workers, len(seeds)))]
    jobs = [dict(env_id=env_id, seeds=c, beta=beta, rng_key=list(rng_key), run=None if model is None else str(run),
                 teacher_kwargs=teacher_kwargs, max_steps=max_steps, teacher=teacher, noise=noise,
                 env_kwargs=dict(env_kwargs or {})) for c in chunks]
    with worker_pool(len(jobs)) as pool:
        results = list(pool.map(_collect_worker, jobs))
    obs, acts, rets = [], [], []
    for (o, a, r), lines in results:
        obs.append(o)
        acts.append(a)
        rets += r
        for ln in lines:
            print(ln)
    return np.concatenate(obs), np.concatenate(acts), rets


def fit(model, normalize, obs: np.ndarray, acts: np.ndarray, epochs: int = 30, batch: int = 256,
        lr: float = 1e-3, seed: int = 0) -> float:
    """Fit the policy's action mean to the teacher's actions (MSE, Adam); returns the final mean loss."""
    import torch as th
    policy = model.policy
    x = th.as_tensor(normalize.normalize_obs(obs), dtype=th.float32)
    y = th.as_tensor(acts, dtype=th.float32)
    params = (list(policy.mlp_extractor.policy_net.parameters()) + list(policy.action_net.parameters())
              + list(policy.features_extractor.parameters()))
    opt = th.optim.Adam(params, lr=lr)
    gen = th.Generator().manual_seed(seed)
    loss_mean = float("nan")
    policy.set_training_mode(True)
    for _ in range(epochs):
        perm = th.randperm(len(x), generator=gen)
        total = 0.0
        for k in range(0, len(x), batch):
            idx = perm[k:k + batch]
            features = policy.extract_features(x[idx])
            latent_pi = policy.mlp_extractor.forward_actor(features)
            mean = policy.action_net(latent_pi)
            loss = th.mean((mean - y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        loss_mean = total / len(x)
    policy.set_training_mode(False)
    return loss_mean


def _stage(commit: runguard.Commit, model, normalize, obs, acts, config: dict) -> None:
    """Data, model, statistics and config of a round, written into the round's commit."""
    with open(commit.path("data.npz"), "wb") as fh:
        np.savez(fh, obs=obs, acts=acts)
    normalize.save(str(commit.path("vecnormalize.pkl")))
    with open(commit.path("model.zip"), "wb") as fh:
        model.save(fh)
    commit.write_text("config.yml", yaml.safe_dump(config, sort_keys=False))


def references(env_id: str, episodes: int, env_kwargs: dict | None = None) -> dict:
    """RMS pitch and return of pi-hydraulic and the mpc-oracle teacher on the rounds' evaluation seeds."""
    from balarm_env.evaluation import evaluate

    from .policy import resolve_policy
    out = {}
    for name in ("pi-hydraulic", "mpc-oracle"):
        res = evaluate(resolve_policy(name, env_id), env_id, episodes, EVAL_SEED0, env_kwargs)
        out[name] = {**{m: res["aggregate"][m]["mean"] for m in ("return", "rms_pitch")}, "episodes": episodes}
    return out


def _write_references(run: Path, env_id: str, episodes: int) -> None:
    """``reference.json`` (:func:`references`), once per run directory."""
    if not (run / "reference.json").exists():
        _atomic_write(run / "reference.json", lambda p: Path(p).write_text(json.dumps(
            references(env_id, episodes), indent=1)))


def read_progress(progress: Path) -> list[dict]:
    """The rounds recorded in a run's ``progress.json`` (one JSON object per line; none if it is missing)."""
    return [json.loads(x) for x in progress.read_text().splitlines() if x.strip()] if progress.exists() else []


def plot_progress(run: Path, extra: dict | None = None, title: str | None = None) -> Path | None:
    """``learning_curve.png``: the student's held-out return and RMS pitch after each round, against the
    teacher labels so far (environment steps) and against wall time, with pi-hydraulic and the teacher.
    ``extra`` (``label``, ``labels``, ``wall_s``, ``eval``) adds one more policy's point, e.g. an ensemble;
    ``title`` names the run (default: its directory's name)."""
    lines = [ln for ln in read_progress(run / "progress.json") if ln.get("eval")]
    if not lines:
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ref_path = run / "reference.json"
    refs = json.loads(ref_path.read_text()) if ref_path.exists() else {}
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5), sharey="row")
    # rounds scored on different numbers of held-out episodes (a resumed run) are separate series
    groups = {}
    for ln in lines:
        groups.setdefault(ln.get("eval_episodes"), []).append(ln)
    xs = {"teacher labels (environment steps)": lambda ln: ln["labels"],
          "wall time [min]": lambda ln: ln["wall_s"] / 60}
    ys = {"held-out return": lambda ev: ev["return"], "held-out RMS pitch [mrad]": lambda ev: 1e3 * ev["rms_pitch"]}
    for j, (xl, fx) in enumerate(xs.items()):
        for i, (yl, fy) in enumerate(ys.items()):
            ax = axes[i, j]
            for n, g in groups.items():
                ax.plot([fx(ln) for ln in g], [fy(ln["eval"]) for ln in g], "o-", ms=4,
                        label="student after each round" + (f" ({n} episodes)" if n else ""))
            if extra is not None:
                ax.plot([fx(extra)], [fy(extra["eval"])], "*", ms=13, color="tab:purple", label=extra["label"])
            for (name, r), c in zip(refs.items(), ("tab:red", "tab:green")):
                ax.axhline(fy(r), color=c, ls="--", lw=1,
                           label=name + (f" ({r['episodes']} episodes)" if r.get("episodes") else ""))
            ax.set_xlabel(xl)
            ax.set_ylabel(yl)
            ax.grid(alpha=0.3)
    axes[0, 0].set_yscale("symlog")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"DAgger from the mpc-oracle into a PPO MLP policy: {title or run.name} (held-out seeds "
                 f"{EVAL_SEED0}…)", fontsize=10)
    fig.tight_layout()
    out = run / "learning_curve.png"
    _atomic_write(out, lambda p: fig.savefig(p, dpi=100, format="png"))
    plt.close(fig)
    return out


def _best_score(progress: Path, key: str, episodes: int) -> float | None:
    """The best held-out score so far (lower rms_pitch or higher return, as ``key`` says) over rounds scored on
    the same ``episodes`` evaluation episodes (a resumed run with another ``--eval-episodes`` starts its best
    afresh: means over different seed sets do not compare), or None."""
    vals = [ln["eval"][key] for ln in read_progress(progress) if ln.get("eval") and ln.get("eval_episodes") == episodes]
    if not vals:
        return None
    return min(vals) if key == "rms_pitch" else max(vals)


def _is_better(score: float, best: float | None, key: str) -> bool:
    return best is None or (score < best if key == "rms_pitch" else score > best)


def _stage_best(commit: runguard.Commit) -> None:
    """The round being committed also becomes ``best/`` (the layout of SB3's EvalCallback, which agents.ship reads)."""
    import shutil
    for src, dst in (("model.zip", "best/best_model.zip"), ("vecnormalize.pkl", "best/vecnormalize.pkl")):
        shutil.copyfile(commit.path(src), commit.path(dst))


def _last_wall(progress: Path) -> float:
    """Wall time of the last complete round (a resumed run's clock goes on from there)."""
    lines = read_progress(progress)
    return float(lines[-1]["wall_s"]) if lines else 0.0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m agents.distill", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="BalArmRandom-v0")
    ap.add_argument("--out", required=True, help="run directory (keep it outside the work tree)")
    ap.add_argument("--rounds", type=pos_int, default=8, help="DAgger rounds after the behaviour-cloning round 0")
    ap.add_argument("--episodes", type=pos_int, default=10, help="teacher-labelled episodes per round")
    ap.add_argument("--bc-episodes", type=pos_int, default=20, help="teacher episodes of round 0")
    ap.add_argument("--beta0", type=float, default=0.5, help="teacher share of the actions in round 1 (halves each round)")
    ap.add_argument("--max-steps", type=pos_int, default=None, help="cut episodes (smoke tests)")
    ap.add_argument("--epochs", type=pos_int, default=30)
    ap.add_argument("--net-width", type=pos_int, default=128)
    ap.add_argument("--eval-episodes", type=nonneg_int, default=5, help="held-out evaluation episodes per round")
    ap.add_argument("--best-by", choices=("return", "rms_pitch"), default="return",
                    help="the held-out score that picks the round kept in best/ (what agents.ship ships)")
    ap.add_argument("--teacher", default="mpc-oracle", choices=("mpc-oracle", "mpc"),
                    help="the expert: the MPC that knows the task (default) or the sensor-only one")
    ap.add_argument("--teacher-kwargs", type=json_object, default="{}",
                    help="JSON object of the teacher's options (e.g. horizon)")
    ap.add_argument("--env-kwargs", type=json_object, default="{}",
                    help='JSON object of env keywords, e.g. \'{"observe_action": true}\' (the student then sees its '
                         'own last action)')
    ap.add_argument("--noise", type=float, default=0.0,
                    help="DART: the teacher's executed actions get Gaussian noise, its std drawn per episode from "
                         "[0, NOISE] (labels stay clean)")
    ap.add_argument("--label-iterations", type=pos_int, default=None,
                    help="the teacher's iLQR iterations per step in the DAgger rounds (the student's states are "
                         "off the teacher's warm start; default: the teacher's own setting)")
    ap.add_argument("--workers", type=pos_int, default=1, help="processes that collect a round's episodes")
    ap.add_argument("--batch-size", type=pos_int, default=256)
    ap.add_argument("--seed", type=nonneg_int, default=0)
    ap.add_argument("--threads", type=pos_int, default=1)
    ap.add_argument("--resume", action="store_true", help="continue the run in --out after its last round")
    ap.add_argument("--move-aside", action="store_true",
                    help="if --out already holds a run, rename it to <out>.old-<time> first (nothing is deleted)")
    ap.add_argument("--plot-only", action="store_true",
                    help="only (re)draw --out's learning_curve.png (computing reference.json if missing)")
    return ap


def main(argv=None) -> int:
    """0 done, 130/143 stopped by SIGINT/SIGTERM, 2 a refused request, 1 a filesystem fault."""
    guard = runguard.install()
    state = {"saved": "nothing was saved"}
    try:
        return _main(argv, state)
    except Stop as e:
        print(f"\n{e}: stopped; {state['saved']}", flush=True)
        return exit_code(e.signum)
    except (RunDirError, ValueError) as e:
        print(f"agents.distill: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"agents.distill: error: {os_error_line(e)}", file=sys.stderr)
        return 1
    finally:
        guard.restore()


def _main(argv, state: dict) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    teacher_kwargs, env_kwargs = args.teacher_kwargs, args.env_kwargs
    if not 0.0 <= args.noise <= 1.0:
        raise ValueError(f"--noise must be in [0, 1] (a std of normalised actions), got {args.noise}")
    run = Path(args.out).expanduser()
    if args.plot_only:
        if not (run / "progress.json").exists():
            raise ValueError(f"{run} has no progress.json (not a distill run directory)")
    import gymnasium as gym
    import torch
    torch.set_num_threads(args.threads)

    import balarm_env  # noqa: F401
    resume = args.resume or args.plot_only
    lock = runguard.open_run_dir(run, resume=resume and run.exists(), move_aside=args.move_aside,
                                 what="distill run", resume_hint="--resume")
    try:
        runguard.recover(run)
        runguard.remove_stale_tmp(run)
        if args.plot_only:
            _write_references(run, args.env, args.eval_episodes or 5)
            print(plot_progress(run))
            return 0
        return _rounds(args, argv, run, env_kwargs, teacher_kwargs, state, gym)
    finally:
        lock.release()


def _rounds(args, argv, run: Path, env_kwargs: dict, teacher_kwargs: dict, state: dict, gym) -> int:
    with (run / "command.txt").open("a") as fh:
        fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')}  python -m agents.distill {shlex.join(argv)}\n")
    env = gym.make(args.env, **env_kwargs)
    seed0 = TRAIN_SEED0 + 1000 * args.seed
    progress = run / "progress.json"
    if args.resume and (run / "config.yml").exists():
        cfg = yaml.safe_load((run / "config.yml").read_text())
        d = np.load(run / "data.npz")
        obs, acts = d["obs"], d["acts"]
        model, normalize = _load_student(run, args.env, env_kwargs, env)
        first = int(cfg["distill"]["rounds_done"])
        print(f"resuming {run} after round {first - 1} ({len(obs)} labels)")
        state["saved"] = f"rounds 0-{first - 1} are saved in {run}; continue with --resume"
    else:
        first = 0
        obs = acts = normalize = None
        model = None
    if args.eval_episodes:
        _write_references(run, args.env, args.eval_episodes)
    wall0 = time.perf_counter() - (_last_wall(progress) if first else 0.0)
    best = _best_score(progress, args.best_by, args.eval_episodes) if first else None
    for k in range(first, args.rounds + 1):
        t0 = time.perf_counter()
        n_ep = args.bc_episodes if k == 0 else args.episodes
        beta = 1.0 if k == 0 else args.beta0 * 0.5 ** (k - 1)
        seeds = seed0 + 10_000 * k + np.arange(n_ep)
        label_kwargs = dict(teacher_kwargs)
        if k > 0 and args.label_iterations is not None:
            label_kwargs["iterations"] = args.label_iterations
        print(f"round {k}: {n_ep} episodes, teacher share beta = {beta:.3g}", flush=True)
        runguard.point(f"collect-{k}")
        o, a, rets = collect_parallel(args.workers, args.env, seeds, beta, (args.seed, k), run, model, normalize,
                                      label_kwargs, args.max_steps, args.teacher, args.noise, env_kwargs)
        obs_k = o if obs is None else np.concatenate([obs, o])
        acts_k = a if acts is None else np.concatenate([acts, a])
        norm_k = normalize
        if k == 0:
            norm_k = _normalizer(args.env, obs_k, env_kwargs=env_kwargs)
            model = make_student(env, args.net_width, args.seed)
        loss = fit(model, norm_k, obs_k, acts_k, epochs=args.epochs, batch=args.batch_size, seed=args.seed + k)
        config = {"algo": "ppo", "env_id": args.env, "env_kwargs": env_kwargs, "seed": args.seed, "normalize": True,
                  "residual": None, "distill": {"teacher": args.teacher, "teacher_kwargs": teacher_kwargs,
                                                "rounds_done": k + 1, "labels": int(len(obs_k)),
                                                "train_seed0": seed0, "net_width": args.net_width,
                                                "noise": args.noise, "label_iterations": args.label_iterations}}
        commit = runguard.Commit(run, f"round-{k}")
        _stage(commit, model, norm_k, obs_k, acts_k, config)
        score = None
        if args.eval_episodes:
            score = held_out_score(commit.staging, args.env, args.eval_episodes)
        is_best = score is not None and _is_better(score[args.best_by], best, args.best_by)
        if is_best:
            _stage_best(commit)
        line = {"round": k, "beta": beta, "labels": int(len(obs_k)), "fit_mse": loss,
                "eval_episodes": args.eval_episodes, "rollout_return_mean": float(np.mean(rets)), "eval": score,
                "best": is_best, "round_s": round(time.perf_counter() - t0, 1),
                "wall_s": round(time.perf_counter() - wall0, 1)}
        commit.write_text("progress.json", (progress.read_text() if progress.exists() else "") + json.dumps(line) + "\n")
        commit.write_text("timing.json", json.dumps({"labels": int(len(obs_k)), "rounds_done": k + 1,
                                                     "wall_s": line["wall_s"]}))
        with runguard.critical():
            commit.apply()      # the round is saved in every file, or (a kill before this) in none
            obs, acts, normalize = obs_k, acts_k, norm_k
            if is_best:
                best = score[args.best_by]
            state["saved"] = f"rounds 0-{k} are saved in {run}; continue with --resume"
        print(json.dumps(line), flush=True)
        plot_progress(run)
    env.close()
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    raise SystemExit(main())

"""``balarm train`` (= ``python -m agents.train``): train a stable-baselines3 agent on a BalArm env.

Each run directory holds:

* ``model.zip`` (final), ``vecnormalize.pkl`` (when normalising), ``config.yml`` (the resolved
  hyperparameters, env, seed and versions) and ``command.txt`` (the exact command line);
* ``monitor.csv`` (VecMonitor) and ``tb/`` (TensorBoard);
* ``best/best_model.zip`` (+ ``best/vecnormalize.pkl``): EvalCallback's best, chosen on evaluation seeds
  ``EVAL_SEED0 + k``, disjoint from the training seeds ``TRAIN_SEED0 + 1000 * seed + i`` and from the
  benchmark's held-out seeds (0, 1, ...);
* ``checkpoints/``: the newest ``--keep-checkpoints`` checkpoints (model and VecNormalize statistics; the
  newest also keeps the replay buffer of off-policy algorithms);
* ``learning_curve.png``.

``--resume DIR`` continues from the newest *complete* checkpoint (agents/checkpoints.py: every file is
written atomically; a checkpoint that is incomplete or does not load is skipped, saying why): the timestep
count, the learning-rate schedule, the TensorBoard curve, ``monitor.csv`` (appended), the evaluation
history and best score (``best/evaluations.npz``), and the evaluation/checkpoint settings of
``config.yml`` all carry on; ``monitor.csv`` is cut back to the checkpoint (a kill after it replays
nothing), and an evaluation that fell due after the checkpoint is done again. A checkpoint is a set of pickles,
which can run any code their author put in them: a run directory that only you can write resumes without a
word; one that someone else could have written into (another user's, or writable by others) is refused unless
``--trust`` is given, and then loads after one warning line (docs/security.md).

A stop at any moment (SIGINT, Ctrl-C, or SIGTERM, a scheduler's) exits promptly with 130 or 143 and one line
saying what was saved: a checkpoint when it comes during training; a checkpoint or the final save under way
is finished first. The run directory is locked while the run uses it, an existing one is refused without
``--resume`` (``--move-aside`` renames it), and a filesystem fault (read-only, full) is one line naming the
path (agents/runguard.py).
"""
from __future__ import annotations

import argparse
import io
import json
import os
import platform
import shlex
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import yaml

from . import runguard
from ._args import nonneg_int, pos_int
from .checkpoints import Checkpoint, atomic_save, atomic_write, cut_monitor, load_newest_complete, save_checkpoint
from .experiment import (
    ALGOS,
    EVAL_SEED0,
    OFF_POLICY,
    TRAIN_SEED0,
    Setup,
    algo_class,
    load_hyperparams,
    make_envs,
    make_model,
    resolve,
)
from .runguard import RunDirError, Stop, exit_code

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.vec_env import VecEnv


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


# schedule settings: saved in config.yml, so a resumed run keeps them unless the command line says otherwise
SCHEDULE_DEFAULTS = {"eval_freq": 10_000, "eval_episodes": 5, "checkpoint_freq": 20_000, "keep_checkpoints": 3}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="balarm train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algo", choices=ALGOS, default="sac")
    ap.add_argument("--env", default="BalArm-v1")
    ap.add_argument("--env-kwargs", default="{}", help="JSON object of env keyword arguments")
    ap.add_argument("--timesteps", type=pos_int, default=None, help="total timesteps (default: the yml's n_timesteps)")
    ap.add_argument("--seed", type=nonneg_int, default=0)
    ap.add_argument("--n-envs", type=pos_int, default=None, help="number of envs (default: the yml's n_envs)")
    ap.add_argument("--out", default=None, help="run directory (default runs/<algo>/<env>_<seed>)")
    ap.add_argument("--resume", default=None, metavar="DIR",
                    help="continue the run in DIR from its newest complete checkpoint")
    ap.add_argument("--move-aside", action="store_true",
                    help="if --out already holds a run, rename it to <out>.old-<time> first (nothing is deleted)")
    ap.add_argument("--trust", action="store_true",
                    help="--resume a run whose checkpoints (pickles, which can run any code their author put in "
                         "them) someone else could have written: another user's, or one others can write into; "
                         "it loads after one warning line (without --trust it is refused). A run only you can write "
                         "resumes without it")
    ap.add_argument("--hyperparams", default=None, help="yml file (default agents/hyperparams/<algo>.yml)")
    d = SCHEDULE_DEFAULTS
    ap.add_argument("--eval-freq", type=pos_int, default=None,
                    help=f"evaluate every this many timesteps (default {d['eval_freq']}, or the resumed run's)")
    ap.add_argument("--eval-episodes", type=pos_int, default=None,
                    help=f"episodes per evaluation (default {d['eval_episodes']}, or the resumed run's)")
    ap.add_argument("--checkpoint-freq", type=pos_int, default=None,
                    help=f"checkpoint every this many timesteps (default {d['checkpoint_freq']}, or the resumed run's)")
    ap.add_argument("--keep-checkpoints", type=pos_int, default=None,
                    help=f"keep the newest K checkpoints; only the newest keeps its replay buffer (default "
                         f"{d['keep_checkpoints']}, or the resumed run's)")
    ap.add_argument("--threads", type=pos_int, default=1, help="torch.set_num_threads (1 suits 2 cores)")
    ap.add_argument("--residual", default=None, metavar="CONTROLLER",
                    help="learn a residual on top of this baselines controller (e.g. passive); see agents/residual.py")
    ap.add_argument("--residual-scale", type=float, default=1.0, help="scale of the learned residual action")
    ap.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return ap


@dataclass
class RunConfig:
    """Everything a run is made from; a resumed run reads it back from its ``config.yml``."""

    algo: str
    env_id: str
    env_kwargs: dict[str, Any]
    seed: int
    total: int                   # timesteps to reach
    hp_raw: dict[str, Any]       # the zoo entry as written (what config.yml records)
    n_envs_override: int | None
    run: Path
    residual: str | None
    residual_scale: float
    resume: bool
    schedule: dict[str, int]     # SCHEDULE_DEFAULTS' keys: evaluation and checkpoint frequencies

    @property
    def train_seed(self) -> int:
        return TRAIN_SEED0 + 1000 * self.seed


def _schedule(args: argparse.Namespace, saved: dict[str, int]) -> dict[str, int]:
    """Command line first, then the resumed run's saved value, then the default."""
    return {k: getattr(args, k) if getattr(args, k) is not None else saved.get(k, d)
            for k, d in SCHEDULE_DEFAULTS.items()}


def configure(args: argparse.Namespace) -> RunConfig:
    """The run's configuration: from the command line, or from the run directory for ``--resume``."""
    import balarm_env
    if args.resume:
        run = Path(args.resume)
        if not (run / "config.yml").exists():
            raise RunDirError(f"--resume {run}: no config.yml there (not a run directory of balarm train)")
        cfg = yaml.safe_load((run / "config.yml").read_text())
        return RunConfig(cfg["algo"], cfg["env_id"], cfg["env_kwargs"], cfg["seed"],
                         int(args.timesteps or cfg["n_timesteps"]), cfg["hyperparams"], cfg["n_envs"], run,
                         cfg.get("residual"), cfg.get("residual_scale", 1.0), True,
                         _schedule(args, cfg.get("schedule", {})))
    try:
        env_kwargs = json.loads(args.env_kwargs)
    except json.JSONDecodeError as e:
        raise ValueError(f"--env-kwargs is not valid JSON: {e}") from None
    if args.env not in balarm_env.ENV_IDS:
        raise ValueError(f"unknown env {args.env!r}; choose from {list(balarm_env.ENV_IDS)}")
    hp_raw = load_hyperparams(args.algo, args.env, args.hyperparams)
    total = int(args.timesteps or resolve(hp_raw).n_timesteps)
    return RunConfig(args.algo, args.env, env_kwargs, args.seed, total, hp_raw, args.n_envs,
                     Path(args.out or f"runs/{args.algo}/{args.env}_{args.seed}"), args.residual,
                     args.residual_scale, False, _schedule(args, {}))


def load_model(rc: RunConfig, setup: Setup, venv: VecEnv, trust: bool = False) -> tuple[BaseAlgorithm, VecEnv]:
    """The newest complete checkpoint of a run (model, normalisation statistics, replay buffer) on ``venv``;
    checkpoints that are incomplete or do not load are skipped, each with its reason. The checkpoint's pickles
    load without a word from a run directory that only this user can write, else only with ``trust`` (after
    one warning line; ``agents.policy.check_pickles``): refused otherwise, naming ``--trust``."""
    from stable_baselines3.common.vec_env import VecNormalize

    from .policy import check_pickles
    normalize = setup.normalize is not None
    off = rc.algo in OFF_POLICY

    def load(ck: Checkpoint) -> tuple[BaseAlgorithm, VecEnv]:
        check_pickles([ck.model, *([ck.vecnormalize] if normalize else []), *([ck.replay_buffer] if off else [])],
                      trust, own=[rc.run], shown=ck.model.parent)
        # (normalising: venv is make_envs' VecNormalize; the checkpoint's statistics go on the env inside it)
        env = VecNormalize.load(str(ck.vecnormalize), cast(VecNormalize, venv).venv) if normalize else venv
        model = algo_class(rc.algo).load(ck.model, env=env, device="cpu", tensorboard_log=str(rc.run / "tb"))
        if off and ck.replay_buffer.exists():
            cast("OffPolicyAlgorithm", model).load_replay_buffer(ck.replay_buffer)   # (off: SAC, TD3 or TQC)
        return model, env

    try:
        ck, (model, venv) = load_newest_complete(rc.run / "checkpoints", load, normalize, off)
    except FileNotFoundError as e:
        raise RunDirError(f"{e}; the run stopped before its first checkpoint: start it afresh with "
                          f"--out {rc.run} --move-aside") from None
    cut = cut_monitor(rc.run / "monitor.csv", ck)
    if cut:
        print(f"monitor.csv: dropped {cut} episode(s) recorded after the checkpoint (they are trained again)")
    print(f"resuming {rc.run} from {ck.model.name} ({model.num_timesteps} of {rc.total} timesteps)")
    return model, venv


def write_config(rc: RunConfig, setup: Setup, threads: int) -> None:
    config = {"algo": rc.algo, "env_id": rc.env_id, "env_kwargs": rc.env_kwargs, "seed": rc.seed,
              "n_envs": setup.n_envs, "n_timesteps": rc.total, "hyperparams": rc.hp_raw,
              "normalize": setup.normalize is not None, "train_seed0": rc.train_seed, "eval_seed0": EVAL_SEED0,
              "threads": threads, "residual": rc.residual, "residual_scale": rc.residual_scale,
              "schedule": rc.schedule, "versions": _versions()}
    atomic_write(rc.run / "config.yml", lambda p: Path(p).write_text(yaml.safe_dump(config, sort_keys=False)))


def make_callbacks(rc: RunConfig, setup: Setup, eval_env: VecEnv) -> CallbackList:
    from stable_baselines3.common.callbacks import CallbackList

    from .callbacks import AtomicCheckpointCallback, SaveVecNormalize, SeededEvalCallback
    norm = setup.normalize is not None
    per_env = max(1, setup.n_envs)
    sch = rc.schedule
    residual = (rc.residual, rc.residual_scale, rc.env_id) if rc.residual else None
    on_best = SaveVecNormalize(rc.run / "best" / "vecnormalize.pkl", residual) if norm or residual else None
    eval_cb = SeededEvalCallback(eval_env, EVAL_SEED0, callback_on_new_best=on_best, resume=rc.resume,
                                 best_model_save_path=str(rc.run / "best"), log_path=str(rc.run / "best"),
                                 eval_freq=max(1, sch["eval_freq"] // per_env), n_eval_episodes=sch["eval_episodes"],
                                 deterministic=True, verbose=0)
    ck_cb = AtomicCheckpointCallback(max(1, sch["checkpoint_freq"] // per_env), rc.run, rc.algo in OFF_POLICY,
                                     sch["keep_checkpoints"])
    return CallbackList([ck_cb, eval_cb])


def learn(model: BaseAlgorithm, rc: RunConfig, callbacks: BaseCallback, progress_bar: bool) -> tuple[int | None, float]:
    """Train up to ``rc.total`` timesteps. SIGINT and SIGTERM (:class:`runguard.Stop`) save a checkpoint and
    stop; further signals are held back while that checkpoint is written. Returns (the stopping signal or
    None, wall seconds)."""
    remaining = rc.total - model.num_timesteps
    t0 = time.perf_counter()
    stopped = None
    if remaining > 0:
        print(f"training {rc.run}: {model.num_timesteps} -> {rc.total} timesteps", flush=True)
        runguard.point("learn")
        try:
            model.learn(remaining, callback=callbacks, reset_num_timesteps=not rc.resume, tb_log_name="run",
                        progress_bar=progress_bar)
        except (Stop, KeyboardInterrupt) as e:
            stopped = getattr(e, "signum", signal.SIGINT)
            with runguard.critical():
                print(f"\n{e or 'interrupted'}: saving a checkpoint at {model.num_timesteps} timesteps ...",
                      flush=True)
                path = save_checkpoint(model, rc.run, rc.algo in OFF_POLICY, rc.schedule["keep_checkpoints"])
                print(f"interrupted at {model.num_timesteps} timesteps; checkpoint saved to {path}; "
                      f"continue with: balarm train --resume {rc.run}", flush=True)
    return stopped, time.perf_counter() - t0


def save_run(model: BaseAlgorithm, rc: RunConfig, setup: Setup, interrupted: bool, wall: float) -> None:
    """The final model and statistics (unless interrupted), timing and the learning curve. The files are
    written as checkpoints are (temporary names, renamed; the statistics first, the model last), with
    signals held back until they are all in place."""
    if not interrupted:
        with runguard.critical():
            save_checkpoint(model, rc.run, rc.algo in OFF_POLICY, rc.schedule["keep_checkpoints"])
            runguard.point("final-save")
            if setup.normalize is not None:
                vn = model.get_vec_normalize_env()
                assert vn is not None, "setup.normalize: the model's env is a VecNormalize"
                atomic_write(rc.run / "vecnormalize.pkl", lambda p: vn.save(str(p)))

            def write_model(fh: io.BufferedWriter) -> None:
                model.save(fh)
            if rc.residual:   # the prior travels inside model.zip (plain SB3 loads base + residual)
                from .residual import embed_prior, prior_settings
                prior = prior_settings(rc.residual, rc.residual_scale, rc.env_id, model.get_vec_normalize_env())

                def write_residual_model(p: Path) -> None:
                    model.save(p)
                    embed_prior(p, prior)
                atomic_write(rc.run / "model.zip", write_residual_model)
            else:
                atomic_save(rc.run / "model.zip", write_model)
    with (rc.run / "timing.json").open("a") as fh:
        fh.write(json.dumps({"timesteps": int(model.num_timesteps), "wall_s": round(wall, 1),
                             "interrupted": interrupted}) + "\n")
    plot_learning_curve(rc.run, f"{rc.algo.upper()} on {rc.env_id}")


# What a caller of :func:`main` adds to a run (``agents.curves``): called with the run's configuration and its
# model (made or resumed) just before training; it may put a wrapper on the model's env (``model.set_env``) and
# returns callbacks to run after the run's own (checkpoints, evaluation).
Extra = Callable[[RunConfig, "BaseAlgorithm"], list["BaseCallback"]]


def main(argv: list[str] | None = None, extra: Extra | None = None) -> int:
    """``balarm train``: 0 done, 130/143 stopped by SIGINT/SIGTERM, 2 a refused request, 1 a filesystem fault.
    ``extra``: see :data:`Extra` (for Python callers; the command line has no such option)."""
    def body(args: list[str] | None, state: dict[str, Any]) -> int:
        return _main(args, state, extra)
    return runguard.run_command("balarm train", body, argv, refused=(ImportError,))


def _main(argv: list[str] | None, state: dict[str, Any], extra: Extra | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    runguard.point("parsed")
    import torch
    torch.set_num_threads(args.threads)
    from stable_baselines3.common.utils import set_random_seed

    rc = configure(args)
    if args.move_aside and rc.resume:
        raise ValueError("--move-aside is for a new run (--out), not for --resume")
    setup = resolve(rc.hp_raw, rc.n_envs_override)
    lock = runguard.open_run_dir(rc.run, resume=rc.resume, move_aside=args.move_aside, what="training run",
                                 resume_hint=f"--resume {rc.run}")
    try:
        state["run"] = rc.run
        if rc.resume:
            runguard.remove_stale_tmp(rc.run)
            state["saved"] = "the run is as it was before this resume"
        set_random_seed(rc.seed)
        venv, eval_env = make_envs(setup, rc.env_id, rc.env_kwargs, rc.train_seed, rc.schedule["eval_episodes"],
                                   rc.run / "monitor.csv", rc.residual, rc.residual_scale, append_monitor=rc.resume)
        if rc.resume:
            model, venv = load_model(rc, setup, venv, args.trust)
        else:
            model = make_model(rc.algo, setup, venv, rc.total, rc.seed, tensorboard_log=str(rc.run / "tb"))
            write_config(rc, setup, args.threads)
            state["saved"] = "no checkpoint yet (config.yml only)"
        with (rc.run / "command.txt").open("a") as fh:
            fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')}  balarm train {shlex.join(argv)}\n")
        callbacks: BaseCallback = make_callbacks(rc, setup, eval_env)
        if extra is not None:
            from stable_baselines3.common.callbacks import CallbackList
            callbacks = CallbackList([callbacks, *extra(rc, model)])
        stopped, wall = learn(model, rc, callbacks, not args.no_progress)
        state["saved"] = ("a checkpoint at the stop" if stopped else
                          "the final save was complete (model.zip); the run had finished")
        save_run(model, rc, setup, stopped is not None, wall)
        venv.close()
        eval_env.close()
        print(f"{'stopped' if stopped else 'done'}: {model.num_timesteps} timesteps in {wall:.0f} s -> {rc.run}")
        return exit_code(stopped) if stopped else 0
    finally:
        lock.release()


def _versions() -> dict[str, str]:
    import gymnasium
    import stable_baselines3
    import torch

    import balarm_env
    return {"python": platform.python_version(), "balarm_env": balarm_env.__version__,
            "stable_baselines3": stable_baselines3.__version__, "gymnasium": gymnasium.__version__,
            "torch": str(torch.__version__)}


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    raise SystemExit(main())

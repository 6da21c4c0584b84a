"""``balarm distill``: DAgger from the ``mpc-oracle`` teacher into a plain stable-baselines3 policy.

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
rounds are saved. The student resumed is a pickle: from a run directory that only you can write it loads
without a word, from one someone else could have written only with ``--trust`` (docs/security.md); the
collecting workers load the student that this command has just saved.

``--ray-address local`` collects each round's chunks of seeds (the same split as ``--workers`` processes) as Ray
tasks on a private loopback instance of ``--workers`` CPUs, ``--ray-address auto|HOST:PORT`` on a running
cluster (``--workers`` tasks a round; the student travels by value): the same labels, bit for bit. A failed task
ends the command in one line; a stop cancels the tasks and shuts a private instance down.

    balarm distill --env BalArmRandom-v0 --rounds 8 --episodes 10 --out ~/runs/dagger_random
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import yaml

from .. import runguard
from .._args import json_object, nonneg_int, pos_int
from ..experiment import TRAIN_SEED0
from ..progress import add_flag, bar
from .collect import collect_parallel, ray_tasks, task_errors_are_one_line
from .rundir import (
    best_score,
    held_out_score,
    is_better,
    last_wall,
    plot_progress,
    stage_best,
    stage_round,
    write_references,
)
from .student import fit, fixed_normalizer, load_student, make_student

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="balarm distill", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="BalArmRandom-v1")
    ap.add_argument("--out", required=True, help="run directory (keep it outside the work tree)")
    ap.add_argument("--rounds", type=pos_int, default=8, help="DAgger rounds after the behaviour-cloning round 0")
    ap.add_argument("--episodes", type=pos_int, default=10, help="teacher-labelled episodes per round")
    ap.add_argument("--bc-episodes", type=pos_int, default=20, help="teacher episodes of round 0")
    ap.add_argument("--beta0", type=float, default=0.5,
                    help="teacher share of the actions in round 1 (halves each round)")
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
    ap.add_argument("--workers", type=pos_int, default=1,
                    help="processes (or, with --ray-address, Ray tasks) that collect a round's episodes")
    ap.add_argument("--ray-address", default=None, metavar="local|auto|HOST:PORT",
                    help="collect as Ray tasks: local = a private Ray instance on 127.0.0.1 with --workers CPUs; "
                         "auto or HOST:PORT: that running cluster (on a private network). Default: no Ray")
    ap.add_argument("--batch-size", type=pos_int, default=256)
    ap.add_argument("--seed", type=nonneg_int, default=0)
    ap.add_argument("--threads", type=pos_int, default=1)
    ap.add_argument("--resume", action="store_true", help="continue the run in --out after its last round")
    ap.add_argument("--trust", action="store_true",
                    help="--resume a run whose student (model.zip, vecnormalize.pkl: pickles, which can run any code "
                         "their author put in them) someone else could have written (another user's run, or one "
                         "others can write into): it loads after one warning line; without --trust it is refused")
    ap.add_argument("--move-aside", action="store_true",
                    help="if --out already holds a run, rename it to <out>.old-<time> first (nothing is deleted)")
    ap.add_argument("--plot-only", action="store_true",
                    help="only (re)draw --out's learning_curve.png (computing reference.json if missing)")
    add_flag(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    """0 done, 130/143 stopped by SIGINT/SIGTERM, 2 a refused request, 1 a filesystem fault or a failed Ray
    task."""
    return runguard.run_command("balarm distill", task_errors_are_one_line("balarm distill", _main), argv)


def _main(argv: list[str] | None, state: dict[str, Any]) -> int:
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
            write_references(run, args.env, args.eval_episodes or 5, env_kwargs)
            print(plot_progress(run))
            return 0
        with ray_tasks(args.ray_address, args.workers) if args.ray_address else contextlib.nullcontext() as ray:
            return _rounds(args, argv, run, env_kwargs, teacher_kwargs, state, gym, ray)
    finally:
        lock.release()


def _rounds(args: argparse.Namespace, argv: list[str], run: Path, env_kwargs: dict[str, Any],
            teacher_kwargs: dict[str, Any], state: dict[str, Any], gym: ModuleType,
            ray: ray_tasks | None = None) -> int:
    with (run / "command.txt").open("a") as fh:
        fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')}  balarm distill {shlex.join(argv)}\n")
    env = gym.make(args.env, **env_kwargs)
    seed0 = TRAIN_SEED0 + 1000 * args.seed
    progress = run / "progress.json"
    if args.resume and (run / "config.yml").exists():
        cfg = yaml.safe_load((run / "config.yml").read_text())
        d = np.load(run / "data.npz")
        obs, acts = d["obs"], d["acts"]
        from ..policy import check_pickles
        check_pickles([run / "model.zip", run / "vecnormalize.pkl"], args.trust, own=[run], shown=run)
        model, normalize = load_student(run, args.env, env_kwargs, env)
        first = int(cfg["distill"]["rounds_done"])
        print(f"resuming {run} after round {first - 1} ({len(obs)} labels)")
        state["saved"] = f"rounds 0-{first - 1} are saved in {run}; continue with --resume"
    else:
        first = 0
        obs = acts = normalize = None
        model = None
    if args.eval_episodes:
        write_references(run, args.env, args.eval_episodes, env_kwargs)
    wall0 = time.perf_counter() - (last_wall(progress) if first else 0.0)
    best = best_score(progress, args.best_by, args.eval_episodes) if first else None
    rounds = bar(args.rounds + 1, "distill", "round", not args.no_progress, initial=first)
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
                                      label_kwargs, args.max_steps, args.teacher, args.noise, env_kwargs, ray)
        obs_k = o if obs is None else np.concatenate([obs, o])
        acts_k = a if acts is None else np.concatenate([acts, a])
        norm_k = normalize
        if k == 0:
            norm_k = fixed_normalizer(args.env, obs_k, env_kwargs=env_kwargs)
            model = make_student(env, args.net_width, args.seed)
        assert model is not None and norm_k is not None   # made in round 0, or loaded by a resume
        loss = fit(model, norm_k, obs_k, acts_k, epochs=args.epochs, batch=args.batch_size, seed=args.seed + k)
        config = {"algo": "ppo", "env_id": args.env, "env_kwargs": env_kwargs, "seed": args.seed, "normalize": True,
                  "residual": None, "distill": {"teacher": args.teacher, "teacher_kwargs": teacher_kwargs,
                                                "rounds_done": k + 1, "labels": len(obs_k),
                                                "train_seed0": seed0, "net_width": args.net_width,
                                                "noise": args.noise, "label_iterations": args.label_iterations}}
        commit = runguard.Commit(run, f"round-{k}")
        with commit.staging_faults():   # a full disk or a stop before the commit point: .staging removed at once
            stage_round(commit, model, norm_k, obs_k, acts_k, config)
            score = None
            if args.eval_episodes:
                score = held_out_score(commit.staging, args.env, args.eval_episodes, env_kwargs, run)
            is_best = score is not None and is_better(score[args.best_by], best, args.best_by)
            if is_best:
                stage_best(commit)
            line = {"round": k, "beta": beta, "labels": len(obs_k), "fit_mse": loss,
                    "eval_episodes": args.eval_episodes, "rollout_return_mean": float(np.mean(rets)), "eval": score,
                    "best": is_best, "round_s": round(time.perf_counter() - t0, 1),
                    "wall_s": round(time.perf_counter() - wall0, 1)}
            before = progress.read_text() if progress.exists() else ""
            commit.write_text("progress.json", before + json.dumps(line) + "\n")
            commit.write_text("timing.json", json.dumps({"labels": len(obs_k), "rounds_done": k + 1,
                                                         "wall_s": line["wall_s"]}))
            with runguard.critical():
                commit.apply()      # the round is saved in every file, or (a kill before this) in none
                obs, acts, normalize = obs_k, acts_k, norm_k
                if is_best:
                    best = score[args.best_by]  # type: ignore[index]  # is_best: there is a score
                state["saved"] = f"rounds 0-{k} are saved in {run}; continue with --resume"
        print(json.dumps(line), flush=True)
        plot_progress(run)
        rounds.update()
    rounds.close()
    env.close()
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    raise SystemExit(main())

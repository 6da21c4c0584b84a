"""``balarm ensemble RUN``: an ensemble of students of a finished distill run, as one plain PPO model.

A distilled student's error on tasks it was not trained on is mostly variance: students fitted to the same
teacher labels from different initialisations err differently there, and their average errs less. This
command fits ``--fits`` fresh students to every label of the distill run ``RUN`` (its ``data.npz``, its
frozen observation statistics), each from its own seed, and merges them with the run's DAgger student
(``best/``, or the last round's with ``--no-best``) into *one* SB3 ``PPO`` ``MlpPolicy``: its hidden layers
are the members' layers side by side (the first stacked, the deeper ones block-diagonal, so no member reads
another's units) and its action mean is the average of theirs. ``PPO.load`` and ``VecNormalize.load`` read
it like any other model; its net is ``K`` times as wide.

Output, ``RUN/ensemble/`` (``--out`` to change): ``fit_<seed>.zip`` (each member as it finishes; a rerun
with ``--resume`` reuses the members fitted with the same labels, epochs and batch size, so a stopped run
resumes), ``fits.json``, ``invocations.json`` (every invocation's wall time, a stopped one's too), then
``model.zip`` + ``vecnormalize.pkl`` + ``config.yml`` (what ``agents.ship OUT --final`` ships),
``ensemble.json`` (the members and the merged model's held-out score) and ``timing.json`` (the distill
run's and this stage's, summed), committed together as one step (``runguard.Commit``), then
``command.txt`` and ``learning_curve.png`` (the run's rounds and the ensemble). The output directory is
locked while in use; an existing one is refused without ``--resume`` (``--move-aside`` renames it).
SIGINT and SIGTERM stop it at any moment with one line (exit 130 or 143) saying which members are saved: the
worker processes ignore SIGINT (a Ctrl-C is the command's to handle) and are terminated at once; every file is
written whole (``balarm_env._paths.atomic_write``), and a failed or stopped commit leaves no ``.staging``.
``--ray-address local|auto|HOST:PORT`` fits the members as Ray tasks (a private loopback instance of ``--workers``
CPUs, or a running cluster; the labels and statistics travel by value, each member comes back as its zip): the
same members, parameter for parameter, as the worker processes fit. The run's student and statistics, and the
members a ``--resume`` reuses, are pickles: they load without a word from directories that only you can write
(the distill run ``RUN`` this command extends, and its output directory), else only with ``--trust``
(docs/security.md).

    balarm ensemble ~/runs/dagger_random --fits 2 --workers 2
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import yaml

from balarm_env._paths import atomic_write

from .. import runguard
from .._args import nonneg_int, pos_int
from .collect import ray_tasks, task_errors_are_one_line
from .rundir import held_out_score, last_wall, plot_progress, read_progress, references
from .student import fit, load_normalize, make_student

if TYPE_CHECKING:
    import gymnasium as gym
    import torch.nn as nn
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

__all__ = ["fit_member", "merge", "main"]

_LRS = (1e-3, 3e-4, 1e-4)   # a fresh member's learning rate over its epochs' halves, quarter, and the rest


def _stages(epochs: int) -> list[tuple[int, float]]:
    e = [epochs // 2, epochs // 4]
    return [(n, lr) for n, lr in zip([*e, epochs - sum(e)], _LRS) if n > 0]


def fit_member(env: gym.Env[Any, Any], normalize: VecNormalize, obs: np.ndarray, acts: np.ndarray, seed: int,
               net_width: int, epochs: int, batch: int) -> tuple[PPO, float]:
    """A fresh student (``make_student``, seed ``seed``) fitted to all labels with a stepped learning rate;
    returns (model, final fit MSE)."""
    model = make_student(env, net_width, seed)
    loss = float("nan")
    for k, (n, lr) in enumerate(_stages(epochs)):
        loss = fit(model, normalize, obs, acts, epochs=n, batch=batch, lr=lr, seed=seed * 10 + k)
    return model, loss


def _policy_layers(model: PPO) -> tuple[list[nn.Linear], list[int], type[nn.Module]]:
    """The Linear layers of a tanh/ReLU MLP policy's actor, its widths and its activation."""
    import torch.nn as nn
    pol = model.policy
    linears = [m for m in pol.mlp_extractor.policy_net if isinstance(m, nn.Linear)]
    return linears, [m.out_features for m in linears], pol.activation_fn


def merge(models: Sequence[PPO], env: gym.Env[Any, Any]) -> PPO:
    """One PPO whose action mean is the average of ``models``' (all the same MLP architecture, on ``env``'s
    spaces): hidden layers side by side, the first stacked, the deeper ones block-diagonal."""
    import torch as th
    from stable_baselines3 import PPO
    if not models:
        raise ValueError("merge needs at least one model")
    layers = [_policy_layers(m) for m in models]
    arch = [(widths, act, m.observation_space.shape, m.action_space.shape)
            for (_, widths, act), m in zip(layers, models)]
    if any(a != arch[0] for a in arch[1:]):
        raise ValueError(f"the members' policies differ (widths, activation, observation and action shapes): {arch}; "
                         "merge only students of the same run")
    K = len(models)
    widths, _act_fn, _, _ = arch[0]
    kw = dict(models[0].policy_kwargs)
    kw["net_arch"] = {"pi": [w * K for w in widths], "vf": list(kw["net_arch"]["vf"])}
    new = PPO("MlpPolicy", env, seed=0, device="cpu", verbose=0, n_steps=models[0].n_steps,
              batch_size=models[0].batch_size, policy_kwargs=kw)
    linears = [ls for ls, _, _ in layers]
    with th.no_grad():
        for i, lin in enumerate(_policy_layers(new)[0]):
            ws = [ls[i].weight for ls in linears]
            lin.weight.copy_(th.cat(ws, 0) if i == 0 else th.block_diag(*ws))
            lin.bias.copy_(th.cat([ls[i].bias for ls in linears], 0))
        # (the action-mean layer of a Gaussian policy is a Linear; SB3 declares it a Module)
        heads, head = [cast("nn.Linear", m.policy.action_net) for m in models], cast("nn.Linear", new.policy.action_net)
        head.weight.copy_(th.cat([h.weight for h in heads], 1) / K)
        head.bias.copy_(cast(th.Tensor, sum(h.bias for h in heads)) / K)
        src = models[0].policy
        new.policy.value_net.load_state_dict(src.value_net.state_dict())
        new.policy.mlp_extractor.value_net.load_state_dict(src.mlp_extractor.value_net.state_dict())
        new.policy.log_std.copy_(src.log_std)
    return new


def _fit_line(job: dict[str, Any], normalize: VecNormalize, obs: np.ndarray,
              acts: np.ndarray) -> tuple[PPO, dict[str, Any]]:
    """Fit one member (one torch thread); returns (model, its fits.json line)."""
    import gymnasium as gym
    import torch
    torch.set_num_threads(1)

    import balarm_env  # noqa: F401
    env = gym.make(job["env_id"], **job["env_kwargs"])
    t0 = time.perf_counter()
    model, loss = fit_member(env, normalize, obs, acts, job["seed"], job["net_width"], job["epochs"], job["batch"])
    return model, {"seed": job["seed"], "labels": job["labels"], "epochs": job["epochs"], "batch": job["batch"],
                   "net_width": job["net_width"], "fit_mse": loss, "fit_s": round(time.perf_counter() - t0, 1)}


def _fit_worker(job: dict[str, Any]) -> dict[str, Any]:
    """Fit one member in a spawned process and save it atomically; returns its fits.json line."""
    run = Path(job["run"])
    d = np.load(run / "data.npz")
    model, line = _fit_line(job, load_normalize(run, job["env_id"], job["env_kwargs"]), d["obs"], d["acts"])
    atomic_write(job["path"], lambda p: model.save(p))     # (p ends in fit_<seed>.zip)
    return line


def _fit_task(job: dict[str, Any], files: tuple[bytes, bytes]) -> tuple[dict[str, Any], bytes]:
    """Fit one member as a Ray task from the run's ``data.npz`` and ``vecnormalize.pkl`` by value (a remote node
    does not see the run directory); returns its fits.json line and the member's zip."""
    import io
    import tempfile
    with tempfile.TemporaryDirectory(prefix="balarm-fit-") as tmp:
        Path(tmp, "vecnormalize.pkl").write_bytes(files[1])
        normalize = load_normalize(Path(tmp), job["env_id"], job["env_kwargs"])
    d = np.load(io.BytesIO(files[0]))
    model, line = _fit_line(job, normalize, d["obs"], d["acts"])
    buf = io.BytesIO()
    model.save(buf)
    return line, buf.getvalue()


def _fits_done(out: Path) -> dict[int, dict[str, Any]]:
    p = out / "fits.json"
    lines = [json.loads(x) for x in p.read_text().splitlines() if x.strip()] if p.exists() else []
    return {int(ln["seed"]): ln for ln in lines if (out / f"fit_{ln['seed']}.zip").exists()}


def _fit_members(run: Path, out: Path, seeds: list[int], env_id: str, env_kwargs: dict[str, Any], width: int,
                 labels: int, epochs: int, batch: int, workers: int,
                 on_member: Callable[[int], object] = lambda seed: None,
                 ray_address: str | None = None) -> list[int]:
    """Fit the fresh members of ``seeds`` not yet in ``out`` (``workers`` at once, each saved as it finishes
    and recorded in fits.json; with ``ray_address`` as Ray tasks there); refuse a member that exists with other
    settings. Returns the seeds fitted."""
    done = _fits_done(out)
    want = {"labels": labels, "epochs": epochs, "batch": batch, "net_width": width}
    for s in seeds:
        if s in done and any(done[s][k] != v for k, v in want.items()):
            raise ValueError(f"{out}/fit_{s}.zip was fitted with {({k: done[s][k] for k in want})}, not {want}: "
                             "delete it (and its fits.json line) or give another --out")
    todo = [s for s in seeds if s not in done]
    jobs = [dict(run=str(run), env_id=env_id, env_kwargs=env_kwargs, seed=s, net_width=width, epochs=epochs,
                 batch=batch, labels=labels, path=str(out / f"fit_{s}.zip")) for s in todo]
    if jobs:
        print(f"fitting {len(jobs)} member(s) (seeds {todo}) on {labels} labels; reusing "
              f"{sorted(set(seeds) - set(todo))}", flush=True)

    def record(line: dict[str, Any]) -> None:
        p = out / "fits.json"
        before = p.read_text() if p.exists() else ""
        atomic_write(p, before + json.dumps(line) + "\n")     # whole, or as it was (a full disk, a stop)
        print(json.dumps(line), flush=True)
        on_member(line["seed"])
        runguard.point("member")
    if ray_address and jobs:
        with ray_tasks(ray_address, workers) as ray:
            files = ray.put(((run / "data.npz").read_bytes(), (run / "vecnormalize.pkl").read_bytes()))
            refs = {ray.submit(_fit_task, j, files, what=f"fitting member {j['seed']}"): j for j in jobs}
            for ref, (line, zipped) in ray.as_completed(list(refs)):
                atomic_write(str(refs[ref]["path"]), zipped)
                record(line)
        return todo
    if workers <= 1 or len(jobs) < 2:
        for j in jobs:
            record(_fit_worker(j))
        return todo
    from concurrent.futures import as_completed
    with runguard.process_pool(min(workers, len(jobs))) as pool:   # terminated at once by a stop
        for f in as_completed([pool.submit(_fit_worker, j) for j in jobs]):
            record(f.result())
    return todo


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="balarm ensemble", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="a distill run directory (balarm distill --out)")
    ap.add_argument("--fits", type=nonneg_int, default=2, help="fresh students fitted to all the run's labels")
    ap.add_argument("--seed0", type=pos_int, default=1, help="the first fresh student's seed (then +1 each)")
    ap.add_argument("--epochs", type=pos_int, default=32,
                    help="each fresh student's epochs: half at lr 1e-3, a quarter at 3e-4, the rest at 1e-4")
    ap.add_argument("--batch-size", type=pos_int, default=512)
    ap.add_argument("--no-best", action="store_true",
                    help="take the run's last round as the DAgger member instead of its best/ round")
    ap.add_argument("--no-student", action="store_true", help="the fresh students only (no DAgger member)")
    ap.add_argument("--workers", type=pos_int, default=1,
                    help="processes that fit members at once (with --ray-address local: the instance's CPUs)")
    ap.add_argument("--ray-address", default=None, metavar="local|auto|HOST:PORT",
                    help="fit the members as Ray tasks: local = a private Ray instance on 127.0.0.1 with --workers "
                         "CPUs; auto or HOST:PORT: that running cluster (on a private network). Default: no Ray")
    ap.add_argument("--eval-episodes", type=nonneg_int, default=30,
                    help="held-out episodes (seeds EVAL_SEED0 + k) that score the merged model")
    ap.add_argument("--out", default=None, help="output directory (default RUN/ensemble)")
    ap.add_argument("--resume", action="store_true",
                    help="continue in an existing output directory, reusing the members fitted alike")
    ap.add_argument("--move-aside", action="store_true",
                    help="if the output directory exists, rename it to <out>.old-<time> first (nothing is deleted)")
    ap.add_argument("--trust", action="store_true",
                    help="load the run's student and statistics (and, with --resume, the members fitted before: "
                         "pickles, which can run any code their author put in them) where someone else could have "
                         "written them (another user's run, or one others can write into), after one warning line; "
                         "without --trust they are refused")
    return ap


class _Invocation:
    """This invocation's line of ``invocations.json`` (its wall time so far), rewritten after each member and at
    the end, so a stopped invocation's time stays in the history."""

    def __init__(self, out: Path) -> None:
        self.path = out / "invocations.json"
        self.t0 = time.perf_counter()
        self.id = f"{time.strftime('%Y-%m-%d %H:%M:%S')} pid {os.getpid()} {time.time_ns() % 10**9:09d}"
        self.fitted: list[int] = []
        self.complete = False

    def lines(self) -> list[dict[str, Any]]:
        return [json.loads(x) for x in self.path.read_text().splitlines() if x.strip()] if self.path.exists() else []

    def record(self) -> None:
        mine = {"id": self.id, "wall_s": round(time.perf_counter() - self.t0, 1), "fitted": self.fitted,
                "complete": self.complete}
        lines = [ln for ln in self.lines() if ln.get("id") != self.id] + [mine]
        atomic_write(self.path, lambda p: Path(p).write_text("".join(json.dumps(ln) + "\n" for ln in lines)))

    def total_s(self) -> float:
        return round(sum(ln["wall_s"] for ln in self.lines()), 1)


def main(argv: list[str] | None = None) -> int:
    """0 done, 130/143 stopped by SIGINT/SIGTERM, 2 a refused request, 1 a filesystem fault or a failed Ray
    task."""
    return runguard.run_command("balarm ensemble", task_errors_are_one_line("balarm ensemble", _main), argv)


def _main(argv: list[str] | None, state: dict[str, Any]) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    run = Path(args.run).expanduser()
    missing = [f for f in ("data.npz", "config.yml", "vecnormalize.pkl", "model.zip") if not (run / f).exists()]
    if missing:
        raise ValueError(f"{run} is not a finished balarm distill run directory (no {', '.join(missing)}); "
                         "give the --out of a balarm distill run")
    cfg = yaml.safe_load((run / "config.yml").read_text())
    if "distill" not in cfg:
        raise ValueError(f"{run}/config.yml has no distill section: balarm ensemble merges students of a "
                         "balarm distill run")
    student = None
    if not args.no_student:
        student = run / "model.zip" if args.no_best or not (run / "best" / "best_model.zip").exists() \
            else run / "best" / "best_model.zip"
    if student is None and args.fits == 0:
        raise ValueError("no members: give --fits >= 1 or drop --no-student")
    out = Path(args.out).expanduser() if args.out else run / "ensemble"
    from ..policy import check_pickles
    check_pickles([*([student] if student is not None else []), run / "vecnormalize.pkl"], args.trust, own=[run],
                  shown=run)
    lock = runguard.open_run_dir(out, resume=args.resume and out.exists(), move_aside=args.move_aside,
                                 what="ensemble", resume_hint="--resume (reusing its members)")
    try:
        runguard.recover(out)
        runguard.remove_stale_tmp(out)
        check_pickles(sorted(out.glob("fit_*.zip")), args.trust, own=[out, run], shown=out)
        return _ensemble(args, argv, run, out, cfg, student, state)
    finally:
        lock.release()


def _ensemble(args: argparse.Namespace, argv: list[str], run: Path, out: Path, cfg: dict[str, Any],
              student: Path | None, state: dict[str, Any]) -> int:
    import gymnasium as gym
    import torch
    torch.set_num_threads(1)
    from stable_baselines3 import PPO

    import balarm_env  # noqa: F401
    env_id, env_kwargs = cfg["env_id"], dict(cfg.get("env_kwargs") or {})
    width = int(cfg["distill"]["net_width"])
    labels = int(cfg["distill"]["labels"])
    with (out / "command.txt").open("a") as fh:
        fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')}  balarm ensemble {shlex.join(argv)}\n")
    inv = _Invocation(out)
    inv.record()
    seeds = [args.seed0 + i for i in range(args.fits)]

    def member_done(seed: int) -> None:
        inv.fitted.append(seed)
        inv.record()
        state["saved"] = f"members {sorted(_fits_done(out))} are saved in {out}; rerun with --resume to go on"
    try:
        todo = _fit_members(run, out, seeds, env_id, env_kwargs, width, labels, args.epochs, args.batch_size,
                            args.workers, member_done, args.ray_address)
        done = _fits_done(out)
        env = gym.make(env_id, **env_kwargs)
        paths = ([student] if student is not None else []) + [out / f"fit_{s}.zip" for s in seeds]
        model = merge([PPO.load(p, device="cpu") for p in paths], env)
        commit = runguard.Commit(out, "ensemble")
        with commit.staging_faults():   # a failure or a stop here: no .staging left behind
            shutil.copyfile(run / "vecnormalize.pkl", commit.path("vecnormalize.pkl"))
            with open(commit.path("model.zip"), "wb") as zf:
                model.save(zf)
            members = ([{"member": "dagger student", "path": str(student)}] if student is not None else []) + \
                [{"member": f"fresh fit, seed {s}", **done[s]} for s in seeds]
            cfg_out = dict(cfg)
            best_round = [ln["round"] for ln in read_progress(run / "progress.json") if ln.get("best")]
            dagger = None if student is None else (f"round {best_round[-1]} (best/)" if student.parent.name == "best"
                                                   and best_round else "the last round")
            cfg_out["ensemble"] = {"members": len(paths), "dagger_student": dagger,
                                   "fit_seeds": seeds, "epochs": args.epochs, "batch_size": args.batch_size,
                                   "net_arch_pi": model.policy_kwargs["net_arch"]["pi"]}
            commit.write_text("config.yml", yaml.safe_dump(cfg_out, sort_keys=False))
            score = None
            if args.eval_episodes:
                score = held_out_score(commit.staging, env_id, args.eval_episodes, env_kwargs, out)
        inv.fitted, inv.complete = todo, True
        inv.record()
    finally:
        if not inv.complete:
            inv.record()       # a stopped or failed invocation keeps its time in the history
    # this stage's wall time: every invocation's clock (a rerun that reuses members adds only its own)
    stage_s = inv.total_s()
    distill_s = last_wall(run / "progress.json")
    summary = {"members": members, "eval_episodes": args.eval_episodes, "eval": score,
               "ensemble_wall_s": stage_s, "distill_wall_s": distill_s, "wall_s": round(distill_s + stage_s, 1),
               "labels": labels}
    with commit.staging_faults():
        commit.write_text("ensemble.json", json.dumps(summary, indent=1))
        commit.write_text("timing.json", json.dumps(
            {"labels": labels, "wall_s": summary["wall_s"], "distill_wall_s": distill_s, "ensemble_wall_s": stage_s}))
        with runguard.critical():
            commit.apply()      # model, statistics, config, score and timing: all of them, or none
            state["saved"] = f"the ensemble is complete in {out}"
    if (run / "command.txt").exists():
        lines = (run / "command.txt").read_text() + (out / "command.txt").read_text()
        atomic_write(out / "command.txt", lambda p: Path(p).write_text(_dedupe(lines)))
    if score is not None and read_progress(run / "progress.json"):
        atomic_write(out / "progress.json", lambda p: shutil.copyfile(run / "progress.json", p))
        ref = out / "reference.json"
        old = json.loads(ref.read_text()) if ref.exists() else {}
        if any(r.get("episodes") != args.eval_episodes for r in old.values()) or not old:
            refs = references(env_id, args.eval_episodes, env_kwargs)   # on the merged model's seeds
            atomic_write(ref, lambda p: Path(p).write_text(json.dumps(refs, indent=1)))
        plot_progress(out, extra={"label": f"ensemble of {len(paths)}", "labels": labels,
                                  "wall_s": summary["wall_s"], "eval": score},
                      title=f"{run.name}, then an ensemble of {len(paths)} students")
    print(json.dumps({"out": str(out), "eval": score, "wall_s": summary["wall_s"]}), flush=True)
    env.close()
    return 0


def _dedupe(text: str) -> str:
    """The run's command lines, then this directory's, each once and in order."""
    seen, keep = set(), []
    for ln in text.splitlines():
        if ln not in seen:
            seen.add(ln)
            keep.append(ln)
    return "\n".join(keep) + "\n"


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    raise SystemExit(main())

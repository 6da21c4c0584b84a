"""Gain tuning of the classical controllers by a grid sweep over several tasks (``balarm tune-baselines``).

Every gain combination runs on the same task set: the paper's scenario (``BalArm-v0``) and
``n_random`` tasks of ``BalArmRandom-v0`` drawn with seeds 10_000, 10_001, ... (disjoint from the
evaluation seeds, which start at 0, and from the agents' seeds). All combinations x tasks run as one
batch of the native vector env. The objective is the mean RMS pitch over the tasks, where an episode
that fails counts as ``pitch_limit`` (the worst RMS it could have). The best combination is written to
``baselines/gains.json`` with the grid, the task set and the objective, so the choice can be checked.

The gains file is rewritten whole after each controller (a temporary file, then a rename): a stop, a kill or a
full disk never tears it. As ``balarm tune-baselines`` it keeps the stop contract (one line, exit 130 or 143;
``agents.cli.with_stops``), and a stopped run resumes: ``<out>.partial`` records the controllers this
command has finished, and a rerun with the same arguments skips them (a sweep itself is one batch: a
controller stopped half-way is swept again). The record goes once every controller is done.
"""
from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from balarm_env._paths import atomic_write
from balarm_env.envs.balarm import BalArmBaseEnv, BalArmEnv, BalArmRandomEnv
from balarm_env.envs.vector import BalArmVectorEnv

from . import CONTROLLERS, GAINS_FILE
from .controllers import Controller

GRIDS: dict[str, dict[str, list[float]]] = {
    "passive": {"kp": [200.0, 400.0, 800.0, 1600.0, 3200.0], "kd": [20.0, 40.0, 80.0, 160.0, 320.0]},
    "pi-fixed": {"kp_t": [0.0, 0.0005, 0.001, 0.002], "ki_t": [0.005, 0.01, 0.02, 0.04, 0.08, 0.16],
                 "kp": [400.0, 800.0, 1600.0], "kd": [40.0, 80.0, 160.0]},
    "pi-hydraulic": {"kp_t": [0.0, 0.0005, 0.001], "ki_t": [0.01, 0.02, 0.04, 0.08, 0.16],
                     "deadband": [0.1, 0.25, 0.5, 1.0, 2.0], "kp": [800.0, 1600.0], "kd": [80.0, 160.0]},
    "model-based": {"max_rate": [0.5, 100.0], "fill_rate": [0.8, 100.0], "torque_weight": [0.01, 1.0, 10.0],
                    "q3_weight": [1.0, 10.0], "fluid_weight": [0.1, 1.0, 10.0]},
}
SEED0 = 10_000


def _run_batch(env_cls: type[BalArmBaseEnv], controller_cls: type[Controller], combos: list[tuple[float, ...]],
               keys: list[str], seeds: list[int], fixed_gains: dict[str, float],
               options: dict[str, Any] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(RMS pitch, failed) of every combination (rows) on every seed's task (columns), in one batch."""
    n_t = len(seeds)
    n = len(combos) * n_t
    venv = BalArmVectorEnv(env_cls, n)
    gains = {k: np.repeat([c[j] for c in combos], n_t) for j, k in enumerate(keys)}
    all_gains: dict[str, npt.ArrayLike] = {**fixed_gains, **gains}
    ctrl = controller_cls(action_dim=2, params=None, **all_gains)
    obs, _ = venv.reset(seed=[s for _ in combos for s in seeds], options=options)
    sq = np.zeros(n)
    steps = np.zeros(n)
    alive = np.ones(n, dtype=bool)
    failed = np.zeros(n, dtype=bool)
    state = None
    for _ in range(venv.max_episode_steps):
        act, state = ctrl.predict(obs, state)
        obs, _r, term, trunc, info = venv.step(act)
        sq += np.where(alive, info["pitch"] ** 2, 0.0)
        steps += alive
        failed |= alive & term
        alive &= ~(term | trunc)
        if not alive.any():
            break
    rms = np.sqrt(sq / np.maximum(steps, 1))
    rms[failed] = venv.config.pitch_limit
    return rms.reshape(len(combos), n_t), failed.reshape(len(combos), n_t)


def sweep(name: str, n_random: int = 16, grid: dict[str, list[float]] | None = None,
          fixed: dict[str, float] | None = None) -> dict[str, Any]:
    grid = grid or GRIDS[name]
    fixed = fixed or {}
    keys = list(grid)
    combos = list(itertools.product(*(grid[k] for k in keys)))
    cls = CONTROLLERS[name]
    t0 = time.perf_counter()
    paper, paper_fail = _run_batch(BalArmEnv, cls, combos, keys, [0], fixed)
    rand, rand_fail = _run_batch(BalArmRandomEnv, cls, combos, keys, [SEED0 + i for i in range(n_random)], fixed)
    scores = np.concatenate([paper, rand], axis=1)
    fails = np.concatenate([paper_fail, rand_fail], axis=1)
    objective = scores.mean(axis=1)
    best = int(np.argmin(objective))
    return {
        "gains": {**{k: float(v) for k, v in fixed.items()}, **dict(zip(keys, map(float, combos[best])))},
        "method": "grid sweep over the paper's scenario and BalArmRandom-v0 seeds "
                  f"{SEED0}..{SEED0 + n_random - 1}; objective: mean RMS pitch (failures count as the pitch limit)",
        "grid": grid,
        "objective": float(objective[best]),
        "paper_rms_pitch": float(paper[best, 0]),
        "random_rms_pitch_mean": float(rand[best].mean()),
        "failures": int(fails[best].sum()),
        "combinations": len(combos),
        "seconds": round(time.perf_counter() - t0, 1),
    }


def _finished(partial: Path, request: dict[str, Any]) -> list[str]:
    """The controllers an earlier, stopped run of the same request finished (``partial``'s record), else none."""
    try:
        rec = json.loads(partial.read_text())
    except (OSError, ValueError):
        return []
    return list(rec.get("done", [])) if isinstance(rec, dict) and rec.get("request") == request else []


def main(argv: Sequence[str] | None = None, progress: Callable[[str, str], object] = lambda where, saved: None) -> int:
    """``progress(point, saved)`` after each controller: what a stop now leaves (``agents.cli.with_stops``)."""
    import argparse
    ap = argparse.ArgumentParser(prog="balarm tune-baselines", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controllers", nargs="*", default=list(GRIDS), choices=list(GRIDS))
    ap.add_argument("--n-random", type=int, default=16, help="number of BalArmRandom-v0 tuning tasks")
    ap.add_argument("--out", default=str(GAINS_FILE), help="gains file to write")
    args = ap.parse_args(argv)
    out = Path(args.out)
    partial = out.with_name(out.name + ".partial")
    request = {"controllers": list(args.controllers), "n_random": args.n_random,
               "grids": {name: GRIDS[name] for name in args.controllers}}
    done = [n for n in _finished(partial, request) if n in args.controllers]
    if done:
        print(f"resuming: {', '.join(done)} already tuned by the stopped run of this command ({partial}); "
              f"kept in {out}")
    data = json.loads(out.read_text()) if out.exists() else {}
    for name in args.controllers:
        if name in done:
            continue
        res = sweep(name, args.n_random)
        data[name] = res
        print(f"{name:>13}: {res['gains']}  objective {res['objective']:.3e} rad "
              f"(paper {res['paper_rms_pitch']:.3e}, random {res['random_rms_pitch_mean']:.3e}, "
              f"failures {res['failures']}, {res['combinations']} combinations, {res['seconds']} s)")
        atomic_write(out, json.dumps(data, indent=2) + "\n")
        done.append(name)
        atomic_write(partial, json.dumps({"request": request, "done": done}) + "\n")
        rest = [n for n in args.controllers if n not in done]
        progress("controller", f"{', '.join(done)} tuned and written to {out}"
                 + (f"; rerun the same command to tune the rest ({', '.join(rest)})" if rest else ""))
    partial.unlink(missing_ok=True)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

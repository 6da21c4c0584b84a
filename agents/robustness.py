"""The robustness sweep: every controller and shipped agent under one real condition at a time, from none to
at least twice ``BalArmRough-v0``'s top level, on held-out random tasks (``balarm robustness``).

    balarm robustness [--policies ...] [--conditions ...] [--episodes 20] [--mpc-episodes 10] [--workers 2]
                      [--out robustness] [--figure docs/img/robustness.png] [--quick] [--max-steps N]

The tasks: ``BalArmRandom-v0`` (``--env BalArmRandom-v1``: each condition drawn from its own stream) with the
condition set through its env keywords, the benchmark's held-out
seeds 0, 1, ..., N-1 (``agents.benchmark``), the same seeds at every level, so that a policy's line
compares like with like. The levels (:data:`LEVELS`; ``--quick``: :data:`QUICK_LEVELS`, none and the top):

- ``sensor_noise``, ``sensor_bias``: factors 0, 0.5, 1, 2 of Rough's top vectors (``RoughLevels().noise_top``,
  ``bias_top``: per sensor entry, in units of its scale);
- ``action_delay``: 0 ... 4 control steps (Rough's top: 2);
- ``torque_lag``: 0, 5, 10, 20 ms (Rough's range: 2.5 ... 10 ms);
- ``road_class``: none, ISO 8608 class A, class B, at 0.5 m/s (Rough: class A at up to 0.5 m/s; B has
  four times A's displacement PSD, twice its amplitude);
- ``push_torque``: 0, 2.5, 5, 10 N·m (Rough's top: 5 N·m).

The zero level of every condition is the same ideal plant: it is computed once per policy (the cell
``ideal/0``). The MPCs are slow (2-3 s per 1000-step episode): they run ``--mpc-episodes`` of the seeds
(the first ones), the others ``--episodes``; the output says how many each had.

Each (policy, condition, level) cell runs in a pool of ``--workers`` processes and is written, complete
or not at all, to ``<out>/cells/<policy>__<condition>__<level>.json``; a rerun skips every cell already
there with the same settings (a stopped sweep resumes where it was; a cell written with other episodes,
seed or episode length is computed again). SIGINT and SIGTERM stop it at any moment (agents/runguard.py):
the workers are terminated at once (they ignore SIGINT: a Ctrl-C is the command's to handle), and it exits
130 or 143 with one line saying how many cells are saved. Then ``<out>/robustness.json`` (every cell's
means and spreads, pitch in rad), ``robustness.md`` (RMS pitch in mrad, policy by condition and level,
failures marked, and which policy each condition degrades most) and ``robustness.png`` (one panel per
condition: RMS pitch against the level, one line per policy, failures marked; ``--figure`` writes a copy
elsewhere), each written whole (a temporary file, then a rename: an earlier result is never torn).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from balarm_env._paths import atomic_write

from . import runguard
from ._args import pos_int, writable_dir, writable_path
from .progress import Bar, add_flag, bar
from .robustness_report import (  # noqa: F401  (the sweep's names: its report lives there)
    CONTROL_STEP_MS,
    ENV,
    FAMILIES,
    LINE_STYLES,
    MARKERS,
    MPCS,
    ROAD_SPEED,
    SHORT,
    SWEEPS,
    TITLES,
    UNITS,
    X_LABELS,
    Level,
    figure,
    from_markdown,
    is_mpc,
    label,
    level_text,
    level_value,
    markdown,
    rough_top,
    styles,
)

FIT_ENVS = ("BalArmRandom-v0", "BalArmRough-v0")   # a shipped agent trained on one of these fits the tasks
ENVS = ("BalArmRandom-v0", "BalArmRandom-v1")   # the tasks a sweep runs on (--env)
# each swept condition's levels, none first, in the keyword's units (the sensors': factors of Rough's top vectors):
# its entry of the conditions' table (balarm_env.envs.condition_specs: each one's Sweep)
LEVELS: dict[str, tuple] = {c: sw.levels for c, sw in SWEEPS.items()}
QUICK_LEVELS: dict[str, tuple] = {c: (v[0], v[-1]) for c, v in LEVELS.items()}
CONDITIONS = tuple(LEVELS)
IDEAL = ("ideal", "0")   # the cell every condition's zero level reads
def is_zero(level: Level) -> bool:
    return level is None or (not isinstance(level, str) and level == 0)


def level_kwargs(condition: str, level: Level) -> dict[str, Any]:
    """The env keywords of one condition at one level (the zero level: none, the ideal plant)."""
    if condition not in LEVELS:
        raise ValueError(f"unknown condition {condition!r}; conditions: {', '.join(CONDITIONS)}")
    if level is None or is_zero(level):
        return {}
    kwargs = SWEEPS[condition].kwargs
    return {condition: float(level)} if kwargs is None else kwargs(level)


def slug(name: str) -> str:
    """A policy's name as a file-name part: ``BalArmRandom-v0/dagger_ensemble`` gives
    ``BalArmRandom-v0+dagger_ensemble``."""
    return re.sub(r"[^A-Za-z0-9._+-]", "_", name.replace("/", "+"))


def default_policies() -> list[str]:
    """Every controller of ``baselines.CONTROLLERS`` but ``limit`` (a bound that plans each episode in advance,
    about 10 s a task: ``--policies limit`` adds it), then every shipped agent trained on random tasks."""
    from baselines import CONTROLLERS

    from .ship import shipped_agents
    return [c for c in CONTROLLERS if c != "limit"] + [a.name for a in shipped_agents() if a.env_id in FIT_ENVS]


def episodes_of(policy: str, episodes: int, mpc_episodes: int) -> int:
    return min(episodes, mpc_episodes) if is_mpc(policy) else episodes


def plan(policies: Iterable[str], levels: dict[str, tuple], episodes: int, mpc_episodes: int, seed: int = 0,
         max_steps: int | None = None, env: str = ENV) -> list[dict]:
    """The cells to run: per policy the ideal plant once (if any condition has a zero level), then each
    condition's other levels. Each cell is a dict of its settings (what a cell file must match to be reused)."""
    cells: list[dict] = []
    for pol in policies:
        n = episodes_of(pol, episodes, mpc_episodes)
        base = {"policy": pol, "env": env, "episodes": n, "seed": seed, "max_steps": max_steps}
        if any(is_zero(v) for vs in levels.values() for v in vs):
            cells.append(dict(base, condition=IDEAL[0], level=IDEAL[1], env_kwargs={}))
        for cond, vs in levels.items():
            for v in vs:
                if not is_zero(v):
                    cells.append(dict(base, condition=cond, level=label(v), env_kwargs=level_kwargs(cond, v)))
    return cells


def cell_path(out: Path, cell: dict) -> Path:
    return out / "cells" / f"{slug(cell['policy'])}__{cell['condition']}__{cell['level']}.json"


SETTINGS = ("policy", "env", "episodes", "seed", "max_steps", "condition", "level", "env_kwargs")


def load_cell(path: Path, cell: dict) -> dict | None:
    """The finished cell at ``path`` if it was computed with ``cell``'s settings, else None."""
    if not path.exists():
        return None
    try:
        done = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return done if all(done.get(k) == cell[k] for k in SETTINGS) else None


_POLICIES: dict = {}   # a worker's resolved policies, by (name, env id)


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")   # one core per worker (torch reads it at its import)


def run_cell(cell: dict, out: str) -> dict:
    """Evaluate one cell and write its file atomically; return the file's content. (Runs in a worker.)"""
    from balarm_env.evaluation import evaluate

    from .policy import resolve_policy
    pol = cell["policy"]
    key = (pol, cell["env"])
    if key not in _POLICIES:
        _POLICIES[key] = resolve_policy(pol, cell["env"])
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(1)
    kw = dict(cell["env_kwargs"])
    if cell["max_steps"] is not None:
        kw["max_episode_steps"] = cell["max_steps"]
    t0 = time.perf_counter()
    res = evaluate(_POLICIES[key], cell["env"], cell["episodes"], cell["seed"], kw, policy_name=pol)
    done = dict(cell, result={k: v for k, v in res.items() if k != "traces"}, wall_s=time.perf_counter() - t0)
    path = cell_path(Path(out), cell)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(done, indent=1) + "\n")
    return done


def _line(done: dict, k: int, total: int, what: str) -> str:
    a = done["result"]["aggregate"]
    return (f"[{k}/{total}] {done['policy']} {done['condition']}={done['level']}: rms_pitch "
            f"{1e3 * a['rms_pitch']['mean']:.3f} mrad, failures {round(a['failures']['mean'] * done['episodes'])}/"
            f"{done['episodes']} ({what})")


def sweep(cells: list[dict], out: Path, workers: int = 2, log: Callable[[str], object] = print,
          saved: Callable[[str], object] = lambda what: None, progress: bool = False) -> dict[tuple, dict]:
    """Every cell, from its file where one with the same settings is there, else computed (in a process pool
    of ``workers``, :class:`runguard.process_pool`; 1: in this process); by (policy, condition, level).
    ``saved(what)`` after each cell: what a stop now leaves (the stop's line). ``progress``: a bar over the
    cells on stderr (where it is a terminal: :mod:`agents.progress`)."""
    cells_bar = bar(len(cells), "robustness", "cell", progress)
    try:
        return _sweep(cells, out, workers, log, saved, cells_bar)
    finally:
        cells_bar.close()


def _sweep(cells: list[dict], out: Path, workers: int, log: Callable[[str], object],
           saved: Callable[[str], object], cells_bar: Bar) -> dict[tuple, dict]:
    done, todo = {}, []
    for c in cells:
        d = load_cell(cell_path(out, c), c)
        if d is None:
            todo.append(c)
        else:
            done[(c["policy"], c["condition"], c["level"])] = d
    total = len(cells)
    cells_bar.update(len(done))
    log(f"{len(done)} of {total} cells already in {out / 'cells'} (kept); {len(todo)} to run on {workers} worker(s)")
    todo.sort(key=lambda c: -c["episodes"] * (25 if is_mpc(c["policy"]) else 1))   # the slowest first
    k = len(done)

    def finished(d: dict) -> None:
        nonlocal k
        k += 1
        done[(d["policy"], d["condition"], d["level"])] = d
        log(_line(d, k, total, f"{d['wall_s']:.1f} s"))
        cells_bar.update()
        saved(f"the finished cells are saved in {out / 'cells'} ({k} of {total} reported); rerun the same "
              "command to resume")
        runguard.point("cell")
    if done:
        saved(f"the {len(done)} cells already in {out / 'cells'} are kept; rerun the same command to resume")
    if workers == 1 or len(todo) <= 1:
        for c in todo:
            finished(run_cell(c, str(out)))
        return done
    from concurrent.futures import as_completed
    # spawned (no fork of a process that may hold torch's threads); a stop terminates the workers at once
    with runguard.process_pool(workers, initializer=_worker_init, writes_in=(out / "cells",)) as pool:
        for f in as_completed([pool.submit(run_cell, c, str(out)) for c in todo]):
            finished(f.result())
    return done


def assemble(done: dict[tuple, dict], policies: Sequence[str], levels: dict[str, tuple], episodes: int,
             mpc_episodes: int, seed: int = 0, max_steps: int | None = None, env: str = ENV) -> dict:
    """The sweep's JSON: per policy and condition, one row per level (means and spreads over the episodes)."""
    results: dict = {}
    for pol in policies:
        results[pol] = {}
        for cond, vs in levels.items():
            rows = []
            for v in vs:
                key = (pol, *IDEAL) if is_zero(v) else (pol, cond, label(v))
                d = done[key]
                a = d["result"]["aggregate"]
                rows.append({"level": label(v), "value": v, "cell": f"{key[1]}/{key[2]}",
                             "env_kwargs": d["env_kwargs"], "episodes": d["episodes"],
                             "rms_pitch": a["rms_pitch"]["mean"], "rms_pitch_std": a["rms_pitch"]["std"],
                             "rms_pitch_after_1s": a["rms_pitch_after_1s"]["mean"],
                             "rms_pitch_after_1s_std": a["rms_pitch_after_1s"]["std"],
                             "failures": a["failures"]["mean"],
                             "failed_episodes": sum(m["failures"] for m in d["result"]["per_episode"]),
                             "us_per_action": d["result"].get("us_per_action"), "wall_s": d.get("wall_s")})
            results[pol][cond] = rows
    return {"env": env, "seed": seed, "episodes": {p: episodes_of(p, episodes, mpc_episodes) for p in policies},
            "seeds": {p: f"{seed}..{seed + episodes_of(p, episodes, mpc_episodes) - 1}" for p in policies},
            "max_steps": max_steps, "units": {"rms_pitch": "rad", "rms_pitch_after_1s": "rad",
                                              "failures": "fraction of the episodes"},
            "levels": {c: [label(v) for v in vs] for c, vs in levels.items()},
            "level_kwargs": {c: {label(v): level_kwargs(c, v) for v in vs} for c, vs in levels.items()},
            "road_speed": ROAD_SPEED, "rough_top": {c: label(v) for c, v in rough_top().items()},
            "note": note(policies, episodes, mpc_episodes),
            "results": results, "degradation": degradation(results)}


def note(policies: Iterable[str], episodes: int, mpc_episodes: int) -> str:
    slow = [p for p in policies if is_mpc(p)]
    n = min(episodes, mpc_episodes)
    head = (f"The MPCs ({', '.join(slow)}: 2-3 s per episode) run {n} episode(s) per cell, on the first "
            f"of the seeds; the others {episodes}; "
            if slow and n < episodes else "")
    return head + "every condition's zero level is the same ideal-plant cell"


def degradation(results: dict) -> dict:
    """Per condition and policy: RMS pitch at the condition's top level over its lowest level's."""
    out: dict = {}
    for pol, conds in results.items():
        for cond, rows in conds.items():
            if len(rows) > 1 and rows[0]["rms_pitch"] > 0:
                out.setdefault(cond, {})[pol] = rows[-1]["rms_pitch"] / rows[0]["rms_pitch"]
    return out


def write(data: dict, out: Path, fig_copy: str | None = None) -> list[Path]:
    """The JSON, the Markdown and the figure (and its copy), each written whole (``atomic_write``)."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "robustness.json", out / "robustness.md", out / "robustness.png"]
    atomic_write(paths[0], json.dumps(data, indent=1) + "\n")
    atomic_write(paths[1], markdown(data))
    atomic_write(paths[2], lambda p: figure(data, p))
    if fig_copy and Path(fig_copy).resolve() != paths[2].resolve():   # (--figure may name the out dir's own)
        Path(fig_copy).parent.mkdir(parents=True, exist_ok=True)
        atomic_write(fig_copy, lambda p: shutil.copyfile(paths[2], p))
        paths.append(Path(fig_copy))
    return paths


def run(policies: Iterable[str] | None = None, levels: dict[str, tuple] | None = None, episodes: int = 20,
        mpc_episodes: int = 10, seed: int = 0, out: str | Path = "robustness", workers: int = 2,
        max_steps: int | None = None, fig_copy: str | None = None, log: Callable[[str], object] = print,
        saved: Callable[[str], object] = lambda what: None, progress: bool = False, env: str = ENV) -> dict:
    """The sweep (resuming from ``out``'s cells), assembled and written; returns the JSON's content. ``saved``:
    what a stop would leave, kept up to date (:func:`sweep`)."""
    from .policy import resolve_policy
    policies = list(default_policies() if policies is None else policies)
    levels = LEVELS if levels is None else levels
    for c in levels:
        level_kwargs(c, levels[c][-1])   # an unknown condition: a ValueError before anything runs
    if episodes < 1 or mpc_episodes < 1 or workers < 1:
        raise ValueError(f"episodes, mpc_episodes and workers must be >= 1, got {episodes}, {mpc_episodes}, {workers}")
    for p in policies:   # an unknown policy, or one that does not fit the tasks: an error before anything runs
        resolve_policy(p, env)
    out = Path(out)
    cells = plan(policies, levels, episodes, mpc_episodes, seed, max_steps, env)
    log(note(policies, episodes, mpc_episodes))
    t0 = time.perf_counter()
    done = sweep(cells, out, workers, log, saved, progress)
    data = assemble(done, policies, levels, episodes, mpc_episodes, seed, max_steps, env)
    paths = write(data, out, fig_copy)
    saved(f"the sweep is complete in {out}")
    log(f"{len(cells)} cells in {time.perf_counter() - t0:.0f} s; wrote " + ", ".join(str(p) for p in paths))
    return data


def main(argv: list[str] | None = None) -> int:
    """0 done, 130/143 stopped by SIGINT/SIGTERM (the finished cells kept: a rerun resumes), 2 a refused request,
    1 a filesystem fault."""
    return runguard.run_command("balarm robustness", _main, argv, refused=(TypeError, FileNotFoundError))


def _main(argv: list[str] | None, state: dict[str, Any]) -> int:
    ap = argparse.ArgumentParser(prog="balarm robustness", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policies", nargs="+", default=None, metavar="POLICY",
                    help="controllers, shipped agents or saved-agent paths (default: every controller of "
                    "baselines.CONTROLLERS and every shipped agent trained on BalArmRandom-v0 or BalArmRough-v0)")
    ap.add_argument("--conditions", nargs="+", default=None, choices=CONDITIONS, metavar="CONDITION",
                    help=f"the conditions to sweep (default: all: {', '.join(CONDITIONS)})")
    ap.add_argument("--env", default=ENV, choices=ENVS,
                    help=f"the tasks (default {ENV}; BalArmRandom-v1 draws each condition from its own stream)")
    ap.add_argument("--episodes", type=pos_int, default=20, help="held-out seeds per cell: seed, seed + 1, ...")
    ap.add_argument("--mpc-episodes", type=pos_int, default=10, help="the MPCs' episodes per cell (they are slow)")
    ap.add_argument("--seed", type=int, default=0, help="the first seed (the benchmark's held-out seeds start at 0)")
    ap.add_argument("--workers", type=pos_int, default=2, help="processes running cells at once (1: this one)")
    ap.add_argument("--out", type=writable_dir, default="robustness",
                    help="directory of cells/, robustness.json, .md and .png (a rerun skips the cells already "
                    "there, so a stopped sweep resumes)")
    ap.add_argument("--figure", type=writable_path, default=None, metavar="PNG",
                    help="also write the figure here (docs/img/robustness.png)")
    ap.add_argument("--quick", action="store_true", help="two levels per condition: none and the top")
    ap.add_argument("--max-steps", type=pos_int, default=None,
                    help="end every episode after this many steps (a smoke test; default: the env's 1000, 10 s)")
    ap.add_argument("--plot-only", action="store_true",
                    help="run nothing: draw the figure (and --figure) again from --out's robustness.json")
    add_flag(ap)
    a = ap.parse_args(argv)
    if a.seed < 0:
        ap.error(f"--seed must be >= 0, got {a.seed}")
    levels = QUICK_LEVELS if a.quick else LEVELS
    if a.conditions:
        levels = {c: levels[c] for c in CONDITIONS if c in a.conditions}

    if a.plot_only:
        return replot(Path(a.out), a.figure)

    def saved(what: str) -> None:
        state["saved"] = what
    run(a.policies, levels, a.episodes, a.mpc_episodes, a.seed, a.out, a.workers, a.max_steps, a.figure,
        saved=saved, progress=not a.no_progress, env=a.env)
    return 0


def replot(out: Path, fig_copy: str | None = None) -> int:
    """``--plot-only``: the figure of ``out``'s robustness.json drawn again (and its copy at ``fig_copy``)."""
    src = out / "robustness.json"
    if not src.exists():
        raise FileNotFoundError(f"{src} does not exist: run the sweep first (--plot-only draws an earlier one)")
    data = json.loads(src.read_text())
    paths = [out / "robustness.png"] + ([Path(fig_copy)] if fig_copy else [])
    for p in paths:
        atomic_write(p, lambda tmp: figure(data, tmp))
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

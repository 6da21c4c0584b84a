"""Compile BalArm's numba code into numba's cache once: the environments' step, and the MPCs' solver, plan
fit and estimator.

    python -m agents.warmup        # prints the cache directory

On a 2-core machine, cold, the environments compile in about 30 s and the MPCs in about 90 s more; a warm
cache loads in seconds. ``make`` runs this once after the install (so the first ``make demo`` does not
compile), and ``tests/conftest.py`` before the tests (so no test process compiles on its own: otherwise both
xdist workers and every child with an empty cache would). A marker in the cache directory, named by a hash
of the controllers' sources and this file, makes a second run a no-op (``balarm_env`` names the directory
itself by a hash of its own sources); a lock makes a second warm-up wait for the first.
"""
from __future__ import annotations

import fcntl
import hashlib
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve()


def marker_name() -> str:
    """The marker's name: a hash of where the sources are (numba's cache keys its entries by each source file's
    path: a second checkout shares the directory but not the entries), of the controllers' sources (their
    compiled code) and of this file."""
    h = hashlib.sha1(str(HERE.parents[1]).encode())
    for f in [*sorted((HERE.parents[1] / "baselines").rglob("*.py")), HERE]:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return f"warmed-{h.hexdigest()[:16]}"


def warm(say: bool = True) -> tuple[Path, bool]:
    """(numba's cache directory, whether this call compiled); ``say``: one line on stderr before compiling."""
    import numba

    import balarm_env
    from balarm_env import _jit
    del balarm_env
    cache = Path(numba.config.CACHE_DIR)  # type: ignore[attr-defined]  # numba.config sets its names at run time
    if not _jit.CACHE_ENABLED:
        return cache, False
    with open(cache.parent / f"{cache.name}.warm.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)      # a second warm-up waits for the first, then finds the marker
        marker = cache / marker_name()
        if marker.exists():
            return cache, False
        if say:
            print(f"balarm: compiling the physics and the MPCs into numba's cache {cache} (about 2 minutes on "
                  "2 cores, once)", file=sys.stderr, flush=True)
        _compile()
        marker.write_text(f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n")
    return cache, True


PHYSICS_NOTICE = ("balarm: compiling the physics kernel into numba's cache (once after an install or an update: "
                  "about a minute on 2 cores; later runs start in seconds)")
MPC_NOTICE = "; the MPC solver compiles on its first use too (about 2 minutes more)"


def _cached(dispatcher: Any) -> bool:
    """Whether numba's on-disk cache holds a fresh entry of ``dispatcher`` (its index exists, is numba's
    version and names the source file's current stamp: what numba itself checks before it loads)."""
    cache = getattr(dispatcher, "_cache", None)
    cache = getattr(cache, "_inner", cache)             # balarm_env._jit wraps numba's cache
    cache_file = getattr(cache, "_cache_file", None)
    if cache_file is None:                              # no disk cache: it compiles in every process
        return False
    try:
        return bool(cache_file._load_index())           # {} when missing, stale or of another numba
    except Exception:   # an unreadable or corrupt index: numba compiles afresh (balarm_env._jit recovers)
        return False


def compile_notice(mpc: bool = False) -> str | None:
    """The one line to print before the first env is built when it will compile (None when numba's cache is
    warm: the warm-up's marker is there, or the env step's cache entry is fresh; or when there is no disk cache,
    which ``balarm_env`` already said in its own warning). ``mpc``: the command will run an MPC (its solver is
    checked too)."""
    import numba

    import balarm_env
    from balarm_env import _jit
    del balarm_env
    if not _jit.CACHE_ENABLED:
        return None
    if (Path(numba.config.CACHE_DIR) / marker_name()).exists():  # type: ignore[attr-defined]  # set at run time
        return None
    from balarm_env.envs import core
    physics = not _cached(core.env_step_rows)
    solver = False
    if mpc:
        from baselines.mpc import solver as mpc_solver
        solver = not _cached(mpc_solver.mpc_solve)
    if physics:
        return PHYSICS_NOTICE + (MPC_NOTICE if solver else "")
    if solver:
        return "balarm: compiling the MPC solver into numba's cache (once after an install: about 2 minutes on 2 cores)"
    return None


def _compile() -> None:
    """Every compiled entry point: each id's single and vector step, with and without the optional entries,
    and each MPC's first steps."""
    import gymnasium as gym

    import balarm_env
    from balarm_env.evaluation import evaluate
    from baselines import make_controller
    for env_id in balarm_env.ENV_IDS:
        kwargs: tuple[dict[str, Any], ...] = ({}, {"observe_action": True, "observe_commands": 2,
                                                      "observe_ground": True})
        for kw in kwargs:
            e = gym.make(env_id, **kw)
            e.reset(seed=0)
            e.step(np.zeros(e.action_space.shape, np.float32))
            v = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", **kw)
            v.reset(seed=0)
            v.step(np.zeros(v.action_space.shape, np.float32))
    for name, env_id in (("mpc-oracle", "BalArm-v0"), ("mpc", "BalArm-v0"), ("mpc", "BalArmRough-v0"),
                         ("limit", "BalArm-v0")):
        options = {"iterations": 1} if name == "limit" else {}
        evaluate(make_controller(name, env_id, **options), env_id, 1, 0, {"max_episode_steps": 3})


def main(argv: list[str] | None = None) -> int:
    t0 = time.perf_counter()
    where, compiled = warm()
    if compiled:
        print(f"balarm: compiled in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    print(where)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

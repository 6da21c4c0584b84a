"""``balarm bench``: step times of BalArm beside Gymnasium's own environments, in one process.

Everything is timed in this process, back to back, so the ratios hold on a noisy shared machine even when
the absolute numbers drift. Single envs are timed over their ``step`` calls only (resets happen outside
the timed region); vector envs are timed over whole ``step`` calls, autoresets included. Actions are
uniform random, drawn before the timed loop.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ._jit import njit
from ._paths import file_arg
from .envs.condition_specs import bench_conditions

if TYPE_CHECKING:
    import gymnasium as gym

_STARTUP = """
import time, sys
t0 = time.perf_counter()
import numpy as np, gymnasium as gym, balarm_env
env = gym.make("BalArm-v1")
env.reset(seed=0)
env.step(np.zeros(2, np.float32))
v = gym.make_vec("BalArm-v1", num_envs=2, vectorization_mode="vector_entry_point")
v.reset(seed=0)
v.step(np.zeros((2, 2), np.float32))
print(time.perf_counter() - t0)
"""


def _startup_time(cache_dir: str) -> float:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", _STARTUP], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def time_single(env: gym.Env[Any, Any], n_steps: int, seed: int = 0) -> float:
    """Mean seconds per env.step over n_steps random actions (resets excluded)."""
    rng = np.random.default_rng(seed)
    space: Any = env.action_space   # a Discrete (n) or a Box (low, high, shape), read by duck typing
    if hasattr(space, "n"):
        actions = rng.integers(0, space.n, n_steps)
    else:
        actions = rng.uniform(space.low, space.high, (n_steps, *space.shape)).astype(space.dtype)
    env.reset(seed=seed)
    total = 0.0
    step = env.step
    for a in actions:
        t0 = time.perf_counter()
        _, _, term, trunc, _ = step(a)
        total += time.perf_counter() - t0
        if term or trunc:
            env.reset()
    return total / n_steps


def time_vector(venv: gym.vector.VectorEnv[Any, Any, Any], n_steps: int, seed: int = 0) -> float:
    """Env-steps per second of a vector env over n_steps batched random steps (autoresets included)."""
    rng = np.random.default_rng(seed)
    space: Any = venv.single_action_space   # as in time_single
    n = venv.num_envs
    if hasattr(space, "n"):
        actions = rng.integers(0, space.n, (n_steps, n))
    else:
        actions = rng.uniform(space.low, space.high, (n_steps, n, *space.shape)).astype(space.dtype)
    venv.reset(seed=seed)
    venv.step(actions[0])
    t0 = time.perf_counter()
    for a in actions:
        venv.step(a)
    return n * n_steps / (time.perf_counter() - t0)


def time_kernel(n: int = 1024, reps: int = 50) -> float:
    """Microseconds per system per control step of the bare compiled kernel (batch of n)."""
    from .physics import Simulator
    from .physics import kernel as K
    sim = Simulator()
    eq = sim.reset()
    b = sim._b
    X = np.tile(b.X, (n, 1))
    T = np.zeros(n)
    tau = np.full(n, eq.tau3)
    u = np.zeros(n)
    plans = np.tile(b.plans, (n, 1, 1, 1))
    S = np.zeros((n, K.NS))
    K.step_batch(X, T, tau, u, plans, b.P, sim.dt, sim.n_substeps, S)
    t0 = time.perf_counter()
    for _ in range(reps):
        K.step_batch(X, T, tau, u, plans, b.P, sim.dt, sim.n_substeps, S)
    return (time.perf_counter() - t0) / (reps * n) * 1e6


@njit(cache=True, nogil=True)
def _spin(n: int) -> float:
    s = 0.0
    for i in range(n):
        s += math.sin(i * 1e-3) * math.cos(i * 2e-3)
    return s


def parallel_ceiling(n: int = 5_000_000, reps: int = 3) -> float:
    """What two threads give this machine right now: the speed-up of a compute-only compiled loop (no memory
    traffic, GIL released) run on two threads against twice on one. A shared or oversubscribed machine
    gives less than 2; the vector env's two-thread speed-up is to be read against this ceiling."""
    from concurrent.futures import ThreadPoolExecutor
    _spin(10)
    best = 0.0
    with ThreadPoolExecutor(1) as pool:
        for _ in range(reps):
            t0 = time.perf_counter()
            _spin(n)
            _spin(n)
            one = time.perf_counter() - t0
            t0 = time.perf_counter()
            f = pool.submit(_spin, n)
            _spin(n)
            f.result()
            best = max(best, one / (time.perf_counter() - t0))
    return best


def _per_step_vector(venv: gym.vector.VectorEnv[Any, Any, Any], n_steps: int) -> Callable[[], float]:
    rng = np.random.default_rng(0)
    space: Any = venv.single_action_space
    n = venv.num_envs
    shape = (n_steps, n) if hasattr(space, "n") else (n_steps, n, *space.shape)
    actions = (rng.integers(0, space.n, shape) if hasattr(space, "n")
               else rng.uniform(space.low, space.high, shape).astype(space.dtype))
    venv.reset(seed=0)

    def timed() -> float:
        t0 = time.perf_counter()
        for a in actions:
            venv.step(a)
        return (time.perf_counter() - t0) / (n * n_steps)
    return timed


def interleaved_ratio(subject: Callable[[], float], reference: Callable[[], float], rounds: int,
                      alternate: bool = False) -> dict[str, float]:
    """The median over ``rounds`` of subject's time over reference's, each round timing one right after the
    other (a drift of the machine hits both alike; with ``alternate`` the reference goes first in every second
    round, so that neither is always the one timed after the other); also each one's median time [s]."""
    subject()
    reference()
    pairs = []
    for k in range(rounds):
        if alternate and k % 2:
            b = reference()
            pairs.append((subject(), b))
        else:
            pairs.append((subject(), reference()))
    ratios = sorted(a / b for a, b in pairs)
    return {"ratio": float(np.median(ratios)), "low": ratios[0], "high": ratios[-1],
            "subject_s": float(np.median([a for a, _ in pairs])),
            "reference_s": float(np.median([b for _, b in pairs]))}


def reference_ratios(make_vector: Callable[[], Any], make_single: Callable[[], Any], rounds: int = 7,
                     quick: bool = False) -> dict[str, dict[str, float]]:
    """The two ratios that do not move with the machine: the BalArm vector env's (N = 1024, one thread) time
    per env-step over Gymnasium's ``CartPoleVectorEnv`` at N = 1024, and the single env's step over
    ``Pendulum-v1``'s, each measured interleaved in this process. ``make_vector``/``make_single`` build the
    BalArm envs (so that another checkout's envs can be measured by the same code)."""
    import gymnasium as gym
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv
    steps = 5 if quick else 20
    vec = interleaved_ratio(_per_step_vector(make_vector(), steps),
                            _per_step_vector(CartPoleVectorEnv(num_envs=1024), 10 * steps), rounds)
    single, pendulum = make_single(), gym.make("Pendulum-v1")
    n = 1_000 if quick else 5_000
    one = interleaved_ratio(lambda: time_single(single, n), lambda: time_single(pendulum, n), rounds)
    return {"vector_over_cartpole_vector": vec, "single_over_pendulum": one}


def _commit() -> str | None:
    """The git commit of this package's checkout (None for an installed copy)."""
    try:
        out = subprocess.run(["git", "-C", os.path.dirname(__file__), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


# the bench's "every condition on" row: BalArmRough-v0's top levels, a class-A road at 0.5 m/s and a bump (each
# condition's bench level in the conditions' table, balarm_env.envs.condition_specs)
ALL_CONDITIONS: dict[str, Any] = bench_conditions()


def run(quick: bool = False) -> dict[str, Any]:
    import gymnasium as gym
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    import balarm_env  # noqa: F401
    n_single = 5_000 if quick else 30_000
    res: dict[str, Any] = {"commit": _commit(), "date": time.strftime("%Y-%m-%d")}
    res["ratios"] = reference_ratios(
        lambda: gym.make_vec("BalArm-v1", num_envs=1024, vectorization_mode="vector_entry_point"),
        lambda: gym.make("BalArm-v1"), rounds=3 if quick else 7, quick=quick)
    with tempfile.TemporaryDirectory() as d:
        res["compile_cold_s"] = _startup_time(d)
        res["import_cached_s"] = min(_startup_time(d) for _ in range(3))
    envs = {"single_step_us": gym.make("BalArm-v1"), "pendulum_step_us": gym.make("Pendulum-v1"),
            "cartpole_step_us": gym.make("CartPole-v1")}
    for env in envs.values():
        time_single(env, 500)  # warm up
    for key, env in envs.items():
        res[key] = 1e6 * min(time_single(env, n_single, seed=s) for s in range(2))
    res["vector_env_steps_per_s"] = {}
    for n in (1, 64, 1024):
        v = gym.make_vec("BalArm-v1", num_envs=n, vectorization_mode="vector_entry_point")
        steps = max(20, (2_000 if quick else 10_000) // n)
        res["vector_env_steps_per_s"][str(n)] = max(time_vector(v, steps, seed=s) for s in range(2))
    res["vector_env_steps_per_s_threads"] = {}
    res["parallel_ceiling_2_threads"] = parallel_ceiling()
    for k in (1, 2):
        v = gym.make_vec("BalArm-v1", num_envs=1024, vectorization_mode="vector_entry_point", num_threads=k)
        res["vector_env_steps_per_s_threads"][str(k)] = max(time_vector(v, 4 if quick else 20, seed=s)
                                                           for s in range(2 if quick else 3))
        v.close()
    # every real condition on (BalArm-v1 with Rough's top levels and a road) against the same env with none
    res["conditions_on_kwargs"] = ALL_CONDITIONS
    on_off = {}
    for key, kw in (("off", {}), ("on", ALL_CONDITIONS)):
        v = gym.make_vec("BalArm-v1", num_envs=1024, vectorization_mode="vector_entry_point", **kw)
        on_off[key] = v
    res["conditions_steps_per_s"] = {"off": 0.0, "on": 0.0}
    for _ in range(2 if quick else 3):   # (alternated, so that a drift of the machine hits both alike)
        for key, v in on_off.items():
            res["conditions_steps_per_s"][key] = max(res["conditions_steps_per_s"][key],
                                                     time_vector(v, 4 if quick else 20, seed=0))
    for v in on_off.values():
        v.close()
    cp = CartPoleVectorEnv(num_envs=1024)
    res["cartpole_vector_env_steps_per_s"] = max(time_vector(cp, 200 if quick else 1000, seed=s) for s in range(2))
    res["kernel_us_per_env_step"] = min(time_kernel() for _ in range(3))
    # the vector env's time per env-step (one thread, N = 1024) over the bare kernel's
    res["vector_env_over_kernel"] = 1e6 / res["vector_env_steps_per_s_threads"]["1"] / res["kernel_us_per_env_step"]
    return res


def ratio_rows(res: dict[str, Any]) -> list[str]:
    """The table's first rows: the ratios to Gymnasium's references (what docs/speed.md keeps per release)."""
    r = res["ratios"]
    v, s1 = r["vector_over_cartpole_vector"], r["single_over_pendulum"]
    th = res.get("vector_env_steps_per_s_threads", {})
    rows = [f"| **BalArm-v1 vector env (N = 1024, one thread) per env-step / `CartPoleVectorEnv` (N = 1024)** | "
            f"{1e6 * v['subject_s']:.2f} µs / {1e6 * v['reference_s']:.3f} µs | **{v['ratio']:.1f}×** "
            f"({v['low']:.1f}–{v['high']:.1f}) |",
            f"| **`gym.make(\"BalArm-v1\")` step / `gym.make(\"Pendulum-v1\")` step** | "
            f"{1e6 * s1['subject_s']:.1f} µs / {1e6 * s1['reference_s']:.1f} µs | **{s1['ratio']:.2f}×** "
            f"({s1['low']:.2f}–{s1['high']:.2f}) |"]
    if "1" in th and "2" in th:
        rows.append(f"| two threads (`num_threads=2`, N = 1024) / one | {th['2']:,.0f} / {th['1']:,.0f} env-steps/s | "
                    f"{th['2'] / th['1']:.2f}× |")
    return rows


def table(res: dict[str, Any]) -> str:
    p = res["pendulum_step_us"]
    c = res["cartpole_vector_env_steps_per_s"]
    v = res["vector_env_steps_per_s"]
    rows = [
        "| measurement | value | ratio |",
        "|---|---|---|",
        *ratio_rows(res),
        f"| `gym.make(\"BalArm-v1\")` step | {res['single_step_us']:.1f} µs | "
        f"{res['single_step_us'] / p:.2f}× Pendulum-v1 |",
        f"| `gym.make(\"Pendulum-v1\")` step | {p:.1f} µs | 1.00× |",
        f"| `gym.make(\"CartPole-v1\")` step | {res['cartpole_step_us']:.1f} µs | "
        f"{res['cartpole_step_us'] / p:.2f}× Pendulum-v1 |",
    ]
    single = 1e6 / res["single_step_us"]
    for n, sps in v.items():
        rows.append(f"| BalArm-v1 vector env, N = {n} | {sps:,.0f} env-steps/s | {sps / single:.1f}× the single env |")
    th = res["vector_env_steps_per_s_threads"]
    for k, sps in th.items():
        rows.append(f"| BalArm-v1 vector env, N = 1024, `num_threads={k}` | {sps:,.0f} env-steps/s | "
                    f"{sps / th['1']:.2f}× one thread; {1e6 / sps:.2f} µs per env-step = "
                    f"{1e6 / sps / res['kernel_us_per_env_step']:.2f}× the bare kernel |")
    if "parallel_ceiling_2_threads" in res:
        rows.append(f"| this machine's two-thread ceiling (a compute-only loop on 2 threads) | "
                    f"{res['parallel_ceiling_2_threads']:.2f}× one thread | vector env: "
                    f"{th['2'] / th['1'] / res['parallel_ceiling_2_threads']:.2f} of the ceiling |")
    if "conditions_steps_per_s" in res:
        cs = res["conditions_steps_per_s"]
        rows.append(f"| BalArm-v1 vector env, N = 1024, every real condition on (noise, bias, 2-step delay, 10 ms "
                    f"lag, class-A road at 0.5 m/s, a bump, pushes) | {cs['on']:,.0f} env-steps/s | "
                    f"{cs['off'] / cs['on']:.2f}× the time per env-step with none ({cs['off']:,.0f} env-steps/s) |")
    rows += [
        f"| CartPoleVectorEnv, N = 1024 | {c:,.0f} env-steps/s | {c / th['1']:.0f}× BalArm's N = 1024 (one thread) |",
        f"| bare kernel `step_batch` (RK4, 4 × 2.5 ms), N = 1024 | {res['kernel_us_per_env_step']:.2f} µs per "
        "env-step | – |",
        f"| numba cold compile (import → first steps) | {res['compile_cold_s']:.1f} s | – |",
        f"| start-up with a warm numba cache | {res['import_cached_s']:.2f} s | – |",
    ]
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="balarm bench", description=__doc__)
    ap.add_argument("--json", default=None, type=file_arg,
                    help="write the numbers to this JSON file (checked before the benchmark runs)")
    ap.add_argument("--quick", action="store_true", help="fewer steps (a smoke run; noisier)")
    ap.add_argument("--against", metavar="COMMIT", default=None,
                    help="instead: this tree's BalArm-v0 (vector env and single env) timed against COMMIT's, taken "
                         "from git, in one process, alternating (balarm_env.bench_ab)")
    ap.add_argument("--pairs", type=int, default=7, help="with --against: alternating pairs (default 7)")
    a = ap.parse_args(argv)
    if a.against:
        from . import bench_ab
        if a.pairs < 1:
            ap.error(f"--pairs must be at least 1, got {a.pairs}")
        try:
            res = bench_ab.run(a.against, a.pairs)
        except ValueError as e:
            ap.exit(2, f"balarm bench: error: {e}\n")
        res.update(commit=_commit(), date=time.strftime("%Y-%m-%d"))
        print(f"commit {res['commit'] or '(not a git checkout)'} against {a.against}, {res['date']}")
        print(bench_ab.table(res))
    else:
        res = run(quick=a.quick)
        print(f"commit {res['commit'] or '(not a git checkout)'}, {res['date']}")
        print(table(res))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=2)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The MPCs' speed and a small demonstration table, and their command line (``python -m baselines.mpc``)."""
from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from .solver import DT

__all__ = ["benchmark", "demo_table", "main"]


def benchmark(steps: int = 300, env_id: str = "BalArm-v1", seed: int = 0,
              names: Sequence[str] = ("mpc", "mpc-oracle")) -> dict[str, dict[str, float]]:
    """Milliseconds per control step (the whole ``predict``: estimation, plan fit and one iLQR iteration;
    the reset's iterations and the first steps excluded) over ``steps`` steps of an episode, on one core."""
    import gymnasium as gym

    from .. import make_controller
    from .controllers import _MPCBase
    out: dict[str, dict[str, float]] = {}
    for name in names:
        env = gym.make(env_id)
        pol = make_controller(name, env)   # the env's action space, no second env
        if not isinstance(pol, _MPCBase):
            raise ValueError(f"{name!r} is not an MPC controller (mpc, mpc-oracle)")
        pol.bind(env)
        obs, _ = env.reset(seed=seed)
        state, start = None, np.ones(1, bool)
        times = []
        warmup = 10   # the reset's iterations and the first loads of compiled functions
        for k in range(steps + warmup + 1):
            t = time.perf_counter()
            a, state = pol.predict(obs, state, start)
            if k > warmup:
                times.append(time.perf_counter() - t)
            start = np.zeros(1, bool)
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        env.close()
        ms = np.array(times) * 1e3
        out[name] = {"mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)),
                     "p95_ms": float(np.percentile(ms, 95)), "steps": len(ms), "horizon": pol.config.horizon}
    return out


def demo_table(random_tasks: int = 3, policies: Sequence[str] = ("mpc-oracle", "mpc", "pi-hydraulic")) -> str:
    """The MPCs beside pi-hydraulic on the paper's scenario and a few BalArmRandom-v0 tasks (seeds 0...)."""
    from balarm_env.evaluation import evaluate, format_table

    from .. import make_controller
    res = []
    for env_id, n in (("BalArm-v0", 1), ("BalArmRandom-v0", random_tasks)):
        if n < 1:
            continue
        for name in policies:
            res.append(evaluate(make_controller(name, env_id), env_id, n, 0, policy_name=name))
    note = ("mpc-oracle knows the true task and state (an upper bound, not a fair baseline); mpc acts from "
            "the observation only.")
    return format_table(res) + "\n\n" + note


def main(argv: Sequence[str] | None = None, prog: str = "balarm mpc-bench") -> int:
    """The command line: ``--bench`` (ms per control step), ``--demo`` (the table; also without flags)."""
    import argparse
    ap = argparse.ArgumentParser(prog=prog, description="MPC baselines of BalArm.")
    ap.add_argument("--bench", action="store_true", help="print the time per control step")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--env", default="BalArm-v1")
    ap.add_argument("--demo", action="store_true", help="the MPCs on the paper's scenario and 3 random tasks")
    a = ap.parse_args(argv)
    if a.bench:
        import numba
        numba.set_num_threads(1)
        for name, r in benchmark(a.steps, a.env).items():
            print(f"{name} on {a.env}: {r['mean_ms']:.2f} ms per control step (median {r['median_ms']:.2f}, "
                  f"95th percentile {r['p95_ms']:.2f}; {r['steps']} steps, horizon {r['horizon']} x "
                  f"{DT * 1e3:g} ms, one core)")
    if a.demo or not a.bench:
        print(demo_table())
    return 0


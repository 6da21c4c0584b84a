"""``make demo``: the project's main job, in about 2 minutes on a quiet 2-core machine (after the install,
which compiles the physics once).

1. The paper's scenario with the compensating arm held still and the valves closed: the model's check
   values and a PNG of pitch, bounce deviation and error torque.
2. ``balarm reproduce``: the paper's Table 2 and Figs. 10-16 on the corrected model.
3. The evaluation table of every classical baseline and every shipped agent on the paper's scenario, on
   ``--random-episodes`` ``BalArmRandom-v0`` tasks and on ``--rough-episodes`` ``BalArmRough-v0`` tasks
   (seeds 0, 1, ...), with its bar chart.
4. The MPCs (``mpc-oracle``, which knows the true task, and the sensor-only ``mpc``) beside ``pi-hydraulic``
   on the paper's scenario and ``--mpc-episodes`` random tasks.

Each part says when it starts and how long it took; each row of the evaluation prints as it finishes.
"""
from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from balarm_env.physics import Equilibrium, Params, Simulator, arm_moments, paper_scenario, static_equilibrium
from balarm_env.physics import kernel as K

from .benchmark import Rows


def held_arm_episode(params: Params | None = None, kp: float = 400.0, kd: float = 40.0
                     ) -> tuple[Equilibrium, np.ndarray]:
    """Run the paper's 10 s scenario holding q3 at its start by PD + gravity feed-forward; return arrays."""
    sc = paper_scenario()
    sim = Simulator(params)
    eq = sim.reset(sc.plan, q3=sc.q3_start, fluid_mass=sc.fluid_start)
    n = round(sc.duration / sim.dt)
    rows = []
    for _ in range(n):
        x = sim.state
        tau = float(np.clip(eq.tau3 - kp * (x[K.X_Q3] - sc.q3_start) - kd * x[K.X_Q3D],
                            -sim.params.tau_max, sim.params.tau_max))
        s = sim.step(tau, 0.0)
        x = sim.state
        rows.append((sim.t, x[K.X_TH], x[K.X_Y] - eq.y, s.t_arms, s.t_main, s.t_comp))
    return eq, np.array(rows)


def check_values(params: Params | None = None) -> dict[str, Any]:
    params = params or Params()
    sc = paper_scenario()
    q1, q2 = sc.plan.starts
    t_main, t_comp, _ = arm_moments([0.0, 0.0, q1, q2, sc.q3_start], fluid_mass=sc.fluid_start, params=params)
    eq = static_equilibrium(q1, q2, sc.q3_start, sc.fluid_start, params)
    return {"main_arm_moment_Nm": t_main, "comp_arm_moment_Nm": t_comp, "net_moment_Nm": t_main + t_comp,
            "static_bounce_mm": 1e3 * eq.y, "static_pitch_rad": eq.theta,
            "initial_error_torque_at_equilibrium_Nm": eq.t_main + eq.t_comp}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="make demo", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results", help="output directory")
    ap.add_argument("--random-episodes", type=int, default=5, help="BalArmRandom-v0 tasks in the table")
    ap.add_argument("--rough-episodes", type=int, default=5, help="BalArmRough-v0 tasks in the table")
    ap.add_argument("--mpc-episodes", type=int, default=2, help="BalArmRandom-v0 tasks in the MPC table")
    ap.add_argument("--held-arm-only", action="store_true", help="only the check values and the held-arm run")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    parts = 1 if args.held_arm_only else 4

    def part(k: int, what: str) -> None:
        print(f"\n== [{k}/{parts}] {what} (at {time.perf_counter() - t0:.0f} s) ==", flush=True)

    part(1, "the paper's scenario with the compensating arm held still")
    held_arm(args.out)
    if args.held_arm_only:
        return 0
    from baselines.reproduce import main as reproduce
    part(2, "balarm reproduce: the paper's study on the corrected model")
    reproduce(["--out", os.path.join(args.out, "reproduce")])
    episodes = {"BalArm-v0": 1, "BalArmRandom-v0": args.random_episodes, "BalArmRough-v0": args.rough_episodes}
    episodes = {e: n for e, n in episodes.items() if n > 0}
    part(3, "evaluation: the classical baselines and every shipped agent, on "
         + ", ".join(f"{e} ({n} episode{'s' if n > 1 else ''}, seeds 0-{n - 1})" for e, n in episodes.items()))
    from .benchmark import run, write
    res = run(episodes, include_mpc=False, rows=_Shown())
    print(write(res, Path(args.out) / "demo_benchmark"))
    print(f"wrote {Path(args.out) / 'demo_benchmark'}/benchmark.md, benchmark.json, benchmark.png")
    part(4, "MPC: the oracle (knows the true task: the floor) and the sensor-only MPC, beside pi-hydraulic")
    from baselines.mpc import demo_table
    print(demo_table(random_tasks=args.mpc_episodes))
    print(f"\ndone in {time.perf_counter() - t0:.0f} s; outputs in {args.out}/")
    return 0


class _Shown(Rows):
    """The benchmark's rows, each printed as it finishes (the demo's progress)."""

    def get(self, key: list[Any], compute: Callable[[], dict]) -> dict:
        t = time.perf_counter()
        row = super().get(key, compute)
        n = key[2]
        print(f"  {row['policy'].split(' (')[0]:<18} {key[0]:<16} {n} episode{'s' if n > 1 else ''} "
              f"in {time.perf_counter() - t:.1f} s", flush=True)
        return row


def held_arm(out: str) -> None:
    cv = check_values()
    ref = {"main_arm_moment_Nm": -23.5, "comp_arm_moment_Nm": 17.8, "net_moment_Nm": -5.7,
           "static_bounce_mm": -3.62}
    print("the model's check values (base level, at the start configuration; docs/model.md)")
    print(f"{'quantity':<28}{'model':>12}{'reference':>12}")
    for k, v in ref.items():
        print(f"{k:<28}{cv[k]:>12.3f}{v:>12.2f}")
    print(f"static pitch {cv['static_pitch_rad']:.5f} rad; error torque at the pitched equilibrium "
          f"{cv['initial_error_torque_at_equilibrium_Nm']:.2f} N m")
    _eq, r = held_arm_episode()
    os.makedirs(out, exist_ok=True)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    ax[0].plot(r[:, 0], r[:, 1])
    ax[0].set_ylabel("pitch θ [rad]")
    ax[1].plot(r[:, 0], 1e3 * r[:, 2])
    ax[1].set_ylabel("bounce − static [mm]")
    ax[2].plot(r[:, 0], r[:, 3], label="T_arms (error torque)")
    ax[2].plot(r[:, 0], r[:, 4], "--", label="T_main")
    ax[2].plot(r[:, 0], r[:, 5], ":", label="T_comp")
    ax[2].set_ylabel("moment on base [N·m]")
    ax[2].set_xlabel("time [s]")
    ax[2].legend(loc="best", fontsize=8)
    fig.suptitle("Paper's scenario, compensating arm held still, valves closed")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    path = os.path.join(out, "held_arm.png")
    fig.savefig(path, dpi=110)
    print(f"max |pitch| {np.abs(r[:, 1]).max():.5f} rad, max |bounce dev| {1e3 * np.abs(r[:, 2]).max():.4f} mm, "
          f"final error torque {r[-1, 3]:.2f} N m")
    print(f"wrote {path}")


if __name__ == "__main__":
    raise SystemExit(main())

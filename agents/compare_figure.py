"""One random task, several policies overlaid: pitch, bounce, compensating torque and bellows fill.

    python -m agents.compare_figure [--env BalArmRandom-v0] [--seed 0] [--out docs/img/mpc_compare.png]

Default policies: ``mpc-oracle`` (knows the true task: the floor), ``mpc`` (sensors only), the best shipped
agent for the env (``agents/trained/BalArmRandom-v0/dagger_ensemble``) and ``pi-hydraulic``; every one runs
through the evaluation harness on the same seed.

SIGINT and SIGTERM stop it at any moment with one line, exit 130 or 143 (agents/runguard.py). Nothing is kept
from a stopped run (its episodes take seconds: rerun the same command), and the figure is written whole (a
temporary file, then a rename), so an earlier one is never torn.
"""
from __future__ import annotations

import argparse
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from balarm_env._paths import atomic_write
from balarm_env.evaluation import episode_metrics, run_episode, with_observation_kwargs

from . import runguard
from .policy import resolve_policy

DEFAULT = ("mpc-oracle", "mpc", "agents/trained/BalArmRandom-v0/dagger_ensemble", "pi-hydraulic")


def traces(policies: Iterable[str], env_id: str, seed: int) -> dict[str, dict[str, Any]]:
    out = {}
    for name in policies:
        policy = resolve_policy(name, env_id)
        env = gym.make(env_id, **with_observation_kwargs(policy, None))
        tr = run_episode(env, policy, seed)
        out[Path(name).name if "/" in name else name] = tr
        env.close()
        runguard.point("trace")
    return out


def figure(trs: dict[str, dict[str, Any]], title: str, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    for name, tr in trs.items():
        m = episode_metrics(tr)
        t = np.asarray(tr["time"])
        lab = f"{name} (RMS pitch {1e3 * m['rms_pitch']:.2f} mrad, after 1 s {1e3 * m['rms_pitch_after_1s']:.2f})"
        ax[0].plot(t, 1e3 * np.asarray(tr["pitch"]), label=lab, lw=1.2)
        ax[1].plot(t, 1e6 * np.asarray(tr["bounce"]), lw=1.0)
        ax[2].plot(t, tr["tau3"], lw=0.9)
        ax[3].plot(t, tr["fluid_mass"], lw=1.2)
    ax[0].set_ylabel("pitch θ [mrad]")
    ax[1].set_ylabel("bounce − static [µm]")
    ax[2].set_ylabel("torque τ3 [N·m]")
    ax[3].set_ylabel("bellows fill [kg]")
    ax[3].set_xlabel("time [s]")
    ax[0].legend(fontsize=7, loc="best")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda p: fig.savefig(p, dpi=100))   # (p ends in path's name: the same format)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """0 done, 130/143 stopped by SIGINT/SIGTERM, 2 a refused request, 1 a filesystem fault."""
    return runguard.run_command("balarm compare-figure", _main, argv, refused=(TypeError, FileNotFoundError))


def _main(argv: list[str] | None, state: dict[str, Any]) -> int:
    ap = argparse.ArgumentParser(prog="balarm compare-figure", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="BalArmRandom-v1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policies", nargs="+", default=list(DEFAULT))
    ap.add_argument("--out", default="docs/img/mpc_compare.png")
    a = ap.parse_args(argv)
    state["saved"] = (f"nothing was saved ({a.out} is as it was; the episodes take seconds: rerun the same "
                      "command)")
    trs = traces(a.policies, a.env, a.seed)
    figure(trs, f"{a.env}, seed {a.seed} (mpc-oracle knows the true task; the others act from the sensors)",
           Path(a.out))
    state["saved"] = f"{a.out} is complete"
    for name, tr in trs.items():
        m = episode_metrics(tr)
        print(f"{name}: rms_pitch {m['rms_pitch']:.3e} rad, after 1 s {m['rms_pitch_after_1s']:.3e}, "
              f"max_abs_bounce {m['max_abs_bounce']:.3e} m, return {m['return']:.1f}")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

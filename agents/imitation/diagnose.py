"""``balarm diagnose STUDENT``: which of a distilled student's actions keeps it from its teacher.

Runs the harness on the same seeds for the student, its teacher (``mpc-oracle``), and the two hybrids
that take one action component from each: the student's torque with the teacher's valve, and the
teacher's torque with the student's valve. The teacher solves at every step of every hybrid episode (its
warm start follows the executed actions, as when it labels DAgger data), so a hybrid differs from the
student in one action component only. The hybrid that closes the gap names the component to work on.

    balarm diagnose agents/trained/BalArmRandom-v0/dagger_ensemble --episodes 30 --seed 600000

The seeds should be neither the benchmark's (0 …) nor those a model was selected on (500 000 …).
"""
from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import numpy.typing as npt

from .._args import json_object, nonneg_int, pos_int
from ..policy import TRUST_HELP

if TYPE_CHECKING:
    import gymnasium as gym

    from baselines import MPCOracle

    from ..policy import SB3Policy

__all__ = ["Hybrid", "diagnose", "main"]

COMPONENTS = ("torque", "valve")


class Hybrid:
    """Acts with the teacher's action components in ``from_teacher`` (indices) and the student's others.

    The teacher is bound to the env and solves at every step, whichever action is executed."""

    def __init__(self, student: SB3Policy, teacher: MPCOracle, from_teacher: Iterable[int]) -> None:
        self.student, self.teacher = student, teacher
        self.from_teacher = tuple(int(i) for i in from_teacher)
        self.observation_kwargs = getattr(student, "observation_kwargs", None)
        names = "+".join(COMPONENTS[i] for i in self.from_teacher) or "none"
        self.name = f"{getattr(student, 'name', 'student')} with the teacher's {names}"
        self._state: np.ndarray | None = None

    def bind(self, env: gym.Env[Any, Any]) -> None:
        self.teacher.bind(env)
        self._state = None

    def predict(self, observation: npt.ArrayLike, state: np.ndarray | None = None,
                episode_start: np.ndarray | None = None, deterministic: bool = True) -> tuple[np.ndarray, None]:
        # the teacher keeps its own state (its warm start); episode_start tells it when an episode begins
        a_t, self._state = self.teacher.predict(observation, state=self._state, episode_start=episode_start,
                                                deterministic=True)
        a_s, _ = self.student.predict(observation, deterministic=True)
        a = np.array(a_s, dtype=np.float32).reshape(-1)
        take = list(self.from_teacher)
        a[take] = np.asarray(a_t, dtype=np.float32).reshape(-1)[take]
        return a, None


def diagnose(student_path: str, env_id: str = "BalArmRandom-v1", episodes: int = 30, seed: int = 600_000,
             teacher_kwargs: dict[str, Any] | None = None,
             env_kwargs: dict[str, Any] | None = None, trust: bool | None = None) -> list[dict[str, Any]]:
    """Harness scores (mean RMS pitch, after 1 s, return, failures) of the student, the teacher and the two
    hybrids, on seeds ``seed`` … ``seed + episodes - 1`` (``env_kwargs``: more keywords of the env, beside
    the student's observation keywords, e.g. ``max_episode_steps``; ``trust``: ``agents.policy.check_pickles``
    for a student from outside the shipped agents)."""
    from balarm_env.evaluation import evaluate
    from baselines import make_controller

    from ..policy import load_policy
    student = load_policy(student_path, env_id, trust=trust)
    rows = []
    for label, take in (("student", None), ("teacher (mpc-oracle)", (0, 1)),
                        ("student torque, teacher valve", (1,)), ("teacher torque, student valve", (0,))):
        policy = student if take is None else Hybrid(student, cast("MPCOracle", make_controller(
            "mpc-oracle", env_id, **(teacher_kwargs or {}))), take)
        res = evaluate(policy, env_id, episodes, seed, env_kwargs)   # with the student's observation keywords
        agg = res["aggregate"]
        rows.append({"policy": label, "rms_pitch": agg["rms_pitch"]["mean"],
                     "rms_pitch_after_1s": agg["rms_pitch_after_1s"]["mean"], "return": agg["return"]["mean"],
                     "failures": round(agg["failures"]["mean"] * episodes),
                     "per_episode_rms_pitch": [m["rms_pitch"] for m in res["per_episode"]]})
    return rows


def format_rows(rows: list[dict[str, Any]]) -> str:
    out = ["| policy | RMS pitch [mrad] | after 1 s [mrad] | return | failures |", "|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['policy']} | {1e3 * r['rms_pitch']:.3f} | {1e3 * r['rms_pitch_after_1s']:.3f} | "
                   f"{r['return']:.0f} | {r['failures']} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="balarm diagnose", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("student", help="a saved student (directory with model.zip and vecnormalize.pkl)")
    ap.add_argument("--env", default="BalArmRandom-v1")
    ap.add_argument("--episodes", type=pos_int, default=30)
    ap.add_argument("--seed", type=nonneg_int, default=600_000)
    ap.add_argument("--teacher-kwargs", type=json_object, default="{}", help="JSON object of the teacher's options")
    ap.add_argument("--env-kwargs", type=json_object, default="{}",
                    help='JSON object of more env keywords (e.g. {"max_episode_steps": 300} for shorter episodes)')
    ap.add_argument("--json", default=None, help="also write the rows (with per-episode RMS pitch) here")
    ap.add_argument("--trust", action="store_true", help=TRUST_HELP)
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    import torch
    torch.set_num_threads(1)
    try:
        rows = diagnose(args.student, args.env, args.episodes, args.seed, args.teacher_kwargs, args.env_kwargs,
                        trust=args.trust)
    except (ValueError, FileNotFoundError) as e:   # an untrusted student (UntrustedFileError), one that does not load
        print(f"balarm diagnose: error: {e}", file=sys.stderr)
        return 2
    print(format_rows(rows))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

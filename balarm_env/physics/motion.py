"""Prescribed main-arm motions.

A :class:`MotionPlan` is a list of smooth segments for each main joint (q1, q2). Each segment moves its
joint from one angle to another between two times with a cycloidal or a quintic (minimum-jerk) profile,
so velocity and acceleration are zero at both ends of every segment. Positions, velocities and
accelerations all come from the compiled :func:`balarm_env.physics.kernel.plan_eval`, the same function
the simulator uses, so they cannot disagree.

The paper's "ramp through 50°" has infinite acceleration at its corners; BalArm smooths it with a
cycloidal profile over the same 3 s (docs/model.md, erratum 6).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import kernel

__all__ = ["Segment", "MotionPlan", "SHAPES", "paper_motion"]

SHAPES = {"cycloidal": 0.0, "quintic": 1.0}
_DEG = math.pi / 180.0


@dataclass(frozen=True)
class Segment:
    """One smooth move of one joint: from ``q_from`` at ``t_start`` to ``q_to`` at ``t_end`` [s, rad]."""

    t_start: float
    t_end: float
    q_from: float
    q_to: float
    shape: str = "cycloidal"

    def __post_init__(self) -> None:
        for name in ("t_start", "t_end", "q_from", "q_to"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"Segment.{name} must be finite, got {getattr(self, name)!r}")
        if not self.t_end > self.t_start:
            raise ValueError(f"Segment.t_end ({self.t_end}) must be after t_start ({self.t_start})")
        if self.shape not in SHAPES:
            raise ValueError(f"Segment.shape must be one of {sorted(SHAPES)}, got {self.shape!r}")


class MotionPlan:
    """Planned motion of the two main joints: a start angle and time-ordered segments per joint.

    >>> plan = MotionPlan(q1_start=0.35, q2_start=-1.57)       # both joints held still
    >>> q, qd, qdd = plan.evaluate(1.0)
    """

    def __init__(self, q1_start: float, q2_start: float,
                 q1_segments: Sequence[Segment] = (), q2_segments: Sequence[Segment] = (),
                 max_segments: int | None = None) -> None:
        starts = (float(q1_start), float(q2_start))
        for name, v in zip(("q1_start", "q2_start"), starts):
            if not math.isfinite(v):
                raise ValueError(f"MotionPlan.{name} must be finite, got {v!r}")
        self.starts = starts
        self.segments = (tuple(q1_segments), tuple(q2_segments))
        for j, segs in enumerate(self.segments):
            prev_end, prev_q = -math.inf, starts[j]
            for s in segs:
                if not isinstance(s, Segment):
                    raise TypeError(f"MotionPlan segments must be Segment, got {type(s).__name__}")
                if s.t_start < prev_end:
                    raise ValueError(f"joint q{j + 1}: segments overlap or are out of order at t={s.t_start}")
                if abs(s.q_from - prev_q) > 1e-12:
                    raise ValueError(f"joint q{j + 1}: segment at t={s.t_start} starts at {s.q_from} rad "
                                     f"but the joint is at {prev_q} rad there (plans must be continuous)")
                prev_end, prev_q = s.t_end, s.q_to
        k = max(1, len(self.segments[0]), len(self.segments[1]))
        if max_segments is not None:
            if max_segments < k:
                raise ValueError(f"max_segments={max_segments} is fewer than the plan's {k} segments")
            k = max_segments
        self.array = self._pack(k)

    def _pack(self, k: int) -> np.ndarray:
        a = np.zeros((2, k, 5))
        for j in range(2):
            a[j, :, 0] = np.inf
            a[j, :, 1] = np.inf
            a[j, :, 2] = self.starts[j]
            a[j, :, 3] = self.starts[j]
            q = self.starts[j]
            for i, s in enumerate(self.segments[j]):
                a[j, i] = (s.t_start, s.t_end, s.q_from, s.q_to, SHAPES[s.shape])
                q = s.q_to
            a[j, len(self.segments[j]):, 2:4] = q
        return a

    def padded(self, k: int) -> np.ndarray:
        """The plan array with exactly ``k`` segment rows (for stacking plans of a batch)."""
        n = max(len(self.segments[0]), len(self.segments[1]))
        if k < max(1, n):
            raise ValueError(f"cannot pad a plan of {n} segments to {k} rows")
        return self._pack(k)

    @property
    def end_time(self) -> float:
        ends = [s.t_end for segs in self.segments for s in segs]
        return max(ends) if ends else 0.0

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, q', q'') of the main joints [q1, q2] at time t."""
        q = np.empty(2)
        qd = np.empty(2)
        qdd = np.empty(2)
        for j in range(2):
            q[j], qd[j], qdd[j] = kernel.plan_eval(self.array, j, float(t))
        return q, qd, qdd

    def sample(self, times: np.ndarray) -> np.ndarray:
        """Planned joint angles at the given times, shape (len(times), 2)."""
        return np.array([[kernel.plan_eval(self.array, j, float(t))[0] for j in range(2)] for t in times])

    @classmethod
    def from_waypoints(cls, times: Sequence[float], q1: Sequence[float], q2: Sequence[float],
                       shape: str = "quintic") -> MotionPlan:
        """Rest-to-rest segments through waypoints (times[i], q1[i], q2[i]) for both joints."""
        times = [float(t) for t in times]
        if not (len(times) == len(q1) == len(q2)) or len(times) < 1:
            raise ValueError("times, q1 and q2 must have the same, non-zero length")
        segs: tuple[list[Segment], list[Segment]] = ([], [])
        for j, qs in enumerate((q1, q2)):
            for i in range(len(times) - 1):
                if qs[i + 1] != qs[i]:
                    segs[j].append(Segment(times[i], times[i + 1], float(qs[i]), float(qs[i + 1]), shape))
        return cls(q1[0], q2[0], segs[0], segs[1])

    def __repr__(self) -> str:
        return f"MotionPlan(starts={self.starts}, segments={self.segments})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, MotionPlan) and self.starts == other.starts and self.segments == other.segments

    def __hash__(self) -> int:
        return hash((self.starts, self.segments))

    def __reduce__(self) -> tuple[type[MotionPlan], tuple[float, float, tuple[Segment, ...], tuple[Segment, ...], int]]:
        return (MotionPlan, (self.starts[0], self.starts[1], self.segments[0], self.segments[1],
                             self.array.shape[1]))


def paper_motion(turn_deg: float = 50.0, t_start: float = 0.5, duration: float = 3.0) -> MotionPlan:
    """The paper's mission: link 1 vertical (q1 = +20°), the SRM (q2 from -90°) turns +50° in 3 s from t = 0.5 s."""
    q1 = 20.0 * _DEG
    q2 = -90.0 * _DEG
    seg = Segment(t_start, t_start + duration, q2, q2 + turn_deg * _DEG, "cycloidal")
    return MotionPlan(q1, q2, (), (seg,))

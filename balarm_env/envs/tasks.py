"""Tasks of the BalArm environments: the paper's scenario, and randomised tasks for BalArmRandom-v0.

A randomised draw (:func:`draw_random_task`) is accepted only if the compensating arm could statically
balance the main arm along the whole plan (:func:`balance_margin`); otherwise it is drawn again. Every
random number comes from the generator passed in (the environment's ``np_random``), so a sub-environment
of the vector environment draws exactly what a single environment with the same seed draws.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..physics import MotionPlan, Params, Segment, paper_motion, static_equilibrium
from ..physics import kernel as K
from ..physics.model import as_scalar
from .core import Task

__all__ = ["RandomTaskRanges", "TASK_OPTIONS", "paper_task", "draw_random_task", "balance_margin",
           "plan_from_option"]

DEG = math.pi / 180.0

TASK_OPTIONS = ("plan", "q3_start", "fluid_start", "payload_mass", "stiffness_scale")


@dataclass(frozen=True)
class RandomTaskRanges:
    """Ranges of BalArmRandom-v0's task distribution (all uniform)."""

    payload_range: tuple[float, float] = (0.0, 15.0)            # payload mass [kg]
    stiffness_scale_range: tuple[float, float] = (0.8, 1.2)     # each spring's k, times its default (independently)
    fluid_range: tuple[float, float] = (2.0, 6.0)               # initial bellows fluid [kg]
    n_moves_range: tuple[int, int] = (1, 3)                     # number of main-arm moves (integers, inclusive)
    max_turn: float = 60.0 * DEG                                # largest turn of each joint in one move [rad]
    move_duration_range: tuple[float, float] = (1.0, 5.0)       # duration of one move [s]
    first_move_range: tuple[float, float] = (0.2, 1.5)          # start time of the first move [s]
    pause_range: tuple[float, float] = (0.0, 1.0)               # rest between moves [s]
    q1_range: tuple[float, float] = (-30.0 * DEG, 50.0 * DEG)   # reachable range of main joint 1 (link 1 at 40°…120°)
    q2_range: tuple[float, float] = (-150.0 * DEG, 30.0 * DEG)  # reachable range of main joint 2
    horizon: float = 10.0                                       # every move ends by then [s]
    start_pitch_fraction: float = 0.5                           # start's static pitch at most this x pitch_limit

    def __post_init__(self) -> None:
        for name in ("payload_range", "stiffness_scale_range", "fluid_range", "n_moves_range",
                     "move_duration_range", "first_move_range", "pause_range", "q1_range", "q2_range"):
            value = getattr(self, name)
            try:
                lo, hi = (float(v) for v in value)
            except (TypeError, ValueError):
                raise ValueError(f"task_ranges.{name} must be a (low, high) pair of numbers, got {value!r}") from None
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"task_ranges.{name} must be a finite (low, high) pair with low <= high, "
                                 f"got {value!r}")
        for name in ("max_turn", "horizon", "start_pitch_fraction"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"task_ranges.{name} must be a finite number > 0, got {v!r}")
        if self.payload_range[0] < 0 or self.fluid_range[0] < 0 or self.stiffness_scale_range[0] <= 0:
            raise ValueError("task_ranges: payload, fluid and stiffness ranges must be non-negative (stiffness "
                             "positive)")
        if self.move_duration_range[0] <= 0:
            raise ValueError("task_ranges.move_duration_range must be positive")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RandomTaskRanges:
        """From a dict of field values; an unknown key is a TypeError listing the fields."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise TypeError(f"task_ranges has no field(s) {unknown}; fields: {names}")
        return cls(**d)


def paper_task(params: Params, options: dict[str, Any]) -> Task:
    """The paper's scenario, with any of TASK_OPTIONS fixed by ``options``."""
    params = _apply_param_options(params, options)
    plan = plan_from_option(options["plan"]) if "plan" in options else paper_motion()
    return Task(params, plan, float(options.get("q3_start", 0.0)), float(options.get("fluid_start", 5.0)))


def check_options(options: dict[str, Any] | None, allowed: tuple[str, ...] = TASK_OPTIONS) -> dict[str, Any]:
    """The reset options, checked: known keys only, and each value of the right kind (numbers as floats,
    ``stiffness_scale`` as a pair of positive factors); a ValueError names the option and what it takes."""
    options = {} if options is None else options
    if not isinstance(options, dict):
        raise TypeError(f"reset options must be a dict, got {type(options).__name__}")
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; valid options: {list(allowed)}")
    out = dict(options)
    for name, unit in (("q3_start", "rad"), ("fluid_start", "kg"), ("payload_mass", "kg")):
        if name in out:
            out[name] = _number_option(name, out[name], unit)
    if out.get("payload_mass", 0.0) < 0:
        raise ValueError(f"reset option payload_mass must be >= 0 kg, got {out['payload_mass']}")
    if "stiffness_scale" in out:
        out["stiffness_scale"] = _scale_pair(out["stiffness_scale"])
    return out


def _number_option(name: str, value: Any, unit: str) -> float:
    return as_scalar(f"reset option {name} [{unit}]", "a bool" if isinstance(value, bool) else value)


def _scale_pair(value: Any) -> tuple[float, float]:
    """One positive factor for both springs, or a (k1, k2) pair (numbers: a string or a bool is refused, as
    for every numeric option)."""
    try:
        raw = np.asarray(value)
        s = raw.astype(float) if raw.dtype.kind in "iuf" else np.array([np.nan])
    except (TypeError, ValueError):
        s = np.array([np.nan])
    if s.shape not in ((), (1,), (2,)) or not np.all(np.isfinite(s)) or not np.all(s > 0):
        raise ValueError(f"reset option stiffness_scale must be one positive factor or a pair (k1, k2) of them, "
                         f"got {value!r}")
    s = np.broadcast_to(s.reshape(-1) if s.shape == (1,) else s, (2,))
    return float(s[0]), float(s[1])


def plan_from_option(value: Any) -> MotionPlan:
    """A plan given as a MotionPlan or as waypoints {"times": [...], "q1": [...], "q2": [...]} [s, rad]."""
    if isinstance(value, MotionPlan):
        return value
    if isinstance(value, dict) and set(value) <= {"times", "q1", "q2", "shape"} and {"times", "q1", "q2"} <= set(value):
        return MotionPlan.from_waypoints(value["times"], value["q1"], value["q2"], value.get("shape", "quintic"))
    raise ValueError("option 'plan' must be a MotionPlan or a dict {'times': [...], 'q1': [...], 'q2': [...]} "
                     f"(radians), got {value!r}")


def _apply_param_options(params: Params, options: dict[str, Any]) -> Params:
    changes: dict[str, Any] = {}
    if "payload_mass" in options:
        changes["payload_mass"] = options["payload_mass"]
    if "stiffness_scale" in options:
        changes.update(_scaled_springs(params, options["stiffness_scale"]))
    return params.replace(**changes) if changes else params


def _scaled_springs(params: Params, scale: Any) -> dict[str, float]:
    """Params changes that scale the springs of ``params`` (the env's, 40 kN/m by default) by ``scale``
    (one factor or a pair)."""
    s = _scale_pair(scale)
    return {"spring_k1": float(params.spring_k1 * s[0]), "spring_k2": float(params.spring_k2 * s[1])}


def _plan_times(plan: MotionPlan, horizon: float, step: float = 0.05) -> np.ndarray:
    return np.arange(0.0, max(horizon, plan.end_time) + 1e-9, step)


def balance_margin(params: Params, plan: MotionPlan, horizon: float = 10.0) -> float:
    """Smallest margin [N m] by which the compensating arm's static reach covers -T_main along the plan.

    For a level base, the compensating arm can produce any moment between the extremes of T_comp over
    its travel and over an empty or full bellows, with its holding torque within tau_max. The margin is
    the distance of the main arm's -T_main(t) from the edge of that interval (negative: cannot balance).
    """
    p = params.to_array()
    q3 = np.linspace(params.q3_min, params.q3_max, 121)
    best_lo, best_hi = math.inf, -math.inf
    for mf in (0.0, params.fluid_max):
        Q = np.zeros((len(q3), 5))
        Q[:, 4] = q3
        out = np.empty((len(q3), K.NST))
        K.statics(Q, np.full(len(q3), mf), p, out)
        ok = np.abs(out[:, K.ST_HOLD]) <= params.tau_max
        if ok.any():
            best_lo = min(best_lo, out[ok, K.ST_TCOMP].min())
            best_hi = max(best_hi, out[ok, K.ST_TCOMP].max())
    times = _plan_times(plan, horizon)
    Q = np.zeros((len(times), 5))
    Q[:, 2:4] = plan.sample(times)
    out = np.empty((len(times), K.NST))
    K.statics(Q, np.zeros(len(times)), p, out)
    need = -out[:, K.ST_TMAIN]
    return float(min((need - best_lo).min(), (best_hi - need).min()))


def _draw_plan(rng: np.random.Generator, r: RandomTaskRanges) -> MotionPlan:
    q = [rng.uniform(*r.q1_range), rng.uniform(*r.q2_range)]
    starts = tuple(q)
    segs: tuple[list[Segment], list[Segment]] = ([], [])
    n_moves = int(rng.integers(r.n_moves_range[0], r.n_moves_range[1] + 1))
    t = rng.uniform(*r.first_move_range)
    for _ in range(n_moves):
        dur = rng.uniform(*r.move_duration_range)
        if t + dur > r.horizon:
            break
        for j, rng_j in enumerate((r.q1_range, r.q2_range)):
            lo = max(rng_j[0], q[j] - r.max_turn)
            hi = min(rng_j[1], q[j] + r.max_turn)
            target = rng.uniform(lo, hi)
            segs[j].append(Segment(t, t + dur, q[j], target, "quintic"))
            q[j] = target
        t += dur + rng.uniform(*r.pause_range)
    return MotionPlan(starts[0], starts[1], segs[0], segs[1])


def draw_random_task(rng: np.random.Generator, base: Params, ranges: RandomTaskRanges, options: dict[str, Any],
                     pitch_limit: float, max_tries: int = 1000) -> Task:
    """Draw a balanceable task; any of TASK_OPTIONS in ``options`` is fixed instead of drawn."""
    for _ in range(max_tries):
        # draw every quantity every time (so the random stream does not depend on which are fixed)
        payload = rng.uniform(*ranges.payload_range)
        scale = rng.uniform(*ranges.stiffness_scale_range, size=2)
        fluid = rng.uniform(*ranges.fluid_range)
        plan = _draw_plan(rng, ranges)
        params = base.replace(payload_mass=float(options.get("payload_mass", payload)))
        params = params.replace(**_scaled_springs(base, options.get("stiffness_scale", scale)))
        if "plan" in options:
            plan = plan_from_option(options["plan"])
        fluid = float(options.get("fluid_start", min(fluid, params.fluid_max)))
        q3 = float(options.get("q3_start", 0.0))
        if balance_margin(params, plan, ranges.horizon) < 0.0:
            continue
        eq = static_equilibrium(*plan.starts, q3, fluid, params)
        if abs(eq.theta) > ranges.start_pitch_fraction * pitch_limit or abs(eq.tau3) > params.tau_max:
            continue
        return Task(params, plan, q3, fluid)
    raise ValueError(f"no balanceable task found in {max_tries} draws with options {sorted(options)}: the "
                     "fixed options make the compensating arm unable to balance the main arm statically")

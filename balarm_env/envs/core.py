"""What every BalArm environment shares: its configuration, its tasks, and one batched engine.

:class:`BatchEngine` holds N systems as arrays and advances them with one call of
:func:`env_step`, which runs the physics kernel's :func:`~balarm_env.physics.kernel.step_batch` and then
builds observations and reward parts in the same compiled call. The single environment is a batch of
one; the vector environment is a batch of N. Neither has physics of its own.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..physics import DEFAULT_DT, DEFAULT_SUBSTEP, MotionPlan, Params, paper_motion, static_equilibrium
from ..physics import kernel as K

__all__ = ["EnvConfig", "Task", "BatchEngine", "OBS_NAMES", "OBS_INDEX", "OBS_SCALES", "OBS_LOW", "OBS_HIGH",
           "FAILURES", "REWARD_PARTS", "PREVIEW_TIMES"]

PREVIEW_TIMES = (0.1, 0.2, 0.3, 0.4, 0.5)   # planned-motion preview horizons [s]
PREVIEW_SCALE = 0.5                          # rad

# (name, scale, low, high) of each observation entry; observation = physical value / scale, and the
# observation is kept inside [low, high] (a safety net: pitch terminates at 5 units by default).
_OBS = [
    ("bounce_dev", 1e-4, -100.0, 100.0),     # y - y_static [m]
    ("pitch", 1e-2, -10.0, 10.0),            # theta [rad]
    ("bounce_rate", 1e-2, -100.0, 100.0),    # y' [m/s]
    ("pitch_rate", 1e-1, -100.0, 100.0),     # theta' [rad/s]
    ("q1", math.pi, -2.0, 2.0),              # main joint 1 [rad]
    ("q2", math.pi, -2.0, 2.0),              # main joint 2 [rad]
    ("q1_rate", 1.0, -10.0, 10.0),           # [rad/s]
    ("q2_rate", 1.0, -10.0, 10.0),           # [rad/s]
    ("q3", 1.0, -2.0, 2.0),                  # compensating joint [rad]
    ("q3_rate", 5.0, -20.0, 20.0),           # [rad/s]
    ("fluid_mass", None, 0.0, 1.0),          # bellows fluid / fluid_max (capacity, or inventory if less)
    ("valve_opening", 1.0, -1.0, 1.0),       # [-1, 1]
    ("error_torque", 10.0, -50.0, 50.0),     # T_arms [N m]
    ("arm_force", 250.0, -10.0, 10.0),       # vertical arm force on the base [N]
]
for _j in (1, 2):
    for _h in PREVIEW_TIMES:
        _OBS.append((f"q{_j}_plan_{_h:.1f}s", PREVIEW_SCALE, -10.0, 10.0))  # q_plan(t+h) - q_plan(t) [rad]

OBS_NAMES = tuple(o[0] for o in _OBS)
OBS_INDEX = {name: i for i, name in enumerate(OBS_NAMES)}
OBS_SCALES = tuple(o[1] for o in _OBS)
OBS_LOW = np.array([o[2] for o in _OBS], dtype=np.float32)
OBS_HIGH = np.array([o[3] for o in _OBS], dtype=np.float32)
NOBS = len(_OBS)
REWARD_PARTS = ("reward_pitch", "reward_bounce", "reward_torque", "reward_valve", "reward_failure")
FAILURES = ("", "pitch_limit", "non_finite")

# compiled config array layout
_C_PS, _C_YS, _C_WP, _C_WB, _C_WT, _C_WV, _C_PLIM, _C_FPEN = range(8)
_C_PREV = 8  # then len(PREVIEW_TIMES) horizons
NC = _C_PREV + len(PREVIEW_TIMES)


def _positive(name, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


def _nonneg(name, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class EnvConfig:
    """Validated keyword arguments shared by all BalArm environments (see the env docstrings)."""

    params: Params = field(default_factory=Params)
    valve_mode: str = "proportional"
    pitch_weight: float = 1.0
    bounce_weight: float = 0.1
    torque_weight: float = 0.01
    valve_weight: float = 0.01
    pitch_scale: float = 2e-3
    bounce_scale: float = 2e-5
    pitch_limit: float = 0.05
    failure_penalty: float = 100.0
    substep: float = DEFAULT_SUBSTEP

    def __post_init__(self) -> None:
        if isinstance(self.params, dict):
            object.__setattr__(self, "params", Params().replace(**self.params))
        if not isinstance(self.params, Params):
            raise TypeError(f"params must be a Params or a dict of Params fields, got {type(self.params).__name__}")
        if self.valve_mode not in ("proportional", "bang_bang"):
            raise ValueError(f"valve_mode must be 'proportional' or 'bang_bang', got {self.valve_mode!r}")
        if self.params.valve_mode != self.valve_mode:
            object.__setattr__(self, "params", self.params.replace(valve_mode=self.valve_mode))
        for name in ("pitch_weight", "bounce_weight", "torque_weight", "valve_weight", "failure_penalty"):
            _nonneg(name, getattr(self, name))
        for name in ("pitch_scale", "bounce_scale", "pitch_limit", "substep"):
            _positive(name, getattr(self, name))
        n = round(DEFAULT_DT / self.substep)
        if n < 1 or abs(n * self.substep - DEFAULT_DT) > 1e-9 * DEFAULT_DT:
            raise ValueError(f"substep={self.substep} must divide the 0.01 s control period exactly")

    @property
    def n_substeps(self) -> int:
        return round(DEFAULT_DT / self.substep)

    def to_array(self) -> np.ndarray:
        a = np.zeros(NC)
        a[_C_PS], a[_C_YS] = self.pitch_scale, self.bounce_scale
        a[_C_WP], a[_C_WB], a[_C_WT], a[_C_WV] = (self.pitch_weight, self.bounce_weight, self.torque_weight,
                                                  self.valve_weight)
        a[_C_PLIM], a[_C_FPEN] = self.pitch_limit, self.failure_penalty
        a[_C_PREV:] = PREVIEW_TIMES
        return a

    def replace(self, **kw) -> "EnvConfig":
        return dataclasses.replace(self, **kw)


@dataclass(frozen=True)
class Task:
    """One episode's task: physics parameters, main-arm plan, compensating-arm start and bellows fill."""

    params: Params
    plan: MotionPlan = field(default_factory=paper_motion)
    q3_start: float = 0.0
    fluid_start: float = 5.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.fluid_start <= self.params.fluid_max:
            raise ValueError(f"fluid_start must lie in [0, {self.params.fluid_max}] kg, got {self.fluid_start}")
        if not self.params.q3_min <= self.q3_start <= self.params.q3_max:
            raise ValueError(f"q3_start must lie in the joint's travel [{self.params.q3_min:.3f}, "
                             f"{self.params.q3_max:.3f}] rad, got {self.q3_start}")


@njit(cache=True)
def _observe(i, X, T, plans, P, S, Y0, C, obs):
    x = X[i]
    p = P[0] if P.shape[0] == 1 else P[i]
    t = T[i]
    plan = plans[i]
    q1, q1d, _ = K.plan_eval(plan, 0, t)
    q2, q2d, _ = K.plan_eval(plan, 1, t)
    o = obs[i]
    o[0] = (x[K.X_Y] - Y0[i]) / 1e-4
    o[1] = x[K.X_TH] / 1e-2
    o[2] = x[K.X_YD] / 1e-2
    o[3] = x[K.X_THD] / 1e-1
    o[4] = q1 / math.pi
    o[5] = q2 / math.pi
    o[6] = q1d
    o[7] = q2d
    o[8] = x[K.X_Q3]
    o[9] = x[K.X_Q3D] / 5.0
    o[10] = x[K.X_MF] / p[K.P_MFMAX]
    o[11] = x[K.X_OPEN]
    o[12] = S[i, K.S_TARMS] / 10.0
    o[13] = S[i, K.S_FARM] / 250.0
    n = NC - _C_PREV
    for k in range(n):
        h = C[_C_PREV + k]
        o[14 + k] = (K.plan_eval(plan, 0, t + h)[0] - q1) / PREVIEW_SCALE
        o[14 + n + k] = (K.plan_eval(plan, 1, t + h)[0] - q2) / PREVIEW_SCALE


@njit(cache=True)
def observe_batch(X, T, plans, P, S, Y0, C, lo, hi, obs):
    for i in range(X.shape[0]):
        _observe(i, X, T, plans, P, S, Y0, C, obs)
        for j in range(obs.shape[1]):
            obs[i, j] = min(max(obs[i, j], lo[j]), hi[j])


@njit(cache=True)
def env_step(X, T, act, plans, P, dt, n_sub, S, Y0, C, lo, hi, obs, terms, status):
    """One control step of N environments: physics, then status, reward parts and observation.

    act: (N, 2) normalised actions [tau3 / tau_max, valve], already checked and clipped to [-1, 1].
    terms: (N, 5) reward parts (layout of REWARD_PARTS). status: 0 ok, 1 pitch limit, 2 non-finite.
    A system whose state is not finite keeps its previous observation; its reward is only the penalty.
    """
    N = X.shape[0]
    tau3 = np.empty(N)
    u = np.empty(N)
    for i in range(N):
        p = P[0] if P.shape[0] == 1 else P[i]
        tau3[i] = act[i, 0] * p[K.P_TAUMAX]
        u[i] = K.valve_target(act[i, 1], p)
    K.step_batch(X, T, tau3, u, plans, P, dt, n_sub, S)
    for i in range(N):
        x = X[i]
        finite = True
        for j in range(K.NX):
            if not math.isfinite(x[j]):
                finite = False
        for j in range(K.NS):
            if not math.isfinite(S[i, j]):
                finite = False
        if not finite:
            status[i] = 2
            for j in range(5):
                terms[i, j] = 0.0
            terms[i, 4] = -C[_C_FPEN]
            continue
        th = x[K.X_TH] / C[_C_PS]
        dy = (x[K.X_Y] - Y0[i]) / C[_C_YS]
        terms[i, 0] = -C[_C_WP] * th * th
        terms[i, 1] = -C[_C_WB] * dy * dy
        terms[i, 2] = -C[_C_WT] * act[i, 0] * act[i, 0]
        terms[i, 3] = -C[_C_WV] * u[i] * u[i]
        if abs(x[K.X_TH]) > C[_C_PLIM]:
            status[i] = 1
            terms[i, 4] = -C[_C_FPEN]
        else:
            status[i] = 0
            terms[i, 4] = 0.0
        _observe(i, X, T, plans, P, S, Y0, C, obs)
        for j in range(obs.shape[1]):
            obs[i, j] = min(max(obs[i, j], lo[j]), hi[j])


class BatchEngine:
    """N BalArm systems as arrays, advanced together; row i is reset to its own :class:`Task`."""

    _LO = OBS_LOW.astype(np.float64)
    _HI = OBS_HIGH.astype(np.float64)

    def __init__(self, n: int, config: EnvConfig, max_segments: int = 4) -> None:
        self.n = n
        self.config = config
        self.max_segments = max_segments
        self.X = np.zeros((n, K.NX))
        self.T = np.zeros(n)
        self.plans = np.zeros((n, 2, max_segments, 5))
        self.P = np.tile(config.params.to_array(), (n, 1))
        self.S = np.zeros((n, K.NS))
        self.Y0 = np.zeros(n)
        self.C = config.to_array()
        self.obs = np.zeros((n, NOBS), dtype=np.float64)
        self.terms = np.zeros((n, len(REWARD_PARTS)))
        self.status = np.zeros(n, dtype=np.int64)
        self.act = np.zeros((n, 2))
        self.tasks: list[Task | None] = [None] * n
        self.dt = DEFAULT_DT
        self.n_sub = config.n_substeps

    def reset_row(self, i: int, task: Task) -> None:
        eq = static_equilibrium(*task.plan.starts, task.q3_start, task.fluid_start, task.params)
        self.tasks[i] = task
        self.P[i] = task.params.to_array()
        self.plans[i] = task.plan.padded(self.max_segments)
        self.X[i] = (eq.y, eq.theta, task.q3_start, 0.0, 0.0, 0.0, task.fluid_start, 0.0)
        self.T[i] = 0.0
        self.Y0[i] = eq.y
        self.act[i] = (eq.tau3 / task.params.tau_max, 0.0)
        self.status[i] = 0
        self.terms[i] = 0.0
        W = K.new_workspace()
        K.sensors(0.0, self.X[i], eq.tau3, 0.0, self.plans[i], self.P[i], W, self.S[i])
        sl = slice(i, i + 1)
        observe_batch(self.X[sl], self.T[sl], self.plans[sl], self.P[sl], self.S[sl], self.Y0[sl], self.C,
                      self._LO, self._HI, self.obs[sl])

    def step(self) -> None:
        """Advance every row by one control step using the actions in ``self.act`` (already clipped)."""
        env_step(self.X, self.T, self.act, self.plans, self.P, self.dt, self.n_sub, self.S, self.Y0, self.C,
                 self._LO, self._HI, self.obs, self.terms, self.status)

    def info_row(self, i: int) -> dict:
        """The physical quantities users plot, and the reward parts, for row i."""
        x, s, t = self.X[i], self.S[i], self.terms[i]
        return {
            "reward_pitch": t[0], "reward_bounce": t[1], "reward_torque": t[2], "reward_valve": t[3],
            "reward_failure": t[4],
            "pitch": x[K.X_TH], "bounce": x[K.X_Y] - self.Y0[i], "t_arms": s[K.S_TARMS],
            "t_main": s[K.S_TMAIN], "t_comp": s[K.S_TCOMP], "fluid_mass": x[K.X_MF],
            "valve_opening": x[K.X_OPEN], "tau3": s[K.S_TAU3], "q3": x[K.X_Q3], "q3_rate": x[K.X_Q3D],
            "tau1": s[K.S_TAU1], "tau2": s[K.S_TAU2], "arm_force": s[K.S_FARM], "time": self.T[i],
            "failure": FAILURES[self.status[i]],
        }

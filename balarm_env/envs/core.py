"""What every BalArm environment shares: one batched engine (the configuration and the task are in
:mod:`.config`).

:class:`BatchEngine` holds N systems as arrays and advances them with one call of
:func:`env_step_rows`, which runs the physics kernel's :func:`~balarm_env.physics.kernel.step_system` on
each row and then builds its observation and reward parts in the same compiled call. The single environment is a
batch of one; the vector environment is a batch of N. Neither has physics of its own.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from .._jit import njit
from ..physics import DEFAULT_DT, Equilibrium, static_equilibrium
from ..physics import kernel as K
from ..physics.model import check_substep
from .condition_step import _add_sensor_noise, _delayed, _push_arrival, _sent, _start_conditions, stream_keys
from .conditions import N_SENSORS, ROAD_SAMPLES, Levels, disturbance_row
from .config import (
    _C_BCAP,
    _C_FPEN,
    _C_GROUND,
    _C_NCMD,
    _C_PLIM,
    _C_PREV,
    _C_PS,
    _C_RLOG,
    _C_WB,
    _C_WP,
    _C_WT,
    _C_WV,
    _C_YS,
    EnvConfig,
    Task,
)
from .observation import (
    ALL_HIGH,
    ALL_LOW,
    ALL_SCALES,
    NOBS_ACTION,
    NOBS_ALL,
    O_ARM_FORCE,
    O_BOUNCE,
    O_BOUNCE_RATE,
    O_CMDS,
    O_FILL,
    O_OPENING,
    O_PITCH,
    O_PITCH_RATE,
    O_PREV_TORQUE,
    O_PREV_VALVE,
    O_PREVIEW_Q1,
    O_PREVIEW_Q2,
    O_Q1,
    O_Q1_RATE,
    O_Q2,
    O_Q2_RATE,
    O_Q3,
    O_Q3_RATE,
    O_T_ARMS,
    OBS_HIGH,
    OBS_INDEX,
    OBS_LOW,
    OBS_NAMES,
    OBS_SCALES,
    PREVIEW_TIMES,
)
from .road_sensor import observe_ground
from .rows import (
    DIVERGED_BOUNCE,
    DIVERGED_PITCH,
    DIVERGED_RATE,
    FAILURE_DIVERGED,
    FAILURE_NON_FINITE,
    FAILURE_NONE,
    FAILURE_PITCH_LIMIT,
    FAILURES,
    I_ARM_FORCE,
    I_BOUNCE,
    I_FLUID,
    I_GROUND_FRONT,
    I_GROUND_FRONT_RATE,
    I_GROUND_REAR,
    I_GROUND_REAR_RATE,
    I_OPENING,
    I_PITCH,
    I_PUSH,
    I_Q3,
    I_Q3_RATE,
    I_T_ARMS,
    I_T_COMP,
    I_T_MAIN,
    I_TAU1,
    I_TAU2,
    I_TAU3,
    I_TIME,
    INFO_KEYS,
    NR,
    NRW,
    NSTREAMS,
    R_ACT,
    R_BSIG,
    R_CMDS,
    R_DELAY,
    R_GROUND,
    R_INFO,
    R_LAG,
    R_OBS,
    R_QHEAD,
    R_QUEUE,
    R_RANDOM,
    R_REWARD,
    R_RSIG,
    R_S,
    R_SEED,
    R_SIG,
    R_STATUS,
    R_STREAMS,
    R_T,
    R_TAUA,
    R_X,
    R_Y0,
    REWARD_PARTS,
    RW_BOUNCE,
    RW_FAILURE,
    RW_PITCH,
    RW_TORQUE,
    RW_VALVE,
    failure_name,
)

if TYPE_CHECKING:
    from concurrent.futures import ThreadPoolExecutor

Array = K.Array   # float64 arrays (the compiled functions' annotations are for the type checker only)

__all__ = ["EnvConfig", "Task", "BatchEngine", "OBS_NAMES", "OBS_INDEX", "OBS_SCALES", "OBS_LOW", "OBS_HIGH",
           "FAILURES", "FAILURE_NONE", "FAILURE_PITCH_LIMIT", "FAILURE_NON_FINITE", "FAILURE_DIVERGED",
           "failure_name", "REWARD_PARTS", "PREVIEW_TIMES", "INFO_KEYS"]

# compiled helpers called only from compiled code: no Python wrapper to build (a faster cold compile)
_internal = njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)

@_internal
def _bounce(row: Array) -> float:
    """The bounce the observation, the reward and info report: from the static equilibrium, over the ground
    under the base (row[R_GROUND], 0 on a still ground)."""
    return float(row[R_X + K.X_Y] - row[R_Y0] - row[R_GROUND])


@_internal
def _observe(row: Array, plan: Array, p: Array, C: Array, lo: Array, hi: Array, d: Array) -> None:
    """Write row's observation: each physical reading at its O_* index, then / ALL_SCALES, clipped.

    With sensor noise or bias set, each sensor entry (0..N_SENSORS-1) gets the episode's bias plus white
    Gaussian noise of its standard deviation, in scaled units, before the clipping. The command entries are
    written only as far as the env shows them (observe_commands, C[_C_NCMD]); with observe_ground
    (C[_C_GROUND]: where they start) the ground's entries follow the last one shown, from the disturbance row
    d (exact)."""
    x = row[R_X:R_X + K.NX]
    t = row[R_T]
    q1, q1d, _ = K.plan_eval(plan, np.int64(0), t)
    q2, q2d, _ = K.plan_eval(plan, np.int64(1), t)
    o = row[R_OBS:R_OBS + NOBS_ALL]
    o[O_BOUNCE] = _bounce(row)
    o[O_PITCH] = x[K.X_TH]
    o[O_BOUNCE_RATE] = x[K.X_YD]
    o[O_PITCH_RATE] = x[K.X_THD]
    o[O_Q1] = q1
    o[O_Q2] = q2
    o[O_Q1_RATE] = q1d
    o[O_Q2_RATE] = q2d
    o[O_Q3] = x[K.X_Q3]
    o[O_Q3_RATE] = x[K.X_Q3D]
    o[O_FILL] = x[K.X_MF] / p[K.P_MFMAX]
    o[O_OPENING] = x[K.X_OPEN]
    o[O_T_ARMS] = row[R_S + K.S_TARMS]
    o[O_ARM_FORCE] = row[R_S + K.S_FARM]
    for k in range(len(PREVIEW_TIMES)):
        h = C[_C_PREV + k]
        o[O_PREVIEW_Q1 + k] = K.plan_eval(plan, np.int64(0), t + h)[0] - q1
        o[O_PREVIEW_Q2 + k] = K.plan_eval(plan, np.int64(1), t + h)[0] - q2
    o[O_PREV_TORQUE] = row[R_ACT]
    o[O_PREV_VALVE] = row[R_ACT + 1]
    n_cmd = int(C[_C_NCMD])
    for j in range(2 * n_cmd):
        o[O_CMDS + j] = row[R_CMDS + j]
    if row[R_RANDOM] != 0.0:   # (the sensor entries with their noise and bias; the rest below, as without)
        _add_sensor_noise(row, o)
        first = N_SENSORS
    else:
        first = 0
    for j in range(first, NOBS_ACTION + 2 * n_cmd):
        o[j] = o[j] / ALL_SCALES[j]
    for j in range(NOBS_ACTION + 2 * n_cmd):
        o[j] = min(max(o[j], lo[j]), hi[j])
    start = int(C[_C_GROUND])   # (0: no ground entries; else the entries before them)
    if start > 0:
        observe_ground(o[start:], t, p, C, lo, hi, d, row)


@_internal
def _info(row: Array, g1: float, g1d: float, g2: float, g2d: float, push: float) -> None:
    """The info block after a step: the state's readings, and the ground (height g, rate gd) under the front (1)
    and rear (2) supports and the push torque, as kernel.ground_at gives them at the step's end."""
    x = row[R_X:R_X + K.NX]
    s = row[R_S:R_S + K.NS]
    f = row[R_INFO:R_INFO + len(INFO_KEYS)]
    f[I_PITCH] = x[K.X_TH]
    f[I_BOUNCE] = _bounce(row)
    f[I_T_ARMS] = s[K.S_TARMS]
    f[I_T_MAIN] = s[K.S_TMAIN]
    f[I_T_COMP] = s[K.S_TCOMP]
    f[I_FLUID] = x[K.X_MF]
    f[I_OPENING] = x[K.X_OPEN]
    f[I_TAU3] = s[K.S_TAU3]
    f[I_Q3] = x[K.X_Q3]
    f[I_Q3_RATE] = x[K.X_Q3D]
    f[I_TAU1] = s[K.S_TAU1]
    f[I_TAU2] = s[K.S_TAU2]
    f[I_ARM_FORCE] = s[K.S_FARM]
    f[I_TIME] = row[R_T]
    f[I_GROUND_FRONT] = g1
    f[I_GROUND_FRONT_RATE] = g1d
    f[I_GROUND_REAR] = g2
    f[I_GROUND_REAR_RATE] = g2d
    f[I_PUSH] = push


@_internal
def _reward(row: Array, u: float, C: Array) -> None:
    """Status, the reward's parts (RW_*) and their sum, from the row's state after a step."""
    terms = row[R_INFO:R_INFO + NRW]
    th = row[R_X + K.X_TH] / C[_C_PS]
    dy = _bounce(row) / C[_C_YS]
    terms[RW_PITCH] = -C[_C_WP] * th * th
    terms[RW_BOUNCE] = -C[_C_WB] * min(dy * dy, C[_C_BCAP])   # (bounce_cap; inf without: dy², bit for bit)
    terms[RW_TORQUE] = -C[_C_WT] * row[R_ACT] * row[R_ACT]
    terms[RW_VALVE] = -C[_C_WV] * u * u
    c = C[_C_RLOG]
    if c > 0.0:   # reward_log_scale: the step pays c ln(1 + cost / c), each part in its share of the cost
        cost = -(terms[RW_PITCH] + terms[RW_BOUNCE] + terms[RW_TORQUE] + terms[RW_VALVE])
        if cost > 0.0:
            f = c * math.log1p(cost / c) / cost
            for j in (RW_PITCH, RW_BOUNCE, RW_TORQUE, RW_VALVE):
                terms[j] *= f
    terms[RW_FAILURE] = 0.0
    row[R_STATUS] = FAILURE_NONE
    if abs(row[R_X + K.X_TH]) > C[_C_PLIM]:
        row[R_STATUS] = FAILURE_PITCH_LIMIT
        terms[RW_FAILURE] = -C[_C_FPEN]
    _sum_reward(row)


@_internal
def _sum_reward(row: Array) -> None:
    total = 0.0
    for j in range(NRW):
        total += row[R_INFO + j]
    row[R_REWARD] = total


@_internal
def _physical_status(row: Array) -> int:
    """FAILURE_NON_FINITE if the row's state or sensors are not finite, FAILURE_DIVERGED if the state left
    the model's physical range (DIVERGED_*), else FAILURE_NONE."""
    for j in range(K.NX):
        if not math.isfinite(row[R_X + j]):
            return FAILURE_NON_FINITE
    for j in range(K.NS):
        if not math.isfinite(row[R_S + j]):
            return FAILURE_NON_FINITE
    if (abs(row[R_X + K.X_TH]) > DIVERGED_PITCH or abs(row[R_X + K.X_Y] - row[R_Y0]) > DIVERGED_BOUNCE
            or abs(row[R_X + K.X_YD]) > DIVERGED_RATE or abs(row[R_X + K.X_THD]) > DIVERGED_RATE
            or abs(row[R_X + K.X_Q3D]) > DIVERGED_RATE):
        return FAILURE_DIVERGED
    return FAILURE_NONE


@njit(cache=True)
def actions_finite(B: Array) -> bool:
    """True if every row's action (row[R_ACT:R_ACT+2]) is finite."""
    for i in range(B.shape[0]):
        for j in range(2):
            if not math.isfinite(B[i, R_ACT + j]):
                return False
    return True


@njit(cache=True, nogil=True)
def env_step_rows(B: Array, plans: Array, P: Array, D: Array, C: Array, lo: Array, hi: Array, dt: float,
                  n_sub: int, first: int, last: int) -> bool:
    """One control step of rows first..last-1 of B: physics, then status, reward parts, observation and info.
    Returns False, having stepped nothing, if an action of those rows is not finite (checked here first: one
    compiled call per step, not two, which is most of a single env's step outside the physics). Rows are
    independent, so disjoint ranges may run in parallel
    threads (the GIL is released) and give the same bits as one call over all rows.

    Finite actions are clipped to [-1, 1]. A row whose state turns non-finite, or leaves the model's
    physical range (DIVERGED_*), keeps its previous observation, and its reward is only the failure penalty.

    With n_sub = 0 (after a reset) nothing moves: sensors, observation and info are recomputed from each
    row's state, with zero reward. One compiled function for both keeps the cold start short.

    Real conditions (each row's levels, R_DELAY ... R_BSIG, and its disturbance row D[i]; each off at 0):
    with ``action_delay`` k the command written to row[R_ACT] joins a queue of k commands and the one k
    steps old is applied (and left in row[R_ACT]: the reward, the observation's action entries and the
    oracle see the applied action); a reset fills the queue with the holding action. With
    ``observe_commands`` the clipped command joins the observed commands (row[R_CMDS]) before the queue.
    With ``torque_lag`` the applied torque follows the applied command through a first-order lag
    (:func:`~balarm_env.physics.kernel.step_system`), its state carried in row[R_TAUA]. Sensor noise and
    bias: :func:`_observe`; a reset draws the bias. The ground and the pushes: D[i] (:func:`_push_arrival`).
    """
    for i in range(first, last):
        if not (math.isfinite(B[i, R_ACT]) and math.isfinite(B[i, R_ACT + 1])):
            return False
    for i in range(first, last):
        row = B[i]
        p = P[0] if P.shape[0] == 1 else P[i]
        d = D[i]
        delay = int(row[R_DELAY])   # (0..MAX_ACTION_DELAY: conditions.Levels holds no other)
        lag = row[R_LAG]
        n_cmd = int(C[_C_NCMD])
        refresh = n_sub == 0   # after a reset: sensors at the state as it is, under the held torque
        if refresh:
            tau, u = row[R_ACT] * p[K.P_TAUMAX], 0.0
            _start_conditions(row, tau, delay, n_cmd)
            tau_start = tau
        else:
            a0 = min(max(row[R_ACT], -1.0), 1.0)
            a1 = min(max(row[R_ACT + 1], -1.0), 1.0)
            _sent(row, a0, a1, n_cmd)   # (nothing with n_cmd 0)
            if delay > 0:
                a0, a1 = _delayed(row, a0, a1, delay)
            row[R_ACT] = a0
            row[R_ACT + 1] = a1
            tau, u = a0 * p[K.P_TAUMAX], K.valve_target(a1, p)
            tau_start = row[R_TAUA] if lag > 0.0 else tau
            if d[K.D_PUSH_RATE] > 0.0:
                _push_arrival(row, d, dt)
        # (one call site: each would be a copy of the whole stepper in the compiled code)
        row[R_T] = K.step_system(row[R_X:R_X + K.NX], row[R_T], tau, u, plans[i], p, dt, n_sub, row[R_S:R_S + K.NS],
                                 tau_start, lag, d)
        if not refresh:   # the applied torque at the step's end (the lag's state; within tau_max, so unclipped)
            row[R_TAUA] = row[R_S + K.S_TAU3]
        # bounce is measured from the ground under the base COM (a displacement sensor's and the springs' view;
        # pitch stays absolute): kernel.ground_under, 0.0 on a still ground
        # (no call for the ideal plant: a still ground, no push)
        still = d[K.D_SPEED] == 0.0 and d[K.D_OFF1] == 0.0 and d[K.D_OFF2] == 0.0
        if still and d[K.D_PUSH_A] == 0.0:
            g1, g1d, g2, g2d, push = 0.0, 0.0, 0.0, 0.0, 0.0
        else:
            g1, g1d, g2, g2d, push = K.ground_at(d, row[R_T], p)
        row[R_GROUND] = 0.0 if still else K.between_supports(g1, g2, p)   # (kernel.ground_under's)
        if refresh:
            for j in range(NRW):
                row[R_INFO + j] = 0.0
            row[R_REWARD] = 0.0
            row[R_STATUS] = FAILURE_NONE
            _observe(row, plans[i], p, C, lo, hi, d)
            _info(row, g1, g1d, g2, g2d, push)
            continue
        status = _physical_status(row)
        if status != FAILURE_NONE:
            row[R_STATUS] = status
            for j in range(NRW):
                row[R_INFO + j] = 0.0
            row[R_INFO + RW_FAILURE] = -C[_C_FPEN]
            _sum_reward(row)
            continue
        _reward(row, u, C)
        _observe(row, plans[i], p, C, lo, hi, d)
        _info(row, g1, g1d, g2, g2d, push)
    return True


_LEVELS_END = R_RSIG + 1   # the level slots (and the step's own, between them) end here


class BatchEngine:
    """N BalArm systems as rows of one array, advanced together; row i is reset to its own :class:`Task`.

    ``B`` holds, per row, the physics state, time, static bounce, action, sensors, status, info block and
    observation (``R_*`` offsets); ``X``, ``S``, ``obs``, ``act``... are views into it.
    """

    _LO = ALL_LOW.astype(np.float64)
    _HI = ALL_HIGH.astype(np.float64)

    def __init__(self, n: int, config: EnvConfig, max_segments: int = 4, num_threads: int = 1,
                 with_road: bool | None = None) -> None:
        """``with_road``: room for a road table in every disturbance row (64 kB each); None: if the config
        sets a road class (``BalArmRough-v0`` asks for it, since it draws roads)."""
        if isinstance(num_threads, bool) or not isinstance(num_threads, (int, np.integer)) or num_threads < 1:
            raise ValueError(f"num_threads must be a positive integer, got {num_threads!r}")
        self.n = n
        self.num_threads = int(num_threads)
        self._pool: ThreadPoolExecutor | None = None
        self.config = config
        self.max_segments = max_segments
        self.B = np.zeros((n, NR))
        self.plans = np.zeros((n, 2, max_segments, 5))
        self.P = np.tile(config.params.to_array(), (n, 1))
        self.C = config.to_array()
        if with_road is None:
            with_road = config.road_class is not None
        self.D = np.zeros((n, K.D_TABLE + (2 * ROAD_SAMPLES if with_road else 0)))
        self.D[:, K.D_PUSH_T0] = -1e9
        self.levels: list[Levels] = [config.levels] * n
        self.tasks: list[Task | None] = [None] * n
        self.dt = DEFAULT_DT
        self.n_sub = config.n_substeps
        self._cache: dict[Task, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._fixed_levels: Levels | None = None   # (_level_rows' cache)
        self._fixed_rows = (np.zeros(0), np.zeros(0))
        self._views()

    def _views(self) -> None:
        B = self.B
        self.X = B[:, R_X:R_X + K.NX]
        self.T = B[:, R_T]
        self.Y0 = B[:, R_Y0]
        self.act = B[:, R_ACT:R_ACT + 2]
        self.S = B[:, R_S:R_S + K.NS]
        self.status = B[:, R_STATUS]
        self.info = B[:, R_INFO:R_INFO + len(INFO_KEYS)]
        self.terms = B[:, R_INFO:R_INFO + NRW]
        self.reward = B[:, R_REWARD]
        self.obs = B[:, R_OBS:R_OBS + self.config.obs_size]

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for k in ("X", "T", "Y0", "act", "S", "status", "info", "terms", "reward", "obs"):
            state.pop(k)
        state["_cache"] = {}
        state["_pool"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._views()

    def _prepared(self, task: Task) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(initial row, padded plan, params array) of a task; repeated tasks come from a small cache."""
        hit = self._cache.get(task)
        if hit is None:
            eq = static_equilibrium(*task.plan.starts, task.q3_start, task.fluid_start, task.params)
            self._check_start(task, eq)
            row = np.zeros(NR)
            row[R_X:R_X + K.NX] = (eq.y, eq.theta, task.q3_start, 0.0, 0.0, 0.0, task.fluid_start, 0.0)
            row[R_Y0] = eq.y
            row[R_ACT] = eq.tau3 / task.params.tau_max
            hit = (row, task.plan.padded(self.max_segments), task.params.to_array())
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[task] = hit
        return hit

    def _check_start(self, task: Task, eq: Equilibrium) -> None:
        """ValueError for a task the engine cannot run: RK4 unstable at the substep, or a start outside the
        model's range or already beyond the pitch limit (the episode would end on its first step)."""
        if abs(eq.y) > DIVERGED_BOUNCE:
            raise ValueError(f"with these parameters the base's static bounce is {eq.y:.4g} m: the springs "
                             f"(spring_k1={task.params.spring_k1:.4g}, spring_k2={task.params.spring_k2:.4g} N/m) "
                             f"cannot carry the {task.params.total_mass:.4g} kg the model holds within "
                             f"{DIVERGED_BOUNCE} m; use stiffer springs or smaller masses")
        if abs(eq.theta) > self.config.pitch_limit:
            raise ValueError(f"the task's static pitch is {eq.theta:.4g} rad, beyond pitch_limit="
                             f"{self.config.pitch_limit}: every episode would end on its first step; check the "
                             "parameters (masses, lengths, springs) or raise pitch_limit")
        check_substep([eq.y, eq.theta, *task.plan.starts, task.q3_start], task.fluid_start, task.params,
                      self.config.substep)

    def reset_row(self, i: int, task: Task, seed: int = 0, levels: Levels | None = None) -> None:
        """Reset row i to the task's start under the episode's real conditions ``levels`` (None: the
        config's); ``seed`` (< 2**53, :func:`~.config.episode_seed`) seeds their random draws."""
        row, plan, p = self._prepared(task)
        lv = self.config.levels if levels is None else levels
        self.tasks[i] = task
        self.levels[i] = lv
        b = self.B[i]
        b[:] = row
        slots, d = self._level_rows(lv, seed)
        b[R_RANDOM:_LEVELS_END] = slots   # (R_GROUND .. R_QHEAD among them, 0: the step and the reset set them)
        if self.config.random_streams == "per_condition":
            b[R_STREAMS] = 1.0
            b[R_SEED:R_SEED + NSTREAMS] = stream_keys(seed)
        else:   # (the v0 ids: one stream keyed by the seed, every condition drawing from it in turn)
            b[R_SEED] = float(seed)
        self.D[i] = d
        if self.config.split_bump_edges:
            self.D[i, K.D_EDGES] = 1.0
        if lv.ground_offset_front != 0.0 or lv.ground_offset_rear != 0.0:
            self._rest_on_offsets(b, task, lv)
        self.plans[i] = plan
        self.P[i] = p
        env_step_rows(self.B, self.plans, self.P, self.D, self.C, self._LO, self._HI, self.dt, 0, i, i + 1)

    def _rest_on_offsets(self, b: np.ndarray, task: Task, lv: Levels) -> None:
        """A start on static ground offsets (a machine parked on uneven ground): the static equilibrium on
        them (:func:`~balarm_env.physics.model.static_equilibrium` with ``ground``), held by its own holding
        torque; the bounce stays measured from the flat ground's static bounce, over the ground under the COM."""
        g1, g2 = lv.ground_offset_front, lv.ground_offset_rear
        eq = static_equilibrium(*task.plan.starts, task.q3_start, task.fluid_start, task.params, ground=(g1, g2))
        if abs(eq.theta) > self.config.pitch_limit:
            raise ValueError(f"ground_offset_front={g1!r} and ground_offset_rear={g2!r} tilt the base to a static "
                             f"pitch of {eq.theta:.4g} rad, beyond pitch_limit={self.config.pitch_limit}: every "
                             "episode would end on its first step; make the offsets closer to each other or raise "
                             "pitch_limit")
        b[R_X + K.X_Y] = eq.y
        b[R_X + K.X_TH] = eq.theta
        b[R_ACT] = eq.tau3 / task.params.tau_max

    def _level_rows(self, lv: Levels, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """(the row's level slots, R_RANDOM .. R_LAG and R_SIG .. R_BSIG + N_SENSORS, the disturbance row) of
        levels lv under seed; those of the config's own levels, when they draw nothing seed-dependent (no
        road), from a cache (a reset of the ideal plant then costs no more than before the conditions)."""
        if lv is self._fixed_levels:
            return self._fixed_rows
        slots = np.zeros(_LEVELS_END - R_RANDOM)
        slots[0] = 1.0 if lv.random else 0.0
        slots[R_DELAY - R_RANDOM] = lv.action_delay
        slots[R_LAG - R_RANDOM] = lv.torque_lag
        slots[R_SIG - R_RANDOM:R_SIG - R_RANDOM + N_SENSORS] = lv.sensor_noise
        slots[R_BSIG - R_RANDOM:R_BSIG - R_RANDOM + N_SENSORS] = lv.sensor_bias
        slots[R_RSIG - R_RANDOM] = lv.road_sensor_noise
        rows = (slots, disturbance_row(lv, seed, self.D.shape[1]))
        if lv is self.config.levels and not lv.moving:
            self._fixed_levels, self._fixed_rows = lv, rows
        return rows

    def _step_threaded(self, k: int) -> bool:
        """Split the rows into k contiguous ranges: k - 1 run on a persistent thread pool, one here.
        The compiled step releases the GIL; rows are independent, so the bits equal one thread's."""
        if not actions_finite(self.B):
            return False
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor
            self._pool = ThreadPoolExecutor(max_workers=k - 1, thread_name_prefix="balarm-step")
        edges = [self.n * j // k for j in range(k + 1)]
        args = (self.B, self.plans, self.P, self.D, self.C, self._LO, self._HI, self.dt, self.n_sub)
        futures = [self._pool.submit(env_step_rows, *args, edges[j], edges[j + 1]) for j in range(1, k)]
        env_step_rows(*args, edges[0], edges[1])
        for f in futures:
            f.result()
        return True

    def close(self) -> None:
        """Stop the step threads (if any)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def step(self) -> bool:
        """Advance every row by one control step using the actions in ``self.act``.

        Returns False, having stepped nothing, if any action is not finite (the env raises, in its words).
        """
        k = min(self.num_threads, self.n)
        if k > 1:
            return self._step_threaded(k)
        return bool(env_step_rows(self.B, self.plans, self.P, self.D, self.C, self._LO, self._HI, self.dt, self.n_sub,
                                  0, self.n))

    def pending(self, i: int) -> np.ndarray:
        """Row i's commands still in the action_delay queue, oldest (the next applied) first, (delay, 2)."""
        k = int(self.B[i, R_DELAY])
        h = int(self.B[i, R_QHEAD])
        q = self.B[i, R_QUEUE:R_QUEUE + 2 * k].reshape(k, 2)
        return np.roll(q, -h, axis=0) if k else q.copy()

    def applied_torque(self, i: int) -> float:
        """The torque acting on row i's compensating joint now [N m] (with a torque lag: the lag's state)."""
        return float(self.B[i, R_TAUA])

    def info_row(self, i: int) -> dict[str, Any]:
        """The physical quantities users plot, and the reward parts, for row i."""
        info = dict(zip(INFO_KEYS, self.info[i].tolist()))
        info["failure_code"] = int(self.status[i])   # FAILURES[code] is its name
        return info

"""The estimator of the sensor-only MPC (``mpc``), apart from its controller (:class:`~.controllers.MPC`).

What ``mpc`` knows of the plant between two solves, all of it from the observation and the data sheet:

* the payload, read off the vertical arm force at the first step, and the spring asymmetry δ with an
  offset of the model's absolute bounce, fitted at the start and then tracked from the one-step
  prediction errors (:meth:`SensorEstimator.start`, :meth:`SensorEstimator.update_estimates`);
* the fixed-gain predictor-corrector on the measured state and on the main joints (:func:`filter_gains`,
  :meth:`SensorEstimator.filtered`, :meth:`SensorEstimator.filter_main`);
* the queue of the commands it issued for the data sheet's ``action_delay`` and the torque lag's state
  (:meth:`SensorEstimator.issue`), and the state they lead to (:meth:`SensorEstimator.ahead_of_delay`,
  :func:`ahead`, which ``mpc-oracle`` and ``limit`` use on the true state too).

It all lives in the controller's float64 state row, one row per env, laid out by :class:`StateLayout`:
every slot starts where the one before it ends (:func:`state_layout`), so the layout follows the kernel's
state size ``kernel.NX``, ``MAX_ACTION_DELAY`` and the horizon.
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from balarm_env._jit import njit
from balarm_env.envs import EnvConfig
from balarm_env.envs.conditions import Levels
from balarm_env.envs.config import MAX_ACTION_DELAY
from balarm_env.envs.observation import OBS_INDEX, OBS_SCALES, Readings
from balarm_env.physics import DEFAULT_DT, Equilibrium, Params, static_equilibrium
from balarm_env.physics import kernel as K

from .config import SensorMPCConfig
from .plan_fit import PREVIEW_POINTS, fit_plan
from .solver import NU

__all__ = ["StateLayout", "state_layout", "SensorEstimator", "filter_gains", "ahead", "PLAN_NUMBERS",
           "MAIN_STATES"]

PLAN_NUMBERS = 4   # the numbers a fitted plan keeps per main joint: t0, t1, q_from, q_to (and one profile)
MAIN_STATES = 4    # the main joints' filtered entries: q1, q2, q1', q2'
_PREVIEW_END = float(PREVIEW_POINTS[-1])   # how far the observation's preview sees [s]


# ---- the state row's layout ----

class _Slots:
    """Hands out the slots of a row in order, each starting where the one before it ends."""

    def __init__(self) -> None:
        self.end = 0

    def one(self) -> int:
        """The index of a slot of one number."""
        i = self.end
        self.end += 1
        return i

    def many(self, n: int) -> slice:
        """The slice of a slot of ``n`` numbers (n >= 0)."""
        if n < 0:
            raise ValueError(f"a slot has a size >= 0, got {n}")
        s = slice(self.end, self.end + n)
        self.end += n
        return s


@dataclass(frozen=True)
class StateLayout:
    """Where each number of the sensor-only MPC's state row sits: an index (one number) or a slice.

    Built by :meth:`build` (or :func:`state_layout`, cached), each slot after the one before it in the
    order of the fields here; ``size`` is the row's length."""

    init: int        # 0 until the first observation of an episode has been seen
    payload: int     # payload estimate [kg]
    delta: int       # spring asymmetry estimate δ
    y0: int          # the model's static bounce at the start [m]
    a0: int          # previous action issued (normalised torque, valve): the cost's previous action
    a1: int
    mu: int          # the solver's regularisation
    q3h: int         # the compensating joint's angle at the start (its home) [rad]
    plan: slice      # previous fitted plan: 2 joints x PLAN_NUMBERS (t0, t1, q_from, q_to)
    shape: int       # its profile (0 cycloidal, 1 quintic)
    xprev: slice     # previous (filtered) model state (kernel layout), NX numbers
    yoff: int        # estimated offset of the model's absolute bounce [m]
    delay: int       # the data sheet's action_delay k [control steps] (0 unless bound)
    lag: int         # the data sheet's torque_lag [s]
    taua: int        # the applied torque now, as the lag makes it from the commands applied [N m]
    b0: int          # the command applied over the last step (with a delay: the one issued k steps before it)
    b1: int
    gain: slice      # the filter's gain per model state entry (NX numbers; 1: the measurement as it is)
    mgain: slice     # and on the main joints' angles and rates (q1, q2, q1', q2'): MAIN_STATES numbers
    queue: slice     # the last k commands issued, oldest first: room for MAX_ACTION_DELAY pairs
    u: slice         # the warm start: horizon x NU
    size: int        # the row's length

    @classmethod
    def build(cls, horizon: int, nx: int = K.NX, max_delay: int = MAX_ACTION_DELAY, nu: int = NU) -> StateLayout:
        """The layout for a horizon of ``horizon`` steps, a model state of ``nx`` numbers, a queue of
        ``max_delay`` commands and ``nu`` numbers per action (the keywords' order below is the row's)."""
        a = _Slots()
        # (keyword arguments are evaluated left to right: each slot follows the one before it)
        return cls(init=a.one(), payload=a.one(), delta=a.one(), y0=a.one(), a0=a.one(), a1=a.one(), mu=a.one(),
                   q3h=a.one(), plan=a.many(2 * PLAN_NUMBERS), shape=a.one(), xprev=a.many(nx), yoff=a.one(),
                   delay=a.one(), lag=a.one(), taua=a.one(), b0=a.one(), b1=a.one(), gain=a.many(nx),
                   mgain=a.many(MAIN_STATES), queue=a.many(2 * max_delay), u=a.many(nu * horizon), size=a.end)

    def slots(self) -> dict[str, slice]:
        """Every slot as a slice (one number: a slice of length 1), in the row's order."""
        out = {}
        for f in dataclasses.fields(self):
            if f.name == "size":
                continue
            v = getattr(self, f.name)
            out[f.name] = v if isinstance(v, slice) else slice(v, v + 1)
        return out


@functools.lru_cache(maxsize=32)
def state_layout(horizon: int, nx: int = K.NX, max_delay: int = MAX_ACTION_DELAY, nu: int = NU) -> StateLayout:
    """:meth:`StateLayout.build`, cached (one layout per horizon)."""
    return StateLayout.build(horizon, nx, max_delay, nu)


# ---- the filter's gains ----

# the model state's entries and the observation entries that measure them
_MEASURED = ((K.X_Y, OBS_INDEX["bounce_dev"]), (K.X_TH, OBS_INDEX["pitch"]), (K.X_Q3, OBS_INDEX["q3"]),
             (K.X_YD, OBS_INDEX["bounce_rate"]), (K.X_THD, OBS_INDEX["pitch_rate"]),
             (K.X_Q3D, OBS_INDEX["q3_rate"]), (K.X_MF, OBS_INDEX["fluid_mass"]),
             (K.X_OPEN, OBS_INDEX["valve_opening"]))
_MAIN_MEASURED = tuple(OBS_INDEX[k] for k in ("q1", "q2", "q1_rate", "q2_rate"))
# the filter's process noise: the one-step prediction error without sensor noise (SI units) of the model
# per state entry (kernel layout) and of the previous plan fit on q1, q2, q1', q2', three times its RMS
# over 400 steps of BalArm-v0 seed 0 and BalArmRandom-v0 seeds 0-3 (the errors are heavy-tailed: larger at
# the start and while the arm moves; x3 beat x1 and x10 on RMS pitch under BalArmRough-v0's top noise)
_MODEL_STD = 3.0 * np.array([2e-6, 4e-6, 5e-6, 3e-4, 7e-4, 9e-4, 1e-7, 2e-8])
_PLAN_STD = 3.0 * np.array([2e-5, 2e-5, 1e-3, 1e-3])


def _gain(model_std: float, sigma: float) -> float:
    """The steady-state Kalman gain of a random walk of steps model_std measured with noise sigma."""
    if sigma <= 0.0:
        return 1.0
    q, r = model_std ** 2, sigma ** 2
    P = 0.5 * (q + np.sqrt(q * q + 4.0 * q * r))
    return float(P / (P + r))


def filter_gains(noise: npt.ArrayLike, fluid_max: float) -> np.ndarray:
    """The predictor-corrector's fixed gains for the data sheet's sensor noise (standard deviations per
    observation entry, in units of each entry's scale): NX gains on the model state (kernel layout), then 4
    on q1, q2, q1', q2'. Each is the steady-state Kalman gain of a random walk whose steps are the
    noise-free one-step prediction error (``_MODEL_STD``, ``_PLAN_STD``) measured with the entry's noise r,
    L = P / (P + r) with P = (q + sqrt(q² + 4 q r)) / 2; 1 (the measurement as it is) without noise."""
    noise = np.asarray(noise, dtype=np.float64)
    L = np.ones(K.NX + MAIN_STATES)
    for j, o in _MEASURED:
        unit = fluid_max if o == OBS_INDEX["fluid_mass"] else 1.0   # (that entry is a fraction of fluid_max)
        L[j] = _gain(_MODEL_STD[j], float(noise[o]) * OBS_SCALES[o] * unit)
    for j, o in enumerate(_MAIN_MEASURED):
        L[K.NX + j] = _gain(_PLAN_STD[j], float(noise[o]) * OBS_SCALES[o])
    return L


# ---- the model's predictions ----

@njit(cache=True)
def ahead(x: np.ndarray, t: float, plan: np.ndarray, p: np.ndarray, d: np.ndarray, cmds: np.ndarray,
          tau_applied: float, lag: float, dt: float, n_sub: int) -> tuple[float, float]:
    """Step the state x (kernel layout, in place) from time t through the commands cmds (k, 2), normalised
    [tau3 / tau_max, valve], one control period dt each, as the env steps them: ``n_sub`` RK4 substeps, the
    disturbance row d (layout ``kernel.D_*``) and the torque lag of time constant ``lag`` [s] (0: none) from
    the applied torque ``tau_applied`` [N m]. Returns (the time after, the applied torque then)."""
    s = np.empty(K.NS)
    tau_a = tau_applied
    for j in range(cmds.shape[0]):
        tau = cmds[j, 0] * p[K.P_TAUMAX]
        t = K.step_system(x, t, tau, K.valve_target(cmds[j, 1], p), plan, p, dt, n_sub, s,
                          tau_a if lag > 0.0 else tau, lag, d)
        tau_a = s[K.S_TAU3] if lag > 0.0 else tau
    return t, tau_a


@njit(cache=True)
def _predict_one_step(x: np.ndarray, plan: np.ndarray, P: np.ndarray, tau3: float, u: float, dt: float,
                      n_sub: int, xs: np.ndarray) -> None:
    """The model's state one control period ``dt`` after x (kernel layout, time 0 on the plan's clock) under
    held commands, in ``n_sub`` RK4 substeps as the env steps, for each parameter row of P (P: (n, NP));
    xs: (n, NX) out."""
    n = P.shape[0]
    T = np.zeros(n)
    tt = np.full(n, tau3)
    uu = np.full(n, u)
    plans = np.empty((n, *plan.shape))
    for i in range(n):
        plans[i] = plan
        xs[i] = x
    S = np.empty((n, K.NS))
    K.step_batch(xs, T, tt, uu, plans, P, dt, n_sub, S)


# ---- the estimator ----

class SensorEstimator:
    """The estimator of ``mpc`` (module docstring), on the rows of its state laid out by ``layout``.

    It holds no state of its own: everything it estimates is in the row ``s`` each method is given. Built
    from the controller's nominal parameters, the env configuration it steps as (substeps, the reward's
    scales), its settings (``estimator_gain``, ``noise_filter``, ``delay_compensation``, ``horizon``) and
    its action dimension; the controller builds a new one when these change (``bind``)."""

    def __init__(self, params: Params, env_config: EnvConfig, config: SensorMPCConfig, action_dim: int) -> None:
        self.params = params
        self._p = params.to_array()
        self.env_config = env_config
        self.config = config
        self.action_dim = action_dim
        self.layout = state_layout(config.horizon)

    def model_params(self, payload: float, delta: float) -> np.ndarray:
        """The model's parameter array with the payload and the spring asymmetry δ given."""
        p = self._p.copy()
        p[K.P_MP] = payload
        p[K.P_K1] = self.params.spring_k1 * (1.0 + delta)
        p[K.P_K2] = self.params.spring_k2 * (1.0 - delta)
        return p

    def start(self, r: Readings, i: int, s: np.ndarray, levels: Levels) -> None:
        """Start the row ``s`` from the first observation of an episode (row ``i`` of ``r``) and the data
        sheet ``levels``: every slot zeroed, then the payload, the asymmetry fitted to the measured pitch,
        the model's static bounce, the holding action, the home of q3, the data sheet's delay and lag, the
        filter's gains and the queue full of the holding action (the solver's slots are the controller's)."""
        L = self.layout
        prm = self.params
        g = prm.gravity
        arm = prm.link1_mass + prm.link2_mass + prm.comp_mass + prm.tip_dry_mass
        payload = float(max(-r.arm_force[i] / g - arm - r.fluid_mass[i], 0.0))
        q1, q2, q3, mf, th0 = (float(v[i]) for v in (r.q1, r.q2, r.q3, r.fluid_mass, r.pitch))

        def eq(delta: float) -> Equilibrium:
            p = prm.replace(payload_mass=payload, spring_k1=prm.spring_k1 * (1 + delta),
                            spring_k2=prm.spring_k2 * (1 - delta))
            return static_equilibrium(q1, q2, q3, mf, p)

        d0, d1 = 0.0, 0.05
        f0, f1 = eq(d0).theta - th0, eq(d1).theta - th0
        for _ in range(6):
            if abs(f1 - f0) < 1e-15:
                break
            d2 = float(np.clip(d1 - f1 * (d1 - d0) / (f1 - f0), -0.6, 0.6))
            d0, f0 = d1, f1
            d1, f1 = d2, eq(d2).theta - th0
            if abs(f1) < 1e-10:
                break
        e = eq(d1)
        s[:] = 0.0
        s[L.init] = 1.0
        s[L.payload] = payload
        s[L.delta] = d1
        s[L.y0] = e.y
        s[L.a0] = e.tau3 / prm.tau_max
        s[L.q3h] = q3
        # the data sheet; the env's queue starts full of the holding action (valve 0), the lag at the holding torque
        k = int(levels.action_delay)
        s[L.delay] = k
        s[L.lag] = levels.torque_lag
        s[L.taua] = e.tau3
        s[L.b0] = s[L.a0]
        gains = filter_gains(levels.sensor_noise, prm.fluid_max) if self.config.noise_filter \
            else np.ones(K.NX + MAIN_STATES)
        s[L.gain] = gains[:K.NX]
        s[L.mgain] = gains[K.NX:]
        q = s[L.queue]
        q[:2 * k:2] = s[L.a0]

    def state_vector(self, r: Readings, i: int, y0: float) -> np.ndarray:
        """The model state (kernel layout) the observation row ``i`` measures, its absolute bounce from the
        model's static bounce ``y0``."""
        x = np.zeros(K.NX)
        x[K.X_Y] = y0 + r.bounce_dev[i]
        x[K.X_TH] = r.pitch[i]
        x[K.X_Q3] = r.q3[i]
        x[K.X_YD] = r.bounce_rate[i]
        x[K.X_THD] = r.pitch_rate[i]
        x[K.X_Q3D] = r.q3_rate[i]
        x[K.X_MF] = min(max(r.fluid_mass[i], 0.0), self._p[K.P_MFMAX])
        x[K.X_OPEN] = r.valve_opening[i]
        return x

    def observe(self, r: Readings, i: int, s: np.ndarray, first: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One observation (row ``i`` of ``r``) into the row ``s``: the main joints filtered, the plan
        fitted to the preview, the estimates updated and the measured state filtered (``first``: the
        episode's first step, just :meth:`start`-ed, none of these but the plan fit). Returns (the
        estimated model state now, the fitted plan (2, 1, 5) on a clock with t = 0 now, the model's
        parameters (1, NP)). :meth:`remember` stores the plan and the state for the next step."""
        L = self.layout
        pos = np.empty((2, len(PREVIEW_POINTS)))
        vel = np.empty(2)
        plan = np.empty((2, 1, 5))
        pos[0, 0], pos[1, 0] = r.q1[i], r.q2[i]
        pos[0, 1:], pos[1, 1:] = r.preview_q1[i], r.preview_q2[i]
        vel[0], vel[1] = r.q1_rate[i], r.q2_rate[i]
        prev = None if first else self.previous_plan(s)
        if prev is not None and np.any(s[L.mgain] < 1.0):
            self.filter_main(s, prev, pos, vel)
        fit_plan(pos, vel, plan)
        x0 = self.state_vector(r, i, s[L.y0] + s[L.yoff])
        if prev is not None:
            x_prev = s[L.xprev].copy()
            yoff, x_pred = s[L.yoff], None
            if self.config.estimator_gain > 0:
                moving = float(np.max(np.abs(pos - pos[:, :1])) / _PREVIEW_END + np.max(np.abs(vel)))
                x_pred = self.update_estimates(s, x_prev, prev, x0, moving)
                x0 = self.state_vector(r, i, s[L.y0] + s[L.yoff])
            x0 = self.filtered(s, x0, x_prev, prev, x_pred, yoff)
        return x0, plan, self.model_params(s[L.payload], s[L.delta])[None]

    def previous_plan(self, s: np.ndarray) -> np.ndarray:
        """The plan fitted at the previous step (2, 1, 5), on that step's clock."""
        L = self.layout
        prev = np.empty((2, 1, 5))
        prev[:, 0, :4] = s[L.plan].reshape(2, PLAN_NUMBERS)
        prev[:, 0, 4] = s[L.shape]
        return prev

    def remember(self, s: np.ndarray, plan: np.ndarray, x0: np.ndarray) -> None:
        """Keep this step's fitted plan and estimated state for the next step's predictions."""
        L = self.layout
        s[L.plan] = plan[:, 0, :4].reshape(-1)
        s[L.shape] = plan[0, 0, 4]
        s[L.xprev] = x0

    def update_estimates(self, s: np.ndarray, x_prev: np.ndarray, plan_prev: np.ndarray, x_now: np.ndarray,
                         moving: float) -> np.ndarray:
        """Gauss-Newton step on the spring asymmetry δ and the bounce offset from the one-step prediction
        errors of the pitch and bounce rates (sensitivities by finite differences through the kernel),
        low-passed by ``estimator_gain`` and damped while the main arm moves (when the plan fit, not the
        springs, dominates the error). Returns the nominal one-step prediction (before the step)."""
        L = self.layout
        hd, hy = 0.01, 1e-5
        pay, d = s[L.payload], s[L.delta]
        P3 = np.stack([self.model_params(pay, d), self.model_params(pay, d + hd), self.model_params(pay, d)])
        X3 = np.stack([x_prev, x_prev, x_prev])
        X3[2, K.X_Y] += hy
        xs = np.empty((3, K.NX))
        n_sub = self.env_config.n_substeps
        for i in range(3):
            _predict_one_step(X3[i], plan_prev, P3[i:i + 1], s[L.b0] * self.params.tau_max, s[L.b1], DEFAULT_DT,
                              n_sub, xs[i:i + 1])
        J = np.array([[(xs[1, K.X_THD] - xs[0, K.X_THD]) / hd, (xs[2, K.X_THD] - xs[0, K.X_THD]) / hy],
                      [(xs[1, K.X_YD] - xs[0, K.X_YD]) / hd, (xs[2, K.X_YD] - xs[0, K.X_YD]) / hy]])
        # rates in comparable units: pitch rate at the reward's pitch scale, bounce rate at its bounce scale
        wgt = np.array([1.0 / self.env_config.pitch_scale, 1.0 / self.env_config.bounce_scale])
        e = np.array([x_now[K.X_THD] - xs[0, K.X_THD], x_now[K.X_YD] - xs[0, K.X_YD]]) * wgt
        Jw = J * wgt[:, None]
        if not (np.all(np.isfinite(Jw)) and np.all(np.isfinite(e))):
            return xs[0]
        try:
            step = np.linalg.solve(Jw.T @ Jw + 1e-12 * np.eye(2), Jw.T @ e)
        except np.linalg.LinAlgError:
            return xs[0]
        g = self.config.estimator_gain / (1.0 + (moving / 0.05) ** 2)
        s[L.delta] = float(np.clip(d + g * step[0], -0.6, 0.6))
        s[L.yoff] = float(np.clip(s[L.yoff] + g * step[1], -2e-3, 2e-3))
        return xs[0]

    def filtered(self, s: np.ndarray, x_meas: np.ndarray, x_prev: np.ndarray, plan_prev: np.ndarray,
                 x_pred: np.ndarray | None, yoff_before: float) -> np.ndarray:
        """The predictor-corrector x_pred + L (x_meas - x_pred) on the entries with noise (gain < 1)."""
        L = self.layout
        G = s[L.gain]
        if np.all(G == 1.0):
            return x_meas
        if x_pred is None:   # (no estimator step ran: predict here)
            xp = np.empty((1, K.NX))
            _predict_one_step(x_prev, plan_prev, self.model_params(s[L.payload], s[L.delta])[None],
                              s[L.b0] * self.params.tau_max, s[L.b1], DEFAULT_DT, self.env_config.n_substeps, xp)
            x_pred = xp[0]
        x_pred = x_pred.copy()
        x_pred[K.X_Y] += s[L.yoff] - yoff_before   # the bounce offset the estimator just moved
        x = x_meas.copy()
        f = G < 1.0
        x[f] = x_pred[f] + G[f] * (x_meas[f] - x_pred[f])
        if not np.all(np.isfinite(x)):
            return x_meas
        return x

    def filter_main(self, s: np.ndarray, prev: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> None:
        """The predictor-corrector on the main joints' angles and rates (in pos[:, 0] and vel), the previous
        plan fit one step on its clock as the prediction; the preview (relative to the angle) moves with
        the angle."""
        G = s[self.layout.mgain]
        for j in range(2):
            q_pred, v_pred, _ = K.plan_eval(prev, j, DEFAULT_DT)
            if G[j] < 1.0:
                pos[j, :] += q_pred + G[j] * (pos[j, 0] - q_pred) - pos[j, 0]
            if G[2 + j] < 1.0:
                vel[j] = v_pred + G[2 + j] * (vel[j] - v_pred)

    def ahead_of_delay(self, s: np.ndarray, x0: np.ndarray, plan: np.ndarray,
                       P: np.ndarray) -> tuple[np.ndarray, float]:
        """The state k steps ahead (k: the data sheet's delay) through the k commands still queued, with the
        model (no disturbance), and its time on the plan's clock; (x0, 0.0) without a delay."""
        L = self.layout
        k = int(s[L.delay])
        if k == 0 or not self.config.delay_compensation:
            return x0, 0.0
        x = x0.copy()
        cmds = s[L.queue][:2 * k].reshape(k, 2).copy()
        t, _ = ahead(x, 0.0, plan, P[0].copy(), K.NO_DISTURBANCE[0], cmds, s[L.taua], s[L.lag], DEFAULT_DT,
                     self.env_config.n_substeps)
        if not np.all(np.isfinite(x)):
            return x0, 0.0
        return x, t

    def issue(self, s: np.ndarray, a: np.ndarray) -> None:
        """Record the command a: the cost's previous action, the queue, the command applied over the coming
        step (with a delay: the oldest queued) and the applied torque at its end (the lag)."""
        L = self.layout
        s[L.a0], s[L.a1] = a[0], (a[1] if self.action_dim == 2 else 0.0)
        k = int(s[L.delay])
        if k:
            q = s[L.queue][:2 * k]
            s[L.b0], s[L.b1] = q[0], q[1]
            q[:-2] = q[2:].copy()
            q[-2], q[-1] = s[L.a0], s[L.a1]
        else:
            s[L.b0], s[L.b1] = s[L.a0], s[L.a1]
        tau = s[L.b0] * self.params.tau_max
        lag = s[L.lag]
        s[L.taua] = tau + (s[L.taua] - tau) * np.exp(-DEFAULT_DT / lag) if lag > 0.0 else tau

"""The two MPCs: ``mpc-oracle`` (:class:`MPCOracle`, the upper bound) and ``mpc`` (:class:`MPC`, from the
observation only, with its estimator).

Both share :class:`_MPCBase`: the validated configuration (:mod:`.config`), the cost from the bound env's
reward, and the compiled solver (:func:`.solver.mpc_solve`, warm-started by the previous solution shifted
by one step).
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from balarm_env._jit import njit
from balarm_env.envs import EnvConfig
from balarm_env.envs.conditions import Levels
from balarm_env.envs.config import MAX_ACTION_DELAY
from balarm_env.envs.observation import OBS_INDEX, OBS_SCALES, Readings
from balarm_env.physics import DEFAULT_DT, Params, static_equilibrium
from balarm_env.physics import kernel as K

from ..controllers import Controller
from .config import MPCConfig, OracleMPCConfig, SensorMPCConfig, base_frequencies
from .plan_fit import PREVIEW_POINTS, fit_plan
from .solver import NU, mpc_solve

__all__ = ["MPC", "MPCOracle"]

_PREVIEW_END = float(PREVIEW_POINTS[-1])   # how far the observation's preview sees [s]


@njit(cache=True)
def _ahead(x, t, plan, p, d, cmds, tau_applied, lag, dt, n_sub):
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


class _MPCBase(Controller):
    """Configuration, the cost array and the solver call shared by both MPCs."""

    config_class = MPCConfig
    needs_env = False

    def __init__(self, action_dim: int = 2, params: Params | None = None, **config) -> None:
        if action_dim not in (1, 2):
            raise ValueError(f"action_dim must be 1 (fixed mass) or 2, got {action_dim}")
        self.config = self.config_class.from_kwargs(config, type(self).__name__)
        self.action_dim = action_dim
        self.params = Params() if params is None else params
        self._p = self.params.to_array()
        self._omega = base_frequencies(self.params)
        self.env_config = EnvConfig()   # the reward (cost) and the substeps: the defaults until bound
        self.gains = {}
        self.state_size = _S_U + NU * self.config.horizon
        self.last_solve_s = 0.0

    def bind(self, env) -> None:
        """Take the reward weights and scales (the cost, unless given) and the substeps from the env's
        configuration, and the action dimension from its action space."""
        self.env_config = env.unwrapped.config
        self.action_dim = int(env.action_space.shape[0])
        self.params = self.params.replace(valve_mode=self.env_config.valve_mode)
        self._p = self.params.to_array()
        self._omega = base_frequencies(self.params)

    def cost_array(self, y_ref: float, u_prev=(0.0, 0.0), q3_home: float = 0.0) -> np.ndarray:
        return self.config.cost_array(self.env_config, self.action_dim, self._omega, y_ref, u_prev, q3_home)

    def _solve(self, x0, t0, plan, P, U, cfg, n_iter, mu, D=K.NO_DISTURBANCE):
        t = time.perf_counter()
        cost, mu = mpc_solve(x0, t0, plan, P, D, U, cfg, n_iter, mu)
        self.last_solve_s = time.perf_counter() - t
        return cost, mu

    _env: Any = None   # (the env of the controllers that read it: mpc-oracle, limit)

    def _bound_start(self, observation, state, episode_start) -> bool:
        """For the controllers that read their bound env (mpc-oracle, limit): RuntimeError if unbound,
        ValueError for a batch; True at an episode's first step."""
        if self._env is None:
            raise RuntimeError(f"{self.name} reads the true task from its env: call bind(env) first (the "
                               "evaluation harness does this)")
        if np.asarray(observation).ndim != 1:
            raise ValueError(f"{self.name} acts on the one env it is bound to: pass one observation")
        return state is None or (episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]))

    @staticmethod
    def _initial_actions(H, hold):
        U = np.zeros((H, NU))
        U[:, 0] = np.clip(hold, -1.0, 1.0)
        return U


class MPCOracle(_MPCBase):
    """Upper bound: MPC that knows the true task and state of the env it is bound to.

    It reads the env's parameters (payload, springs), the whole main-arm plan and the exact physics state
    after every reset and step, through the env's read-only :attr:`~balarm_env.envs.balarm.BalArmBaseEnv.oracle_state`.
    No real controller knows these, so this is the benchmark's floor, not a fair baseline. The harness
    calls :meth:`bind` with the env before the first reset; ``predict`` on an unbound oracle raises
    RuntimeError.

    Under the env's real conditions it keeps perfect information:

    * sensor noise and bias: it reads the true state, not the observation;
    * the ground and the pushes: its rollouts see the episode's true disturbance row
      (``oracle_state.disturbance``: the whole road ahead, the bump, the push pulse acting now; a later
      pulse is unknown to it too). ``push_preview=False`` takes the pulse out of its rollouts: it then
      knows of a push what a state feedback does, its effect on the state so far (a teacher whose labels
      a student can learn from its observations). ``road_preview=False`` holds the ground in its rollouts
      where it is now under each support, still (:func:`_held_ground`);
    * ``action_delay`` k: the command it returns now is applied k steps later, so it steps the true state
      through the k commands still queued (``oracle_state.pending``) with the true parameters, the true
      disturbance row and the env's substeps, and solves from that state at time t + k dt, the cost's
      previous action being the last queued command (``delay_compensation=False`` solves from the state
      now instead, as if there were no delay);
    * ``torque_lag``: the steps through the queue follow the lag exactly (from ``oracle_state.applied_torque``);
      the solver's rollouts do not (they apply each command at once): at the ``BalArmRough-v0`` lags
      (2.5-10 ms, against a pitch period of 440 ms) that costs the oracle little (docs: the benchmark).
    """

    name = "mpc-oracle"
    needs_env = True
    config: OracleMPCConfig
    config_class = OracleMPCConfig
    defaults = OracleMPCConfig.defaults()

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self._env: Any = None
        self._U: Any = None
        self._mu = 1e-6

    def bind(self, env) -> None:
        super().bind(env)
        self._env = env
        self._U = None

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        fresh = self._bound_start(observation, state, episode_start)
        o = self._env.unwrapped.oracle_state
        H = self.config.horizon
        if fresh or self._U is None:
            self._U = self._initial_actions(H, o.action[0])
            self._mu = 1e-6
            n_iter = self.config.reset_iterations
        else:
            n_iter = self.config.iterations
        x0, t0, u_prev = o.state.copy(), o.time, o.action
        D = o.disturbance[None].copy()
        if not self.config.push_preview:
            D[0, K.D_PUSH_A] = 0.0
        if not self.config.road_preview and D[0, K.D_SPEED] != 0.0:
            D = _held_ground(D[0], o.time, o.params)
        if self.config.delay_compensation and len(o.pending):
            t0, _ = _ahead(x0, t0, o.plan.copy(), o.params.copy(), D[0], o.pending.copy(), o.applied_torque,
                        o.levels.torque_lag, DEFAULT_DT, self.env_config.n_substeps)
            u_prev = o.pending[-1]
        cfg = self.cost_array(o.static_bounce, u_prev, o.task.q3_start)
        _, self._mu = self._solve(x0, t0, o.plan.copy(), o.params[None].copy(), self._U, cfg, n_iter, self._mu, D)
        a = self._U[0].copy()
        self._U[:-1] = self._U[1:]
        act = np.asarray(a[:self.action_dim], dtype=np.float32)
        return act, np.zeros(1)


def _held_ground(d, t, p):
    """A disturbance row (1 x D_TABLE) whose ground stands still at the heights that row ``d`` gives under
    each support at time ``t`` (static offsets, no road), with ``d``'s push: the road ahead unknown."""
    g1, _, g2, _, _ = K.ground_at(d, t, p)
    out = d[None, :K.D_TABLE].copy()    # the header: the push as it is; the road table is not needed
    out[0, K.D_ROAD], out[0, K.D_SPEED] = 0.0, 0.0
    out[0, K.D_OFF1], out[0, K.D_OFF2] = g1, g2
    return out


# layout of the sensor-only MPC's state row
_S_INIT = 0      # 0 until the first observation of an episode has been seen
_S_PAYLOAD = 1   # payload estimate [kg]
_S_DELTA = 2     # spring asymmetry estimate δ
_S_Y0 = 3        # the model's static bounce at the start [m]
_S_A0 = 4        # previous action issued (normalised torque, valve): the cost's previous action
_S_A1 = 5
_S_MU = 6        # the solver's regularisation
_S_Q3H = 7       # the compensating joint's angle at the start (its home) [rad]
_S_PLAN = 8      # previous fitted plan: 2 joints x 4 numbers (t0, t1, q_from, q_to)
_S_SHAPE = 16    # its profile (0 cycloidal, 1 quintic)
_S_XPREV = 17    # previous (filtered) model state (kernel layout), NX numbers
_S_YOFF = 25     # estimated offset of the model's absolute bounce [m]
_S_DELAY = 26    # the data sheet's action_delay k [control steps] (0 unless bound)
_S_LAG = 27      # the data sheet's torque_lag [s]
_S_TAUA = 28     # the applied torque now, as the lag makes it from the commands applied [N m]
_S_B0 = 29       # the command applied over the last step (with a delay: the one issued k steps before it)
_S_B1 = 30
_S_GAIN = 31     # the filter's gain per model state entry (NX numbers; 1: the measurement as it is)
_S_MGAIN = _S_GAIN + K.NX             # and on the main joints' angles and rates (q1, q2, q1', q2')
_S_QUEUE = _S_MGAIN + 4               # the last k commands issued, oldest first: MAX_ACTION_DELAY pairs
_S_U = _S_QUEUE + 2 * MAX_ACTION_DELAY   # then the warm start, horizon x 2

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


def filter_gains(noise, fluid_max: float) -> np.ndarray:
    """The predictor-corrector's fixed gains for the data sheet's sensor noise (standard deviations per
    observation entry, in units of each entry's scale): NX gains on the model state (kernel layout), then 4
    on q1, q2, q1', q2'. Each is the steady-state Kalman gain of a random walk whose steps are the
    noise-free one-step prediction error (``_MODEL_STD``, ``_PLAN_STD``) measured with the entry's noise r,
    L = P / (P + r) with P = (q + sqrt(q² + 4 q r)) / 2; 1 (the measurement as it is) without noise."""
    noise = np.asarray(noise, dtype=np.float64)
    L = np.ones(K.NX + 4)
    for j, o in _MEASURED:
        unit = fluid_max if o == OBS_INDEX["fluid_mass"] else 1.0   # (that entry is a fraction of fluid_max)
        L[j] = _gain(_MODEL_STD[j], float(noise[o]) * OBS_SCALES[o] * unit)
    for j, o in enumerate(_MAIN_MEASURED):
        L[K.NX + j] = _gain(_PLAN_STD[j], float(noise[o]) * OBS_SCALES[o])
    return L


@njit(cache=True)
def _predict_one_step(x, plan, P, tau3, u, dt, n_sub, xs):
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


class MPC(_MPCBase):
    """MPC from the observation only (a fair baseline): nominal parameters and estimates from the sensors.

    * payload: from the vertical arm force at the first step (at rest ``F_arm = -(arm masses + payload +
      fluid) g``), as ``model-based`` does;
    * springs: nominal total stiffness; their asymmetry (k1 = k (1 + δ), k2 = k (1 - δ)) is fitted so that
      the model's static equilibrium reproduces the start's measured pitch, then tracked, with an offset
      of the model's absolute bounce, from the one-step prediction errors of the pitch and bounce rates (a
      Gauss-Newton step through the kernel, stepped as the env steps, low-passed by ``estimator_gain``,
      damped while the main arm moves);
    * bounce: the model's absolute bounce is the observation's deviation plus the model's static bounce
      and the estimated offset;
    * plan: one rest-to-rest move fitted to the preview (:func:`~baselines.mpc.plan_fit.fit_plan`).

    Real conditions. It may know what a machine's data sheet says: the episode's ``action_delay``,
    ``torque_lag`` and ``sensor_noise`` levels, read from the bound env's ``levels`` at each episode start
    (unbound, or bound to something without ``levels``: none of them). It does not know the sensor bias,
    the noise's realisation, the road or the pushes (its model is an ideal plant: ``kernel.NO_DISTURBANCE``).

    * noise (``noise_filter``): a fixed-gain predictor-corrector on the measured state, x = x_pred +
      L (x_meas - x_pred), x_pred being the one-step model prediction from the previous filtered state under
      the command applied over that step (the estimator's nominal prediction); L per entry is the
      steady-state Kalman gain of the model's one-step error against the data sheet's noise
      (:func:`filter_gains`), 1 (no filtering) on an entry without noise;
    * delay k: it remembers the last k commands it issued (its state row; the command applied over the
      last step is the one issued k steps before), steps the filtered state through them with its own
      model (estimated parameters, no disturbance, the env's substeps, the data sheet's torque lag from the
      applied torque it tracks) and solves from there, k steps ahead on the plan's clock; the cost's
      previous action is its last command (``delay_compensation=False``: from the filtered state now).

    ``state`` (one row per env) holds the estimates, the data sheet's levels, the previous actions, the
    queue and plan, and the warm start. Fed the same observations under the same data sheet, it returns
    the same actions whatever env it is run beside.
    """

    name = "mpc"
    config: SensorMPCConfig
    config_class = SensorMPCConfig
    defaults = SensorMPCConfig.defaults()

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self._env = None

    def bind(self, env) -> None:
        super().bind(env)
        self._env = env

    def data_sheet(self) -> Levels:
        """The levels the MPC may know (its bound env's ``levels`` now: read at each episode's start, after
        the env's reset); ``Levels()`` (no delay, lag or noise) when unbound."""
        lv = getattr(getattr(self._env, "unwrapped", None), "levels", None)
        return lv if isinstance(lv, Levels) else Levels()

    def _model_params(self, payload: float, delta: float) -> np.ndarray:
        p = self._p.copy()
        p[K.P_MP] = payload
        p[K.P_K1] = self.params.spring_k1 * (1.0 + delta)
        p[K.P_K2] = self.params.spring_k2 * (1.0 - delta)
        return p

    def _init_row(self, r: Readings, i: int, s: np.ndarray) -> None:
        prm = self.params
        g = prm.gravity
        arm = prm.link1_mass + prm.link2_mass + prm.comp_mass + prm.tip_dry_mass
        payload = float(max(-r.arm_force[i] / g - arm - r.fluid_mass[i], 0.0))
        q1, q2, q3, mf, th0 = (float(v[i]) for v in (r.q1, r.q2, r.q3, r.fluid_mass, r.pitch))

        def eq(delta):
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
        s[_S_INIT] = 1.0
        s[_S_PAYLOAD] = payload
        s[_S_DELTA] = d1
        s[_S_Y0] = e.y
        s[_S_A0] = e.tau3 / prm.tau_max
        s[_S_MU] = 1e-6
        s[_S_Q3H] = q3
        # the data sheet; the env's queue starts full of the holding action (valve 0), the lag at the holding torque
        lv = self.data_sheet()
        k = int(lv.action_delay)
        s[_S_DELAY] = k
        s[_S_LAG] = lv.torque_lag
        s[_S_TAUA] = e.tau3
        s[_S_B0] = s[_S_A0]
        s[_S_GAIN:_S_MGAIN + 4] = filter_gains(lv.sensor_noise, prm.fluid_max) if self.config.noise_filter else 1.0
        s[_S_QUEUE:_S_QUEUE + 2 * k:2] = s[_S_A0]
        U = self._initial_actions(self.config.horizon, s[_S_A0])
        s[_S_U:] = U.reshape(-1)

    def _state_vector(self, r: Readings, i: int, y0: float) -> np.ndarray:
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

    def _update_estimates(self, s, x_prev, plan_prev, x_now, moving):
        """Gauss-Newton step on the spring asymmetry δ and the bounce offset from the one-step prediction
        errors of the pitch and bounce rates (sensitivities by finite differences through the kernel),
        low-passed by ``estimator_gain`` and damped while the main arm moves (when the plan fit, not the
        springs, dominates the error). Returns the nominal one-step prediction (before the step)."""
        hd, hy = 0.01, 1e-5
        pay, d = s[_S_PAYLOAD], s[_S_DELTA]
        P3 = np.stack([self._model_params(pay, d), self._model_params(pay, d + hd), self._model_params(pay, d)])
        X3 = np.stack([x_prev, x_prev, x_prev])
        X3[2, K.X_Y] += hy
        xs = np.empty((3, K.NX))
        n_sub = self.env_config.n_substeps
        for i in range(3):
            _predict_one_step(X3[i], plan_prev, P3[i:i + 1], s[_S_B0] * self.params.tau_max, s[_S_B1], DEFAULT_DT,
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
        s[_S_DELTA] = float(np.clip(d + g * step[0], -0.6, 0.6))
        s[_S_YOFF] = float(np.clip(s[_S_YOFF] + g * step[1], -2e-3, 2e-3))
        return xs[0]

    def _filtered(self, s, x_meas, x_prev, plan_prev, x_pred, yoff_before):
        """The predictor-corrector x_pred + L (x_meas - x_pred) on the entries with noise (gain < 1)."""
        L = s[_S_GAIN:_S_GAIN + K.NX]
        if np.all(L == 1.0):
            return x_meas
        if x_pred is None:   # (no estimator step ran: predict here)
            x_pred = np.empty((1, K.NX))
            _predict_one_step(x_prev, plan_prev, self._model_params(s[_S_PAYLOAD], s[_S_DELTA])[None],
                              s[_S_B0] * self.params.tau_max, s[_S_B1], DEFAULT_DT, self.env_config.n_substeps,
                              x_pred)
            x_pred = x_pred[0]
        x_pred = x_pred.copy()
        x_pred[K.X_Y] += s[_S_YOFF] - yoff_before   # the bounce offset the estimator just moved
        x = x_meas.copy()
        f = L < 1.0
        x[f] = x_pred[f] + L[f] * (x_meas[f] - x_pred[f])
        if not np.all(np.isfinite(x)):
            return x_meas
        return x

    @staticmethod
    def _filter_main(s, prev, pos, vel) -> None:
        """The predictor-corrector on the main joints' angles and rates (in pos[:, 0] and vel), the previous
        plan fit one step on its clock as the prediction; the preview (relative to the angle) moves with
        the angle."""
        G = s[_S_MGAIN:_S_MGAIN + 4]
        for j in range(2):
            q_pred, v_pred, _ = K.plan_eval(prev, j, DEFAULT_DT)
            if G[j] < 1.0:
                pos[j, :] += q_pred + G[j] * (pos[j, 0] - q_pred) - pos[j, 0]
            if G[2 + j] < 1.0:
                vel[j] = v_pred + G[2 + j] * (vel[j] - v_pred)

    def _ahead_of_delay(self, s, x0, plan, P):
        """The state k steps ahead (k: the data sheet's delay) through the k commands still queued, with the
        model (no disturbance), and its time on the plan's clock; (x0, 0.0) without a delay."""
        k = int(s[_S_DELAY])
        if k == 0 or not self.config.delay_compensation:
            return x0, 0.0
        x = x0.copy()
        cmds = s[_S_QUEUE:_S_QUEUE + 2 * k].reshape(k, 2).copy()
        t, _ = _ahead(x, 0.0, plan, P[0].copy(), K.NO_DISTURBANCE[0], cmds, s[_S_TAUA], s[_S_LAG], DEFAULT_DT,
                      self.env_config.n_substeps)
        if not np.all(np.isfinite(x)):
            return x0, 0.0
        return x, t

    def _issue(self, s, a) -> None:
        """Record the command a: the cost's previous action, the queue, the command applied over the coming
        step (with a delay: the oldest queued) and the applied torque at its end (the lag)."""
        s[_S_A0], s[_S_A1] = a[0], (a[1] if self.action_dim == 2 else 0.0)
        k = int(s[_S_DELAY])
        if k:
            q = s[_S_QUEUE:_S_QUEUE + 2 * k]
            s[_S_B0], s[_S_B1] = q[0], q[1]
            q[:-2] = q[2:].copy()
            q[-2], q[-1] = s[_S_A0], s[_S_A1]
        else:
            s[_S_B0], s[_S_B1] = s[_S_A0], s[_S_A1]
        tau = s[_S_B0] * self.params.tau_max
        lag = s[_S_LAG]
        s[_S_TAUA] = tau + (s[_S_TAUA] - tau) * np.exp(-DEFAULT_DT / lag) if lag > 0.0 else tau

    def _act(self, r: Readings, state: np.ndarray):
        n = r.n
        tau = np.zeros(n)
        valve = np.zeros(n)
        H = self.config.horizon
        pos = np.empty((2, len(PREVIEW_POINTS)))
        vel = np.empty(2)
        plan = np.empty((2, 1, 5))
        for i in range(n):
            s = state[i]
            first = s[_S_INIT] == 0.0
            if first:
                self._init_row(r, i, s)
            pos[0, 0], pos[1, 0] = r.q1[i], r.q2[i]
            pos[0, 1:], pos[1, 1:] = r.preview_q1[i], r.preview_q2[i]
            vel[0], vel[1] = r.q1_rate[i], r.q2_rate[i]
            if not first:
                prev = np.empty((2, 1, 5))
                prev[:, 0, :4] = s[_S_PLAN:_S_PLAN + 8].reshape(2, 4)
                prev[:, 0, 4] = s[_S_SHAPE]
                if np.any(s[_S_MGAIN:_S_MGAIN + 4] < 1.0):
                    self._filter_main(s, prev, pos, vel)
            fit_plan(pos, vel, plan)
            x0 = self._state_vector(r, i, s[_S_Y0] + s[_S_YOFF])
            if not first:
                x_prev = s[_S_XPREV:_S_XPREV + K.NX].copy()
                yoff, x_pred = s[_S_YOFF], None
                if self.config.estimator_gain > 0:
                    moving = float(np.max(np.abs(pos - pos[:, :1])) / _PREVIEW_END + np.max(np.abs(vel)))
                    x_pred = self._update_estimates(s, x_prev, prev, x0, moving)
                    x0 = self._state_vector(r, i, s[_S_Y0] + s[_S_YOFF])
                x0 = self._filtered(s, x0, x_prev, prev, x_pred, yoff)
            P = self._model_params(s[_S_PAYLOAD], s[_S_DELTA])[None]
            xk, tk = self._ahead_of_delay(s, x0, plan, P)
            U = s[_S_U:].reshape(H, NU)   # a view: solved in place
            cfg = self.cost_array(s[_S_Y0] + s[_S_YOFF], (s[_S_A0], s[_S_A1]), s[_S_Q3H])
            n_iter = self.config.reset_iterations if first else self.config.iterations
            _, s[_S_MU] = self._solve(xk, tk, plan, P, U, cfg, n_iter, s[_S_MU])
            a = U[0].copy()
            U[:-1] = U[1:]
            self._issue(s, a)
            s[_S_PLAN:_S_PLAN + 8] = plan[:, 0, :4].reshape(-1)
            s[_S_SHAPE] = plan[0, 0, 4]
            s[_S_XPREV:_S_XPREV + K.NX] = x0
            tau[i] = a[0] * self.params.tau_max
            valve[i] = a[1]
        return tau, valve, state

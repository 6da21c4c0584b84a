"""The two MPCs: ``mpc-oracle`` (:class:`MPCOracle`, the upper bound) and ``mpc`` (:class:`MPC`, from the
observation only, with its estimator).

Both share :class:`_MPCBase`: the validated configuration (:mod:`.config`), the cost from the bound env's
reward, and the compiled solver (:func:`.solver.mpc_solve`, warm-started by the previous solution shifted
by one step).
"""
from __future__ import annotations

import time

import numpy as np

from balarm_env._jit import njit
from balarm_env.envs import EnvConfig
from balarm_env.envs.observation import Readings
from balarm_env.physics import DEFAULT_DT, Params, static_equilibrium
from balarm_env.physics import kernel as K

from ..controllers import Controller
from .config import MPCConfig, SensorMPCConfig, base_frequencies
from .plan_fit import PREVIEW_POINTS, fit_plan
from .solver import NU, mpc_solve

__all__ = ["MPC", "MPCOracle"]

_PREVIEW_END = float(PREVIEW_POINTS[-1])   # how far the observation's preview sees [s]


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

    def _solve(self, x0, t0, plan, P, U, cfg, n_iter, mu):
        t = time.perf_counter()
        cost, mu = mpc_solve(x0, t0, plan, P, U, cfg, n_iter, mu)
        self.last_solve_s = time.perf_counter() - t
        return cost, mu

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
    """

    name = "mpc-oracle"
    needs_env = True
    defaults = MPCConfig.defaults()

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self._env = None
        self._U = None
        self._mu = 1e-6

    def bind(self, env) -> None:
        super().bind(env)
        self._env = env
        self._U = None

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        if self._env is None:
            raise RuntimeError("mpc-oracle reads the true task from its env: call bind(env) first (the "
                               "evaluation harness does this)")
        obs = np.asarray(observation)
        if obs.ndim != 1:
            raise ValueError("mpc-oracle controls the one env it is bound to: pass one observation")
        o = self._env.unwrapped.oracle_state
        fresh = state is None or (episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]))
        H = self.config.horizon
        if fresh or self._U is None:
            self._U = self._initial_actions(H, o.action[0])
            self._mu = 1e-6
            n_iter = self.config.reset_iterations
        else:
            n_iter = self.config.iterations
        cfg = self.cost_array(o.static_bounce, o.action, o.task.q3_start)
        _, self._mu = self._solve(o.state.copy(), o.time, o.plan.copy(), o.params[None].copy(), self._U, cfg,
                                  n_iter, self._mu)
        a = self._U[0].copy()
        self._U[:-1] = self._U[1:]
        act = np.asarray(a[:self.action_dim], dtype=np.float32)
        return act, np.zeros(1)


# layout of the sensor-only MPC's state row
_S_INIT = 0      # 0 until the first observation of an episode has been seen
_S_PAYLOAD = 1   # payload estimate [kg]
_S_DELTA = 2     # spring asymmetry estimate δ
_S_Y0 = 3        # the model's static bounce at the start [m]
_S_A0 = 4        # previous action (normalised torque, valve)
_S_A1 = 5
_S_MU = 6        # the solver's regularisation
_S_Q3H = 7       # the compensating joint's angle at the start (its home) [rad]
_S_PLAN = 8      # previous fitted plan: 2 joints x 4 numbers (t0, t1, q_from, q_to)
_S_SHAPE = 16    # its profile (0 cycloidal, 1 quintic)
_S_XPREV = 17    # previous model state (kernel layout), NX numbers
_S_YOFF = 25     # estimated offset of the model's absolute bounce [m]
_S_U = 26        # then the warm start, horizon x 2


@njit(cache=True)
def _predict_one_step(x, plan, P, tau3, u, dt, n_sub, xs):
    """The model's state one control period ``dt`` after x (kernel layout, time 0 on the plan's clock) under
    held commands, in ``n_sub`` RK4 substeps as the env steps, for each parameter row of P (P: (n, NP));
    xs: (n, NX) out."""
    n = P.shape[0]
    T = np.zeros(n)
    tt = np.full(n, tau3)
    uu = np.full(n, u)
    plans = np.empty((n,) + plan.shape)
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

    ``state`` (one row per env) holds the estimates, the previous action and plan, and the warm start.
    Fed the same observations, it returns the same actions whatever env it is run beside.
    """

    name = "mpc"
    config: SensorMPCConfig
    config_class = SensorMPCConfig
    defaults = SensorMPCConfig.defaults()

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
        springs, dominates the error)."""
        hd, hy = 0.01, 1e-5
        pay, d = s[_S_PAYLOAD], s[_S_DELTA]
        P3 = np.stack([self._model_params(pay, d), self._model_params(pay, d + hd), self._model_params(pay, d)])
        X3 = np.stack([x_prev, x_prev, x_prev])
        X3[2, K.X_Y] += hy
        xs = np.empty((3, K.NX))
        n_sub = self.env_config.n_substeps
        for i in range(3):
            _predict_one_step(X3[i], plan_prev, P3[i:i + 1], s[_S_A0] * self.params.tau_max, s[_S_A1], DEFAULT_DT,
                              n_sub, xs[i:i + 1])
        J = np.array([[(xs[1, K.X_THD] - xs[0, K.X_THD]) / hd, (xs[2, K.X_THD] - xs[0, K.X_THD]) / hy],
                      [(xs[1, K.X_YD] - xs[0, K.X_YD]) / hd, (xs[2, K.X_YD] - xs[0, K.X_YD]) / hy]])
        # rates in comparable units: pitch rate at the reward's pitch scale, bounce rate at its bounce scale
        wgt = np.array([1.0 / self.env_config.pitch_scale, 1.0 / self.env_config.bounce_scale])
        e = np.array([x_now[K.X_THD] - xs[0, K.X_THD], x_now[K.X_YD] - xs[0, K.X_YD]]) * wgt
        Jw = J * wgt[:, None]
        if not (np.all(np.isfinite(Jw)) and np.all(np.isfinite(e))):
            return
        try:
            step = np.linalg.solve(Jw.T @ Jw + 1e-12 * np.eye(2), Jw.T @ e)
        except np.linalg.LinAlgError:
            return
        g = self.config.estimator_gain / (1.0 + (moving / 0.05) ** 2)
        s[_S_DELTA] = float(np.clip(d + g * step[0], -0.6, 0.6))
        s[_S_YOFF] = float(np.clip(s[_S_YOFF] + g * step[1], -2e-3, 2e-3))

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
            fit_plan(pos, vel, plan)
            x0 = self._state_vector(r, i, s[_S_Y0] + s[_S_YOFF])
            if not first and self.config.estimator_gain > 0:
                prev = np.empty((2, 1, 5))
                prev[:, 0, :4] = s[_S_PLAN:_S_PLAN + 8].reshape(2, 4)
                prev[:, 0, 4] = s[_S_SHAPE]
                moving = float(np.max(np.abs(pos - pos[:, :1])) / _PREVIEW_END + np.max(np.abs(vel)))
                self._update_estimates(s, s[_S_XPREV:_S_XPREV + K.NX].copy(), prev, x0, moving)
                x0 = self._state_vector(r, i, s[_S_Y0] + s[_S_YOFF])
            P = self._model_params(s[_S_PAYLOAD], s[_S_DELTA])[None]
            U = s[_S_U:].reshape(H, NU)   # a view: solved in place
            cfg = self.cost_array(s[_S_Y0] + s[_S_YOFF], (s[_S_A0], s[_S_A1]), s[_S_Q3H])
            n_iter = self.config.reset_iterations if first else self.config.iterations
            _, s[_S_MU] = self._solve(x0, 0.0, plan, P, U, cfg, n_iter, s[_S_MU])
            a = U[0].copy()
            U[:-1] = U[1:]
            s[_S_A0], s[_S_A1] = a[0], (a[1] if self.action_dim == 2 else 0.0)
            s[_S_PLAN:_S_PLAN + 8] = plan[:, 0, :4].reshape(-1)
            s[_S_SHAPE] = plan[0, 0, 4]
            s[_S_XPREV:_S_XPREV + K.NX] = x0
            tau[i] = a[0] * self.params.tau_max
            valve[i] = a[1]
        return tau, valve, state

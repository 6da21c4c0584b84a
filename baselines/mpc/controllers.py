"""The two MPCs: ``mpc-oracle`` (:class:`MPCOracle`, the upper bound) and ``mpc`` (:class:`MPC`, from the
observation only, with its estimator).

Both share :class:`_MPCBase`: the validated configuration (:mod:`.config`), the cost from the bound env's
reward, and the compiled solver (:func:`.solver.mpc_solve`, warm-started by the previous solution shifted
by one step).
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, cast

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from balarm_env.envs import BalArmBaseEnv, EnvConfig
from balarm_env.envs.balarm import OracleState
from balarm_env.envs.condition_specs import MPC_DATA_SHEET, keyword_list
from balarm_env.envs.conditions import Levels
from balarm_env.envs.observation import Readings
from balarm_env.physics import DEFAULT_DT, Params
from balarm_env.physics import kernel as K

from ..controllers import Controller
from .config import MPCConfig, OracleMPCConfig, SensorMPCConfig, base_frequencies
from .estimator import SensorEstimator, StateLayout, ahead, state_layout
from .solver import NU, mpc_solve

__all__ = ["MPC", "MPCOracle"]


def balarm_env_of(env: gym.Env[Any, Any]) -> BalArmBaseEnv:
    """The BalArm env under ``env``'s wrappers (``env.unwrapped``), for the parts of it only a BalArm env
    has (its configuration, ``oracle_state``); the MPCs are bound to BalArm envs only (unchecked)."""
    return cast(BalArmBaseEnv, env.unwrapped)


class _MPCBase(Controller):
    """Configuration, the cost array and the solver call shared by both MPCs."""

    config_class: type[MPCConfig] = MPCConfig
    needs_env = False

    def __init__(self, action_dim: int = 2, params: Params | None = None, **config: Any) -> None:
        if action_dim not in (1, 2):
            raise ValueError(f"action_dim must be 1 (fixed mass) or 2, got {action_dim}")
        self.config = self.config_class.from_kwargs(config, type(self).__name__)
        self.action_dim = action_dim
        self.params = Params() if params is None else params
        self._p = self.params.to_array()
        self._omega = base_frequencies(self.params)
        self.env_config = EnvConfig()   # the reward (cost) and the substeps: the defaults until bound
        self.gains = {}
        self.state_size = state_layout(self.config.horizon).size
        self.last_solve_s = 0.0

    def bind(self, env: gym.Env[Any, Any]) -> None:
        """Take the reward weights and scales (the cost, unless given) and the substeps from the env's
        configuration, and the action dimension from its action space."""
        self.env_config = balarm_env_of(env).config
        shape = env.action_space.shape
        assert shape is not None   # (a Box: BalArm's)
        self.action_dim = int(shape[0])
        self.params = self.params.replace(valve_mode=self.env_config.valve_mode)
        self._p = self.params.to_array()
        self._omega = base_frequencies(self.params)

    def cost_array(self, y_ref: float, u_prev: Sequence[float] | np.ndarray = (0.0, 0.0),
                   q3_home: float = 0.0) -> np.ndarray:
        return self.config.cost_array(self.env_config, self.action_dim, self._omega, y_ref, u_prev, q3_home)

    def _solve(self, x0: np.ndarray, t0: float, plan: np.ndarray, P: np.ndarray, U: np.ndarray, cfg: np.ndarray,
               n_iter: int, mu: float, D: np.ndarray = K.NO_DISTURBANCE) -> tuple[float, float]:
        t = time.perf_counter()
        cost, mu = mpc_solve(x0, t0, plan, P, D, U, cfg, n_iter, mu)
        self.last_solve_s = time.perf_counter() - t
        return cost, mu

    _env: gym.Env[Any, Any] | None = None   # (the env of the controllers that read it: mpc-oracle, limit)

    def _bound_start(self, observation: npt.ArrayLike, state: npt.ArrayLike | None,
                     episode_start: npt.ArrayLike | None) -> bool:
        """For the controllers that read their bound env (mpc-oracle, limit): RuntimeError if unbound,
        ValueError for a batch; True at an episode's first step."""
        if self._env is None:
            raise RuntimeError(f"{self.name} reads the true task from its env: call bind(env) first (the "
                               "evaluation harness does this)")
        if np.asarray(observation).ndim != 1:
            raise ValueError(f"{self.name} acts on the one env it is bound to: pass one observation")
        return state is None or (episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]))

    def _bound(self) -> BalArmBaseEnv:
        """The BalArm env under the bound env (after :meth:`_bound_start`: bound)."""
        assert self._env is not None
        return balarm_env_of(self._env)

    def _oracle_state(self) -> OracleState:
        """The bound env's ``oracle_state`` now: the true task and state (read-only copies)."""
        return self._bound().oracle_state

    @staticmethod
    def _initial_actions(H: int, hold: float) -> np.ndarray:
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

    def __init__(self, action_dim: int = 2, params: Params | None = None, **config: Any) -> None:
        super().__init__(action_dim, params, **config)
        self._env = None
        self._U: np.ndarray | None = None
        self._mu = 1e-6

    def bind(self, env: gym.Env[Any, Any]) -> None:
        super().bind(env)
        self._env = env
        self._U = None

    def predict(self, observation: npt.ArrayLike, state: npt.ArrayLike | None = None,
                episode_start: npt.ArrayLike | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, np.ndarray]:
        fresh = self._bound_start(observation, state, episode_start)
        o = self._oracle_state()
        H = self.config.horizon
        if fresh or self._U is None:
            self._U = self._initial_actions(H, o.action[0])
            self._mu = 1e-6
            n_iter = self.config.reset_iterations
        else:
            n_iter = self.config.iterations
        U = self._U
        x0, t0, u_prev = o.state.copy(), o.time, o.action
        D = o.disturbance[None].copy()
        if not self.config.push_preview:
            D[0, K.D_PUSH_A] = 0.0
        if not self.config.road_preview and D[0, K.D_SPEED] != 0.0:
            D = _held_ground(D[0], o.time, o.params)
        if self.config.delay_compensation and len(o.pending):
            t0, _ = ahead(x0, t0, o.plan.copy(), o.params.copy(), D[0], o.pending.copy(), o.applied_torque,
                          o.levels.torque_lag, DEFAULT_DT, self.env_config.n_substeps)
            u_prev = o.pending[-1]
        cfg = self.cost_array(o.static_bounce, u_prev, o.task.q3_start)
        _, self._mu = self._solve(x0, t0, o.plan.copy(), o.params[None].copy(), U, cfg, n_iter, self._mu, D)
        a = U[0].copy()
        U[:-1] = U[1:]
        act = np.asarray(a[:self.action_dim], dtype=np.float32)
        return act, np.zeros(1)


def _held_ground(d: np.ndarray, t: float, p: np.ndarray) -> np.ndarray:
    """A disturbance row (1 x D_TABLE) whose ground stands still at the heights that row ``d`` gives under
    each support at time ``t`` (static offsets, no road), with ``d``'s push: the road ahead unknown."""
    g1, _, g2, _, _ = K.ground_at(d, t, p)
    out = d[None, :K.D_TABLE].copy()    # the header: the push as it is; the road table is not needed
    out[0, K.D_ROAD], out[0, K.D_SPEED] = 0.0, 0.0
    out[0, K.D_OFF1], out[0, K.D_OFF2] = g1, g2
    return out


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

    The estimator is its own object (:class:`~.estimator.SensorEstimator`, module :mod:`.estimator`); this
    class runs it on each state row and solves from its estimate.

    Real conditions. It may know what a machine's data sheet says: the episode's
    <data sheet> levels
    (the conditions' table marks them: ``condition_specs.MPC_DATA_SHEET``), read from the bound env's
    ``levels`` at each episode start (unbound, or bound to something without ``levels``: none of them). It
    does not know the sensor bias, the noise's realisation, the road or the pushes (its model is an ideal
    plant: ``kernel.NO_DISTURBANCE``).

    * noise (``noise_filter``): a fixed-gain predictor-corrector on the measured state, x = x_pred +
      L (x_meas - x_pred), x_pred being the one-step model prediction from the previous filtered state under
      the command applied over that step (the estimator's nominal prediction); L per entry is the
      steady-state Kalman gain of the model's one-step error against the data sheet's noise
      (:func:`~.estimator.filter_gains`), 1 (no filtering) on an entry without noise;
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

    def __init__(self, action_dim: int = 2, params: Params | None = None, **config: Any) -> None:
        super().__init__(action_dim, params, **config)
        self._env = None
        self.estimator = self._estimator()

    def bind(self, env: gym.Env[Any, Any]) -> None:
        super().bind(env)
        self._env = env
        self.estimator = self._estimator()

    def _estimator(self) -> SensorEstimator:
        """Its estimator, on the parameters, the env configuration and the action dimension it has now."""
        return SensorEstimator(self.params, self.env_config, self.config, self.action_dim)

    @property
    def layout(self) -> StateLayout:
        """The layout of its state rows (:class:`~.estimator.StateLayout`: the estimates, the queue, the
        warm start, ...)."""
        return self.estimator.layout

    def data_sheet(self) -> Levels:
        """The levels the MPC may know (those of ``condition_specs.MPC_DATA_SHEET`` in its bound env's ``levels``
        now: read at each episode's start, after the env's reset; every other condition off); ``Levels()`` (no
        delay, lag or noise) when unbound."""
        lv = getattr(getattr(self._env, "unwrapped", None), "levels", None)
        if not isinstance(lv, Levels):
            return Levels()
        return Levels(**{name: getattr(lv, name) for name in MPC_DATA_SHEET})

    def _act(self, r: Readings, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = r.n
        tau = np.zeros(n)
        valve = np.zeros(n)
        H = self.config.horizon
        est, L = self.estimator, self.layout
        for i in range(n):
            s = state[i]
            first = bool(s[L.init] == 0.0)
            if first:
                est.start(r, i, s, self.data_sheet())
                s[L.mu] = 1e-6
                s[L.u] = self._initial_actions(H, s[L.a0]).reshape(-1)
            x0, plan, P = est.observe(r, i, s, first)
            xk, tk = est.ahead_of_delay(s, x0, plan, P)
            U = s[L.u].reshape(H, NU)   # a view: solved in place
            cfg = self.cost_array(s[L.y0] + s[L.yoff], (s[L.a0], s[L.a1]), s[L.q3h])
            n_iter = self.config.reset_iterations if first else self.config.iterations
            _, s[L.mu] = self._solve(xk, tk, plan, P, U, cfg, n_iter, s[L.mu])
            a = U[0].copy()
            U[:-1] = U[1:]
            est.issue(s, a)
            est.remember(s, plan, x0)
            tau[i] = a[0] * self.params.tau_max
            valve[i] = a[1]
        return tau, valve, state


# the data sheet's conditions in the docstring, from the conditions' table
if MPC.__doc__:   # (None under python -OO)
    MPC.__doc__ = MPC.__doc__.replace("<data sheet>", keyword_list(MPC_DATA_SHEET, "``"))

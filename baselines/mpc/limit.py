"""``limit``: the benchmark's true floor, the non-causal optimum of one episode's return.

At each reset :class:`Limit` reads the true task from its env (``oracle_state``: the state, the
parameters, the whole main-arm plan, the disturbance row with the whole road and bump, the commands still
queued), rolls ``mpc-oracle`` out through the whole episode on a copy of the env (the warm start), and then
optimises the full episode's actions at once with the MPCs' iLQR (:func:`.solver.mpc_solve`) over every
step of the episode, with the env's own model (its RK4 substeps and disturbance row) and the env's reward
as the cost (no terminal, action-rate or home terms), iterated until an iteration improves the cost by
less than ``tolerance`` (relative) or ``iterations`` are spent. It then plays the optimised actions open
loop. On a deterministic plant (no pushes, no torque lag: the solver's model is then the env's, step for
step) the return it gets is the optimised cost's negative, and it is never below the warm start's:
the benchmark reports every controller against it.

It knows what no controller can: the future. It is a bound, not a controller. Sensor noise and bias do
not touch it (it reads the true state); an action delay is planned through (it optimises the applied
actions and sends each one delay steps early); pushes after the first step and a torque lag are outside
its model (then its return is a near-optimum, not a bound).
"""
from __future__ import annotations

import copy
import math
import time
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from balarm_env.physics import DEFAULT_DT, Params
from balarm_env.physics import kernel as K

from .config import MPCConfig
from .controllers import MPCOracle, _MPCBase
from .estimator import ahead
from .solver import _SX, G_NSUB, NA, NU, _backward, _linearize, ground_track, mpc_solve

__all__ = ["Limit"]


class Limit(_MPCBase):
    """The non-causal optimum of an episode's return (module docstring); ``make_controller("limit", env)``.

    Options: ``iterations`` (most iLQR iterations over the whole episode, default 100), ``tolerance``
    (stop when an iteration improves the cost by less than this fraction, default 1e-7) and
    ``warm_start`` (a dict of ``mpc-oracle`` options for the warm start's rollout). ``last_plan`` holds the
    last episode's numbers: the warm start's return, the optimum's cost (over the steps after the delay's
    queue) and ``expected_return`` (the queue's steps' rewards minus that cost: the return the episode
    gets on a deterministic plant), the iterations and the seconds."""

    name = "limit"
    needs_env = True
    # read-only, as the other controllers' (the warm start's options too)
    defaults = MappingProxyType({"iterations": 100, "tolerance": 1e-7, "warm_start": MappingProxyType({})})

    def __init__(self, action_dim: int = 2, params: Params | None = None, iterations: int = 100,
                 tolerance: float = 1e-7, warm_start: Mapping[str, Any] | None = None) -> None:
        super().__init__(action_dim, params)
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
            raise ValueError(f"limit iterations must be a whole number >= 1, got {iterations!r}")
        if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not 0 <= tolerance < 1:
            raise ValueError(f"limit tolerance must be a number in [0, 1), got {tolerance!r}")
        if warm_start is not None and not isinstance(warm_start, Mapping):
            raise ValueError(f"limit warm_start must be a dict of mpc-oracle options, got {warm_start!r}")
        self.iterations = int(iterations)
        self.tolerance = float(tolerance)
        self.warm_start = dict(warm_start or {})
        MPCConfig.from_kwargs(self.warm_start, "limit warm_start")   # (validated now, not mid-benchmark)
        self._env = None
        self._U: np.ndarray | None = None
        self._X: np.ndarray = np.zeros(0)
        self._Kg: np.ndarray = np.zeros(0)
        self._prev: np.ndarray = np.zeros(0)
        self._delay = 0
        self._k = 0
        self.last_plan: dict[str, Any] = {}

    def bind(self, env: gym.Env[Any, Any]) -> None:
        super().bind(env)
        self._env = env
        self._U = None

    def _episode_steps(self) -> int:
        steps = getattr(getattr(self._env, "spec", None), "max_episode_steps", None)
        if steps is None or steps < 1:
            raise ValueError("limit plans a whole episode: its env needs a time limit (gym.make(id) has 1000 "
                             f"steps; got max_episode_steps={steps!r})")
        return int(steps)

    def _warm_start(self, n: int, observation: npt.ArrayLike) -> np.ndarray:
        """The applied actions of ``mpc-oracle`` over the episode, on a copy of the env (n, 2), read from
        the copy's ``oracle_state``. The oracle is handed the episode's first ``observation`` (the copy's
        too: it is the env's now), then the copy's; it acts on the copy's ``oracle_state`` alone."""
        twin = copy.deepcopy(self._bound())
        oracle = MPCOracle(self.action_dim, self.params, **self.warm_start)
        oracle.bind(twin)
        obs = np.asarray(observation)
        U = np.zeros((n, 2))
        o = twin.oracle_state
        hold = o.action.copy()
        delay = o.levels.action_delay
        state: np.ndarray | None = None
        start, ret, queued = True, 0.0, 0.0
        for k in range(n):
            a, state = oracle.predict(obs, state=state, episode_start=np.array([start]))
            start = False
            obs, r, term, _, _ = twin.step(a)
            ret += r
            queued += r if k < delay else 0.0   # (the steps the queue fills: the same whatever is commanded)
            U[k] = twin.oracle_state.action   # the applied action (the command given delay steps before)
            if term:
                U[k + 1:] = hold
                break
        self.last_plan = {"warm_start_return": ret, "queued_return": queued}
        return U

    def _plan(self, observation: npt.ArrayLike) -> None:
        t_start = time.perf_counter()
        o = self._oracle_state()
        n = self._episode_steps()
        delay = o.levels.action_delay
        U_all = self._warm_start(n, observation)
        # the first `delay` applied actions are the queue's: plan the rest from the state they lead to
        x = o.state.copy()
        t = o.time
        if delay:
            t, _ = ahead(x, t, o.plan.copy(), o.params.copy(), o.disturbance.copy(), o.pending.copy(),
                         o.applied_torque, o.levels.torque_lag, DEFAULT_DT, self.env_config.n_substeps)
        U = U_all[delay:].copy()
        u_prev = o.pending[-1] if delay else o.action
        cost_cfg = MPCConfig(terminal_weight=0.0, q3_rate_weight=0.0, action_rate_weight=0.0, q3_home_weight=0.0)
        cfg = cost_cfg.cost_array(self.env_config, self.action_dim, self._omega, o.static_bounce, u_prev)
        cfg[G_NSUB] = self.env_config.n_substeps   # the env's own model, step for step
        P = o.params[None].copy()
        D = o.disturbance[None].copy()
        plan = o.plan.copy()
        mu = 1e-6
        cost = math.inf
        history: list[float] = []
        for it in range(self.iterations):
            new, mu = mpc_solve(x.copy(), t, plan, P, D, U, cfg, 1, mu)
            history.append(new)
            if it > 0 and cost - new <= self.tolerance * abs(cost):
                cost = min(cost, new)
                break
            cost = new
        # the optimum's trajectory and its iLQR feedback gains: the replay follows the nominal with them (the
        # free compensating arm under open-loop torques is unstable: rounding would grow into a fall)
        H = U.shape[0]
        Xn, A, B = np.empty((H + 1, K.NX)), np.empty((H, K.NX, K.NX)), np.empty((H, K.NX, NU))
        YG = ground_track(D, t, P, H)
        _linearize(x.copy(), t, plan, P, D, YG, U, cfg, Xn, A, B)
        dvec, Kg = np.empty((H, NU)), np.empty((H, NU, NA))
        ok = False
        for _ in range(8):
            ok, _, _ = _backward(Xn, YG, U, A, B, cfg, mu, dvec, Kg)
            if ok:
                break
            mu *= 10.0
        if not ok:
            Kg[:] = 0.0
        self._U, self._X, self._Kg, self._delay = U, Xn, Kg, delay
        self._prev = np.array(u_prev, dtype=np.float64)
        self._k = 0
        self.last_plan.update(cost=cost, iterations=len(history), seconds=time.perf_counter() - t_start,
                              history=history, expected_return=self.last_plan["queued_return"] - cost)

    def _command(self) -> np.ndarray:
        """The command of this step: the optimum's action for the step it will act in (delay steps on),
        corrected by the feedback gains from the true state then (predicted through the queue)."""
        k = self._k
        U, X, Kg, delay = self._U, self._X, self._Kg, self._delay
        assert U is not None
        if k >= U.shape[0]:
            return U[-1].copy()
        o = self._oracle_state()
        x = o.state.copy()
        if delay:
            ahead(x, o.time, o.plan.copy(), o.params.copy(), o.disturbance.copy(), o.pending.copy(),
                  o.applied_torque, o.levels.torque_lag, DEFAULT_DT, self.env_config.n_substeps)
        prev = o.pending[-1] if delay else o.action
        a = U[k].copy()
        dx = (x - X[k]) / _SX
        du = prev - (U[k - 1] if k > 0 else self._prev)
        a += Kg[k, :, :K.NX] @ dx + Kg[k, :, K.NX:] @ du
        a[0] = min(max(a[0], -1.0), 1.0)
        a[1] = min(max(a[1], -1.0), 1.0) if self.action_dim == 2 else 0.0
        return a

    def predict(self, observation: npt.ArrayLike, state: npt.ArrayLike | None = None,
                episode_start: npt.ArrayLike | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, np.ndarray]:
        fresh = self._bound_start(observation, state, episode_start)
        if fresh or self._U is None:
            self._plan(observation)
        a = self._command()
        self._k += 1
        return np.asarray(a[:self.action_dim], dtype=np.float32), np.zeros(1)

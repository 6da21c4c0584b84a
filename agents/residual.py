"""Residual policies: the learned action is added to a classical controller's action.

A residual agent acts through ``a = clip(base(obs) + scale * a_learned, -1, 1)``, where ``base`` is one
of the ``baselines`` controllers. With ``base = "passive"`` (a PD hold of the compensating arm at its
start angle, valves closed) the prior only keeps the unstable arm from falling during early
exploration; everything else the agent does is learned. Training wraps the vectorised env in
:class:`ResidualVecEnv`; evaluation (:class:`agents.policy.SB3Policy`) applies the same sum, so the
learned part always sees and acts on exactly what it was trained on.
"""
from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper


def combine(base_action: np.ndarray, residual: np.ndarray, scale: float) -> np.ndarray:
    return np.clip(base_action + scale * np.asarray(residual, dtype=np.float32), -1.0, 1.0).astype(np.float32)


class ResidualVecEnv(VecEnvWrapper):
    """SB3 VecEnv wrapper: the agent's actions are residuals on top of a baseline controller."""

    def __init__(self, venv, base: str, env_id: str, scale: float = 1.0) -> None:
        from baselines import make_controller
        super().__init__(venv)
        if not 0.0 < scale <= 2.0:
            raise ValueError(f"residual scale must lie in (0, 2], got {scale}")
        self.controller = make_controller(base, env_id)
        self.scale = float(scale)
        self._obs = None
        self._state = None
        self._starts = np.ones(venv.num_envs, dtype=bool)

    def reset(self):
        self._obs = self.venv.reset()
        self._state = None
        self._starts[:] = True
        return self._obs

    def step_async(self, actions: np.ndarray) -> None:
        base, self._state = self.controller.predict(self._obs, state=self._state, episode_start=self._starts)
        self._starts[:] = False
        self.venv.step_async(combine(base, actions, self.scale))

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self._obs = obs
        self._starts = np.asarray(dones, dtype=bool).copy()
        return obs, rewards, dones, infos

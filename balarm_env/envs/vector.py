"""Native vector environment: N BalArm systems advanced by one call of the compiled kernel.

``gym.make_vec("BalArm-v0", num_envs=N, vectorization_mode="vector_entry_point")`` returns a
:class:`BalArmVectorEnv`. Sub-environment i behaves exactly like ``gym.make(id)`` reset with seed
``seed + i``: the same task draws (from its own generator), the same physics (the same kernel), the same
observation and reward (the same compiled step), and the same 1000-step time limit.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .balarm import BalArmBaseEnv, BalArmEnv, BalArmFixedMassEnv, BalArmRandomEnv, check_action
from .core import FAILURES, INFO_KEYS, BatchEngine

__all__ = ["BalArmVectorEnv", "make_balarm_vec", "make_fixed_mass_vec", "make_random_vec"]

_INFO_FAILURES = np.array(FAILURES, dtype=object)


class BalArmVectorEnv(VectorEnv):
    """N independent BalArm environments in one batch (Gymnasium ``VectorEnv``).

    ``autoreset_mode`` is ``NEXT_STEP`` by default (Gymnasium's default): the step after a sub-env ends
    resets it, ignoring its action, and returns its first observation with reward 0. ``SAME_STEP`` resets
    in the same step and puts the last observation in ``infos["final_obs"]`` (as SB3 expects).

    ``num_threads`` (default 1) splits the batch into that many contiguous row ranges, stepped in
    parallel threads by the compiled step (which releases the GIL): the same transitions, bit for bit,
    as one thread. Meant for large batches (N in the hundreds or more) on a machine with free cores.
    """

    def __init__(self, env_cls: type[BalArmBaseEnv], num_envs: int, max_episode_steps: int = 1000,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, num_threads: int = 1,
                 **env_kwargs: Any) -> None:
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if not isinstance(max_episode_steps, (int, np.integer)) or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be a positive integer, got {max_episode_steps!r}")
        if isinstance(num_threads, bool) or not isinstance(num_threads, (int, np.integer)) or num_threads < 1:
            raise ValueError(f"num_threads must be a positive integer, got {num_threads!r}")
        autoreset_mode = AutoresetMode(autoreset_mode)
        if autoreset_mode == AutoresetMode.DISABLED:
            raise ValueError("autoreset_mode DISABLED is not supported; use NEXT_STEP or SAME_STEP")
        if env_kwargs.get("render_mode") is not None:
            raise ValueError("the vector env does not render; render a single env (gym.make) instead")
        env_kwargs.pop("render_mode", None)
        self.prototype = env_cls(**env_kwargs)   # holds the validated config and the task logic
        self.num_envs = int(num_envs)
        self.max_episode_steps = int(max_episode_steps)
        self.metadata = {"autoreset_mode": autoreset_mode, "render_modes": []}
        self.render_mode = None
        self.single_observation_space = self.prototype.observation_space
        self.single_action_space = self.prototype.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.hydraulics = self.prototype.hydraulics
        self.engine = BatchEngine(self.num_envs, self.prototype.config, num_threads=int(num_threads))
        self._rngs = [seeding.np_random()[0] for _ in range(self.num_envs)]
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._ready = False

    @property
    def config(self):
        return self.prototype.config

    def _reset_row(self, i: int, options: dict | None) -> None:
        task = self.prototype._make_task(options, self._rngs[i])
        self.engine.reset_row(i, task)
        self._elapsed[i] = 0

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | list[dict] | None = None):
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be an int or a list of {self.num_envs} seeds, got {len(seeds)}")
        for i, s in enumerate(seeds):
            if s is not None or not self._ready:
                self._rngs[i] = seeding.np_random(s)[0]
        if isinstance(options, (list, tuple)):
            if len(options) != self.num_envs:
                raise ValueError(f"options must be a dict or a list of {self.num_envs} dicts")
            per_env = list(options)
        else:
            per_env = [options] * self.num_envs
        for i in range(self.num_envs):
            self._reset_row(i, per_env[i] or None)
        self._needs_reset[:] = False
        self._ready = True
        return self.engine.obs.astype(np.float32), self._infos()

    def _check_actions(self, actions) -> np.ndarray:
        return check_action(actions, self.action_space.shape)

    def step(self, actions):
        if not self._ready:
            raise RuntimeError("call reset() before step()")
        a = self._check_actions(actions)
        e = self.engine
        e.act[:, 0] = a[:, 0]
        e.act[:, 1] = a[:, 1] if self.hydraulics else 0.0
        if not e.step():
            bad = np.nonzero(~np.isfinite(a).all(axis=1))[0]
            raise ValueError(f"actions of env(s) {bad.tolist()} contain NaN or infinite values: "
                             f"{a[bad].tolist()}; actions must be finite (values outside [-1, 1] are clipped)")
        self._elapsed += 1
        rewards = e.reward.copy()
        terminated = e.status != 0.0
        truncated = (self._elapsed >= self.max_episode_steps) & ~terminated
        mode = self.metadata["autoreset_mode"]
        infos = self._infos()
        if mode == AutoresetMode.NEXT_STEP:
            pending = np.nonzero(self._needs_reset)[0]
            for i in pending:
                self._reset_row(i, None)
            if len(pending):
                rewards[pending] = 0.0
                terminated[pending] = False
                truncated[pending] = False
                infos = self._infos()
            self._needs_reset = terminated | truncated
            obs = e.obs.astype(np.float32)
        else:  # SAME_STEP
            done = np.nonzero(terminated | truncated)[0]
            obs_final = e.obs.astype(np.float32)
            for i in done:
                self._reset_row(i, None)
            obs = e.obs.astype(np.float32)
            if len(done):
                mask = np.zeros(self.num_envs, dtype=bool)
                mask[done] = True
                infos["final_obs"] = obs_final
                infos["_final_obs"] = mask
                infos["final_info"] = {k: v for k, v in infos.items() if not k.startswith(("final", "_final"))}
                infos["_final_info"] = mask
        return obs, rewards, terminated, truncated, infos

    def _infos(self) -> dict:
        e = self.engine
        block = e.info.T.copy()   # one copy: row k is INFO_KEYS[k] over the envs
        info = dict(zip(INFO_KEYS, block))
        info["failure"] = _INFO_FAILURES[e.status.astype(np.int64)]
        return info

    def close_extras(self, **kwargs: Any) -> None:
        prototype = getattr(self, "prototype", None)   # absent if __init__ failed
        if prototype is not None:
            prototype.close()
        engine = getattr(self, "engine", None)
        if engine is not None:
            engine.close()


def make_balarm_vec(num_envs: int = 1, **kwargs: Any) -> BalArmVectorEnv:
    """Vector entry point of BalArm-v0."""
    return BalArmVectorEnv(BalArmEnv, num_envs, **kwargs)


def make_fixed_mass_vec(num_envs: int = 1, **kwargs: Any) -> BalArmVectorEnv:
    """Vector entry point of BalArmFixedMass-v0."""
    return BalArmVectorEnv(BalArmFixedMassEnv, num_envs, **kwargs)


def make_random_vec(num_envs: int = 1, **kwargs: Any) -> BalArmVectorEnv:
    """Vector entry point of BalArmRandom-v0."""
    return BalArmVectorEnv(BalArmRandomEnv, num_envs, **kwargs)


"""Native vector environment: N BalArm systems advanced by one call of the compiled kernel.

``gym.make_vec("BalArm-v0", num_envs=N, vectorization_mode="vector_entry_point")`` returns a
:class:`BalArmVectorEnv`. Sub-environment i behaves exactly like ``gym.make(id)`` reset with seed
``seed + i``: the same task draws (from its own generator), the same physics (the same kernel), the same
observation and reward (the same compiled step), and the same 1000-step time limit.
"""
from __future__ import annotations

from typing import Any, cast

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .balarm import BalArmBaseEnv, BalArmEnv, BalArmFixedMassEnv, BalArmRandomEnv, BalArmRoughEnv, check_action
from .config import episode_seed
from .core import FAILURE_NONE, INFO_KEYS, BatchEngine, EnvConfig

__all__ = ["BalArmVectorEnv", "make_balarm_vec", "make_fixed_mass_vec", "make_random_vec"]

class BalArmVectorEnv(VectorEnv[np.ndarray, np.ndarray, np.ndarray]):
    """N independent BalArm environments in one batch (Gymnasium ``VectorEnv``).

    Its steps, resets and infos follow Gymnasium's vector semantics exactly, in both autoreset modes: it
    returns what ``gym.make_vec(id, N, vectorization_mode="sync")`` returns, infos and their ``_key`` masks
    included (``tests/test_vector.py`` checks it with ``gymnasium.utils.env_match``).

    ``autoreset_mode`` is ``NEXT_STEP`` by default (Gymnasium's default): the step after a sub-env ends
    resets it, ignoring its action, and returns its first observation with reward 0. ``SAME_STEP`` resets
    in the same step and puts the last observation and info in ``infos["final_obs"]`` and
    ``infos["final_info"]`` (as SB3 expects). Pass it as a keyword of ``make_vec`` itself:
    ``gym.make_vec(id, N, vectorization_mode="vector_entry_point", autoreset_mode="SameStep")``
    (Gymnasium refuses ``vector_kwargs=`` for a vector entry point; for ``"sync"`` and ``"async"`` it is
    ``vector_kwargs={"autoreset_mode": ...}``).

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
        self.engine = BatchEngine(self.num_envs, self.prototype.config, num_threads=int(num_threads),
                                  with_road=True if self.prototype.draws_roads else None)
        self._rngs = [seeding.np_random()[0] for _ in range(self.num_envs)]
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._ready = False

    @property
    def config(self) -> EnvConfig:
        return self.prototype.config

    def _reset_row(self, i: int, options: dict[str, Any] | None) -> None:
        task = self.prototype._make_task(options, self._rngs[i])
        levels = self.prototype._make_levels(self._rngs[i])   # (as the single env draws)
        self.engine.reset_row(i, task, episode_seed(levels, self._rngs[i]), levels)
        self._elapsed[i] = 0

    def _check_open(self, what: str) -> None:
        if self.closed:
            raise gym.error.ClosedEnvironmentError(f"{what}() called after close(); make a new vector env "
                                                   "(gym.make_vec) to go on")

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | list[dict[str, Any]] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        self._check_open("reset")
        seeds: list[int | None]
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
            per_env: list[dict[str, Any] | None] = list(options)
        else:
            per_env = [options] * self.num_envs
        for i in range(self.num_envs):
            self._reset_row(i, per_env[i] or None)
        self._needs_reset[:] = False
        self._ready = True
        return self.engine.obs.astype(np.float32), self._infos()

    def _check_actions(self, actions: npt.ArrayLike) -> np.ndarray:
        # (a Box: batch_space of the single env's Box, which its type does not say)
        return check_action(actions, cast("tuple[int, ...]", self.action_space.shape))

    def step(self, actions: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One step of every sub-env, with Gymnasium's vector semantics (those of ``SyncVectorEnv``).

        ``NEXT_STEP``: a sub-env that ended on the previous step is reset instead of stepped (its action is
        ignored); it returns its first observation and reset info, reward 0, ``terminated = truncated =
        False``. ``SAME_STEP``: a sub-env that ends is reset in the same step; it returns the new episode's
        observation and reset info, and the finished episode's last observation and info go to
        ``infos["final_obs"]`` (an object array, ``None`` for the other sub-envs) and
        ``infos["final_info"]`` (a dict of arrays), each with its ``_`` mask. Every info key ``k`` comes with
        its boolean mask ``infos["_k"]``.
        """
        self._check_open("step")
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
        terminated = e.status != FAILURE_NONE
        truncated = self._elapsed >= self.max_episode_steps   # as TimeLimit: also on a terminating step
        if self.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP:
            pending = np.nonzero(self._needs_reset)[0]
            for i in pending:
                self._reset_row(int(i), None)
            rewards[pending] = 0.0
            terminated[pending] = False
            truncated[pending] = False
            self._needs_reset = terminated | truncated
            return e.obs.astype(np.float32), rewards, terminated, truncated, self._infos()
        done = terminated | truncated   # SAME_STEP
        if not done.any():
            return e.obs.astype(np.float32), rewards, terminated, truncated, self._infos()
        final_obs = np.full(self.num_envs, None, dtype=object)
        last = e.obs.astype(np.float32)
        for i in np.nonzero(done)[0]:
            final_obs[i] = last[i]
        final_info = self._infos(done)
        for i in np.nonzero(done)[0]:
            self._reset_row(int(i), None)
        infos = {"final_obs": final_obs, "_final_obs": done.copy(), "final_info": final_info,
                 "_final_info": done.copy()}
        infos.update(self._infos())
        return e.obs.astype(np.float32), rewards, terminated, truncated, infos

    def _infos(self, mask: np.ndarray | None = None) -> dict[str, Any]:
        """The sub-envs' infos as Gymnasium's vector envs batch them: per key an array over the sub-envs
        (float64, ``failure_code`` int64) and its boolean mask ``_key``. With ``mask``, only those sub-envs
        carry the info; the others hold 0 and False, as ``SyncVectorEnv`` fills them."""
        e = self.engine
        block = e.info.T.copy()   # one copy: row k is INFO_KEYS[k] over the envs
        codes = e.status.astype(np.int64)
        if mask is None:
            mask = np.ones(self.num_envs, dtype=bool)
        else:
            block[:, ~mask] = 0.0
            codes[~mask] = 0
        info: dict[str, Any] = {}
        for key, values in zip(INFO_KEYS, block):
            info[key] = values
            info[f"_{key}"] = mask.copy()
        info["failure_code"] = codes
        info["_failure_code"] = mask.copy()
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



def make_rough_vec(num_envs: int = 1, **kwargs: Any) -> BalArmVectorEnv:
    """Vector entry point of BalArmRough-v0."""
    return BalArmVectorEnv(BalArmRoughEnv, num_envs, **kwargs)

"""stable-baselines3 ``VecEnv`` over the native vector environment.

``BalArmSB3VecEnv("BalArm-v0", n_envs)`` gives SB3 the same transitions as
``DummyVecEnv([lambda: gym.make("BalArm-v0")] * n_envs)`` (same seeding rule: ``seed(s)`` seeds env i with
``s + i`` at the next reset), but steps all envs in one compiled call. Infos carry
``terminal_observation`` and ``TimeLimit.truncated`` as SB3 expects, and the finished episode's
``failure_code`` (see ``balarm_env.envs.FAILURES``); the physical quantities of the
single env's info are left out to keep the step cheap.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

import balarm_env

if TYPE_CHECKING:
    from balarm_env.envs.vector import BalArmVectorEnv

__all__ = ["BalArmSB3VecEnv", "make_sb3_vec_env"]


class BalArmSB3VecEnv(VecEnv):
    def __init__(self, env_id: str, n_envs: int, env_kwargs: dict[str, Any] | None = None) -> None:
        if env_id not in balarm_env.ENV_IDS:
            raise ValueError(f"BalArmSB3VecEnv serves the BalArm ids {list(balarm_env.ENV_IDS)}, got {env_id!r}")
        self.env_id = env_id
        self.venv = cast("BalArmVectorEnv", gym.make_vec(
            env_id, num_envs=n_envs, vectorization_mode="vector_entry_point", autoreset_mode=AutoresetMode.SAME_STEP,
            **(env_kwargs or {})))
        self.render_mode = None
        super().__init__(n_envs, self.venv.single_observation_space, self.venv.single_action_space)
        self._actions: np.ndarray | None = None

    # ---- VecEnv API ----
    def reset(self) -> np.ndarray:
        opts = self._options
        options = opts[0] if all(o == opts[0] for o in opts) else opts
        obs, _info = self.venv.reset(seed=list(self._seeds), options=options or None)
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        # (self._actions: set by step_async, which SB3 calls first)
        obs, rewards, terminated, truncated, infos = self.venv.step(cast(np.ndarray, self._actions))
        dones = terminated | truncated
        out: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for i in np.nonzero(dones)[0]:
            out[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            out[i]["terminal_observation"] = infos["final_obs"][i]
            out[i]["failure_code"] = int(infos["final_info"]["failure_code"][i])
        return obs, rewards.astype(np.float32), dones, out

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self.venv.prototype, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"BalArmSB3VecEnv shares one configuration across envs; cannot set {attr_name!r}")

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        raise AttributeError(f"BalArmSB3VecEnv does not call per-env methods ({method_name!r})")

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper[Any, Any, Any, Any]],
                       indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self) -> list[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)


def make_sb3_vec_env(env_id: str, n_envs: int, env_kwargs: dict[str, Any] | None = None) -> VecEnv:
    """The native batch for BalArm ids with more than one env; DummyVecEnv otherwise."""
    if n_envs > 1 and env_id in balarm_env.ENV_IDS:
        return BalArmSB3VecEnv(env_id, n_envs, env_kwargs)
    from stable_baselines3.common.vec_env import DummyVecEnv
    return DummyVecEnv([lambda: gym.make(env_id, **(env_kwargs or {}))] * n_envs)

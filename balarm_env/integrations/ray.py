"""Ray RLlib integration (extra ``[ray]``): register the BalArm envs with Ray, seeded per worker.

A Gymnasium registry does not reach Ray's worker processes, so RLlib needs ``register_env``::

    from balarm_env.integrations.ray import register_envs
    register_envs()                      # "BalArm-v0", "BalArmFixedMass-v0", "BalArmRandom-v0"
    config = PPOConfig().environment("BalArm-v0", env_config={"seed": 7, "pitch_limit": 0.05})

Each env is built from RLlib's ``EnvContext``: its keys are the env's keyword arguments (``seed`` is
taken out), and its first reset without a seed uses ``seed + 1000 * worker_index + vector_index``, so
every env of every env runner draws its own tasks, reproducibly. (When RLlib itself passes a seed to
``reset``, that seed is used.)
"""
from __future__ import annotations

from typing import Any

import gymnasium as gym

import balarm_env

__all__ = ["make_env", "register_envs", "ContextSeeded", "env_seed"]

SEED_STRIDE = 1000


def env_seed(base: int, worker_index: int, vector_index: int) -> int:
    return int(base) + SEED_STRIDE * int(worker_index) + int(vector_index)


class ContextSeeded(gym.Wrapper):
    """Seeds the first reset from the worker and vector index when the caller gives no seed."""

    def __init__(self, env: gym.Env, seed: int) -> None:
        super().__init__(env)
        self.context_seed = seed
        self.seeds_used: list[int | None] = []
        self._first = True

    def reset(self, *, seed=None, options=None):
        if self._first and seed is None:
            seed = self.context_seed
        self._first = False
        self.seeds_used.append(seed)
        return self.env.reset(seed=seed, options=options)


def make_env(env_id: str, env_config: Any) -> gym.Env:
    """Build ``env_id`` from an RLlib ``EnvContext`` (or any mapping with optional index attributes)."""
    if env_id not in balarm_env.ENV_IDS:
        raise ValueError(f"unknown BalArm env {env_id!r}; ids: {list(balarm_env.ENV_IDS)}")
    kwargs = dict(env_config or {})
    base = kwargs.pop("seed", 0)
    worker = getattr(env_config, "worker_index", 0)
    vector = getattr(env_config, "vector_index", 0)
    env = gym.make(env_id, **kwargs)
    return ContextSeeded(env, env_seed(base, worker, vector))


def register_envs() -> list[str]:
    """Register every BalArm id with Ray under its Gymnasium name; returns the names."""
    from ray.tune.registry import register_env
    for env_id in balarm_env.ENV_IDS:
        register_env(env_id, lambda cfg, _id=env_id: make_env(_id, cfg))
    return list(balarm_env.ENV_IDS)

"""The distilled student: a plain SB3 ``PPO`` ``MlpPolicy`` acting from the observation, its frozen observation
statistics, and its fit to a teacher's labels (the mean squared error of its Gaussian's mean)."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

if TYPE_CHECKING:
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.running_mean_std import RunningMeanStd
    from stable_baselines3.common.vec_env import VecNormalize

__all__ = ["make_student", "fixed_normalizer", "load_normalize", "load_student", "fit"]


def make_student(env: gym.Env[Any, Any], net_width: int = 128, seed: int = 0, log_std_init: float = -2.0) -> PPO:
    """A fresh PPO with a tanh MLP policy (what PPO fine-tuning starts from), on ``env``."""
    import torch.nn as nn
    from stable_baselines3 import PPO
    return PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0, n_steps=1024, batch_size=256,
               policy_kwargs=dict(net_arch=dict(pi=[net_width, net_width], vf=[net_width, net_width]),
                                  activation_fn=nn.Tanh, log_std_init=log_std_init, ortho_init=False))


def fixed_normalizer(env_id: str, obs: np.ndarray, clip_obs: float = 10.0,
                     env_kwargs: dict[str, Any] | None = None) -> VecNormalize:
    """VecNormalize with statistics fixed from ``obs`` (observations only; rewards are not normalised)."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    vn = VecNormalize(DummyVecEnv([lambda: gym.make(env_id, **(env_kwargs or {}))]), norm_obs=True, norm_reward=False,
                      clip_obs=clip_obs)
    obs_rms = cast("RunningMeanStd", vn.obs_rms)   # (SB3's type allows dict observations; these are arrays)
    obs_rms.mean = obs.mean(axis=0).astype(np.float64)
    obs_rms.var = obs.var(axis=0).astype(np.float64) + 1e-8
    obs_rms.count = float(len(obs))
    vn.training = False
    return vn


def load_normalize(run: Path, env_id: str, env_kwargs: dict[str, Any]) -> VecNormalize:
    """The frozen VecNormalize statistics saved in ``run``."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import balarm_env  # noqa: F401
    normalize = VecNormalize.load(str(run / "vecnormalize.pkl"), DummyVecEnv([lambda: gym.make(env_id, **env_kwargs)]))
    normalize.training = False
    return normalize


def load_student(run: Path, env_id: str, env_kwargs: dict[str, Any],
                 env: gym.Env[Any, Any] | None = None) -> tuple[PPO, VecNormalize]:
    """The student saved in ``run`` and its frozen VecNormalize statistics (``env``: the model's env, if any)."""
    from stable_baselines3 import PPO
    return PPO.load(run / "model.zip", env=env, device="cpu"), load_normalize(run, env_id, env_kwargs)


def fit(model: PPO, normalize: VecNormalize, obs: np.ndarray, acts: np.ndarray, epochs: int = 30, batch: int = 256,
        lr: float = 1e-3, seed: int = 0) -> float:
    """Fit the policy's action mean to the teacher's actions (MSE, Adam); returns the final mean loss."""
    import torch as th
    policy = model.policy
    x = th.as_tensor(normalize.normalize_obs(obs), dtype=th.float32)
    y = th.as_tensor(acts, dtype=th.float32)
    params = (list(policy.mlp_extractor.policy_net.parameters()) + list(policy.action_net.parameters())
              + list(policy.features_extractor.parameters()))
    opt = th.optim.Adam(params, lr=lr)
    gen = th.Generator().manual_seed(seed)
    loss_mean = float("nan")
    policy.set_training_mode(True)
    for _ in range(epochs):
        perm = th.randperm(len(x), generator=gen)
        total = 0.0
        for k in range(0, len(x), batch):
            idx = perm[k:k + batch]
            features = cast(th.Tensor, policy.extract_features(x[idx]))   # (a shared features extractor: one)
            latent_pi = policy.mlp_extractor.forward_actor(features)
            mean = policy.action_net(latent_pi)
            loss = th.mean((mean - y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        loss_mean = total / len(x)
    policy.set_training_mode(False)
    return loss_mean


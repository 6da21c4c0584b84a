"""Load a saved stable-baselines3 agent as a policy for the evaluation harness.

A saved agent is a directory with ``model.zip`` (or ``best/best_model.zip``), ``config.yml`` and,
when it was trained with normalised observations, ``vecnormalize.pkl``; or the path of a ``.zip`` with
``config.yml`` beside it (or one directory up, for ``best/best_model.zip``).
"""
from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import numpy as np
import yaml

__all__ = ["SB3Policy", "load_policy", "load_any", "resolve_policy"]


class SB3Policy:
    """predict() of a saved model, with its VecNormalize observation statistics applied."""

    def __init__(self, model, obs_rms=None, clip_obs: float = 10.0, epsilon: float = 1e-8, name: str = "sb3",
                 residual: str | None = None, residual_scale: float = 1.0, env_id: str = "BalArm-v0"):
        self.model = model
        self.residual = residual
        self.residual_scale = residual_scale
        self.base = None
        if residual:
            from baselines import make_controller
            self.base = make_controller(residual, env_id)
        self.obs_rms = obs_rms
        self.clip_obs = clip_obs
        self.epsilon = epsilon
        self.name = name

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        if self.obs_rms is None:
            return obs
        return np.clip((obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.epsilon),
                       -self.clip_obs, self.clip_obs).astype(np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """The agent's action; ``state`` carries the residual base controller's memory (None otherwise)."""
        obs = np.asarray(observation, dtype=np.float32)
        action, _ = self.model.predict(self.normalize(obs), deterministic=deterministic)
        if self.base is None:
            return action, None
        from .residual import combine
        base, state = self.base.predict(obs, state=state, episode_start=episode_start)
        return combine(base, action, self.residual_scale), state


def _find(path: Path) -> tuple[Path, Path, Path | None]:
    """(model zip, config.yml, vecnormalize.pkl or None) for a run directory or a model file."""
    if path.is_dir():
        for cand in (path / "model.zip", path / "best" / "best_model.zip", path / "best_model.zip"):
            if cand.exists():
                return _find(cand)
        raise FileNotFoundError(f"no model.zip or best/best_model.zip in {path}")
    if not path.exists():
        raise FileNotFoundError(f"model file {path} does not exist")
    for d in (path.parent, path.parent.parent):
        if (d / "config.yml").exists():
            cfg = d / "config.yml"
            break
    else:
        raise FileNotFoundError(f"no config.yml beside {path} (or one directory up); a saved agent needs "
                                "the config written by `balarm train`")
    vn = None
    for cand in (path.parent / "vecnormalize.pkl", cfg.parent / "vecnormalize.pkl"):
        if cand.exists():
            vn = cand
            break
    return path, cfg, vn


def load_policy(path: str | Path, env_id: str | None = None) -> SB3Policy:
    """A :class:`SB3Policy` from a saved agent; errors name the problem and the file."""
    from agents.experiment import algo_class
    import balarm_env
    import gymnasium as gym

    model_path, cfg_path, vn_path = _find(Path(path))
    try:
        cfg = yaml.safe_load(cfg_path.read_text())
        algo = cfg["algo"]
        trained_on = cfg["env_id"]
    except (yaml.YAMLError, KeyError, TypeError) as e:
        raise ValueError(f"{cfg_path} is not a valid training config (needs 'algo' and 'env_id'): {e}") from None
    if not zipfile.is_zipfile(model_path):
        raise ValueError(f"{model_path} is not a stable-baselines3 model (not a zip archive; corrupt or truncated?)")
    cls = algo_class(algo)
    try:
        model = cls.load(model_path, device="cpu")
    except Exception as e:  # SB3 raises many types for a broken archive
        raise ValueError(f"cannot load {model_path} as a {algo.upper()} model: {type(e).__name__}: {e}") from None
    target = env_id or trained_on
    if target in balarm_env.ENV_IDS:
        env = gym.make(target)
        if model.observation_space.shape != env.observation_space.shape or \
                model.action_space.shape != env.action_space.shape:
            raise ValueError(f"{model_path} was trained on {trained_on} (obs {model.observation_space.shape}, "
                             f"actions {model.action_space.shape}) and does not fit {target} (obs "
                             f"{env.observation_space.shape}, actions {env.action_space.shape})")
        env.close()
    obs_rms, clip = None, 10.0
    if vn_path is not None:
        try:
            with open(vn_path, "rb") as fh:
                vn = pickle.load(fh)
            obs_rms, clip = vn.obs_rms, vn.clip_obs
        except Exception as e:
            raise ValueError(f"cannot read the normalisation statistics {vn_path}: {type(e).__name__}: {e}") from None
    elif cfg.get("normalize"):
        raise FileNotFoundError(f"{cfg_path} says the agent was trained with VecNormalize, but no "
                                f"vecnormalize.pkl is beside {model_path}")
    return SB3Policy(model, obs_rms, clip, name=f"{algo}:{model_path}", residual=cfg.get("residual"),
                     residual_scale=float(cfg.get("residual_scale", 1.0)), env_id=target)


class RLlibPolicy:
    """predict() of an RLlib checkpoint's RLModule (its deterministic action: the Gaussian's mean)."""

    def __init__(self, path: Path) -> None:
        from ray.rllib.core.rl_module.rl_module import RLModule
        mod_dir = path / "learner_group" / "learner" / "rl_module" / "default_policy"
        if not mod_dir.exists():
            raise FileNotFoundError(f"{path} is an RLlib checkpoint without learner_group/learner/rl_module/"
                                    "default_policy; cannot find its policy")
        self.module = RLModule.from_checkpoint(str(mod_dir))
        self.name = f"rllib:{path}"

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        import torch
        obs = np.asarray(observation, dtype=np.float32)
        single = obs.ndim == 1
        batch = torch.from_numpy(np.atleast_2d(obs))
        with torch.no_grad():
            out = self.module.forward_inference({"obs": batch})
        dist = out["action_dist_inputs"].numpy()
        mean = dist[:, : dist.shape[1] // 2]
        act = np.clip(mean, -1.0, 1.0).astype(np.float32)
        return (act[0] if single else act), None


def load_any(path: str | Path, env_id: str | None = None):
    """A saved stable-baselines3 agent or an RLlib checkpoint (``rllib_checkpoint.json``) as a policy."""
    path = Path(path)
    if path.is_dir() and (path / "rllib_checkpoint.json").exists():
        return RLlibPolicy(path)
    return load_policy(path, env_id)


def resolve_policy(name_or_path: str, env_id: str, gains: dict | None = None):
    """A controller of ``baselines`` by name (its tuned gains overridden by ``gains``), or a saved
    stable-baselines3 agent or RLlib checkpoint by path (``gains`` must then be empty)."""
    from baselines import CONTROLLERS, make_controller

    if name_or_path in CONTROLLERS:
        return make_controller(name_or_path, env_id, **(gains or {}))
    if gains:
        raise ValueError(f"gains {sorted(gains)} apply only to a controller ({sorted(CONTROLLERS)}), "
                         f"not to {name_or_path!r}")
    path = Path(name_or_path)
    if path.exists():
        return load_any(path, env_id)
    raise ValueError(f"unknown policy {name_or_path!r}: not a controller ({sorted(CONTROLLERS)}) and no such "
                     "file or directory (give the path of a saved stable-baselines3 model)")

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

__all__ = ["SB3Policy", "load_policy"]


class SB3Policy:
    """predict() of a saved model, with its VecNormalize observation statistics applied."""

    def __init__(self, model, obs_rms=None, clip_obs: float = 10.0, epsilon: float = 1e-8, name: str = "sb3"):
        self.model = model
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
        obs = np.asarray(observation, dtype=np.float32)
        return self.model.predict(self.normalize(obs), state=state, episode_start=episode_start,
                                  deterministic=deterministic)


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
    from agents.train import algo_class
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
    return SB3Policy(model, obs_rms, clip, name=f"{algo}:{model_path}")

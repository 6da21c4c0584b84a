"""What ``balarm train`` and ``balarm tune`` share: hyperparameters, environments, action noise.

The split follows rl-baselines3-zoo's ExperimentManager: a zoo-style entry is *resolved* into the
algorithm's keyword arguments and the run's settings (:func:`resolve`), the training and evaluation
environments are *made* together (:func:`make_envs`, with VecNormalize on both when the entry asks for
it), and the model is built from both (:func:`make_model`). Training (``agents/train.py``) and the
Optuna sweep (``agents/tune.py``) call the same functions, so their set-ups cannot drift apart.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.vec_env import VecEnv

__all__ = ["ALGOS", "OFF_POLICY", "HYPERPARAMS_DIR", "TRAIN_SEED0", "EVAL_SEED0", "Setup", "algo_class",
           "load_hyperparams", "resolve", "make_vec", "make_envs", "make_model"]

ALGOS = ("ppo", "sac", "td3", "tqc")
OFF_POLICY = ("sac", "td3", "tqc")
HYPERPARAMS_DIR = Path(__file__).with_name("hyperparams")
TRAIN_SEED0 = 200_000   # training env i of seed s: TRAIN_SEED0 + 1000 s + i
EVAL_SEED0 = 500_000    # evaluation episodes: EVAL_SEED0 + k (disjoint from the benchmark's 0, 1, ...)


def algo_class(name: str) -> type[BaseAlgorithm]:
    name = name.lower()
    if name in ("ppo", "sac", "td3"):
        import stable_baselines3 as sb3
        return getattr(sb3, name.upper())
    if name == "tqc":
        try:
            from sb3_contrib import TQC
        except ImportError as e:
            raise ImportError("TQC needs sb3-contrib: pip install sb3-contrib (or the [train] extra)") from e
        return TQC
    raise ValueError(f"unknown algorithm {name!r}; choose from {ALGOS}")


def load_hyperparams(algo: str, env_id: str, path: str | Path | None = None) -> dict[str, Any]:
    """The rl-zoo3 style entry of ``env_id`` in ``agents/hyperparams/<algo>.yml`` (or ``path``)."""
    path = Path(path) if path else HYPERPARAMS_DIR / f"{algo}.yml"
    if not path.exists():
        raise FileNotFoundError(f"hyperparameter file {path} not found")
    data = yaml.safe_load(path.read_text())
    if env_id not in data:
        raise KeyError(f"{path} has no entry for {env_id!r}; entries: {sorted(k for k in data if k != 'default')}")
    return dict(data[env_id])


def _linear(initial: float) -> Callable[[float], float]:
    def schedule(progress_remaining: float) -> float:
        return progress_remaining * initial
    return schedule


@dataclass
class Setup:
    """A resolved zoo entry: the algorithm's keyword arguments and the run's settings."""

    algo_kwargs: dict[str, Any]  # passed to the algorithm's constructor
    n_timesteps: int             # the entry's budget
    n_envs: int
    normalize: dict[str, Any] | None   # VecNormalize keyword arguments, or None for no normalisation
    noise_type: str | None       # action noise of TD3-style entries ('normal'), or None
    noise_std: float

    @property
    def gamma(self) -> float:
        return self.algo_kwargs.get("gamma", 0.99)


def resolve(hp: dict[str, Any], n_envs_override: int | None = None) -> Setup:
    """Split a zoo entry into the algorithm's keyword arguments and the run's settings."""
    import torch.nn as nn
    hp = dict(hp)
    n_timesteps = int(float(hp.pop("n_timesteps", 1e5)))
    n_envs = int(hp.pop("n_envs", 1))
    if n_envs_override:
        n_envs = n_envs_override
    normalize = hp.pop("normalize", False)
    if isinstance(normalize, str):
        normalize = eval(normalize, {"__builtins__": {}}, {"True": True, "False": False})  # zoo format
    norm = (normalize if isinstance(normalize, dict) else {}) if normalize else None
    if "policy_kwargs" in hp and isinstance(hp["policy_kwargs"], str):
        hp["policy_kwargs"] = eval(hp["policy_kwargs"], {"__builtins__": {}}, {"dict": dict, "nn": nn})
    for key in ("learning_rate", "clip_range"):
        v = hp.get(key)
        if isinstance(v, str) and v.startswith("lin_"):
            hp[key] = _linear(float(v[4:]))
    noise_type = hp.pop("noise_type", None)
    noise_std = hp.pop("noise_std", 0.1)
    return Setup(hp, n_timesteps, n_envs, norm, noise_type, noise_std)


def make_vec(env_id: str, n_envs: int, env_kwargs: dict[str, Any], seed: int, monitor_path: str | Path | None = None,
             residual: str | None = None, residual_scale: float = 1.0, append_monitor: bool = False) -> VecEnv:
    """An SB3 VecEnv of ``n_envs`` envs seeded ``seed + i``, monitored, optionally a residual on a controller.

    ``append_monitor`` continues an existing ``monitor_path`` (a resumed run) instead of starting it anew.
    """
    from stable_baselines3.common.monitor import ResultsWriter
    from stable_baselines3.common.vec_env import VecMonitor

    from balarm_env.integrations.sb3 import make_sb3_vec_env
    venv = make_sb3_vec_env(env_id, n_envs, env_kwargs)
    venv.seed(seed)
    keys = ("failure_code",) if monitor_path else ()   # monitor.csv: 0 none, else balarm_env.envs.FAILURES
    appending = append_monitor and monitor_path is not None and Path(monitor_path).exists()
    venv = VecMonitor(venv, filename=None if appending else (str(monitor_path) if monitor_path else None),
                      info_keywords=keys)
    if appending:
        venv.results_writer = ResultsWriter(str(monitor_path), header={"t_start": venv.t_start, "env_id": env_id},
                                            extra_keys=keys, override_existing=False)
    if residual:
        from .residual import ResidualVecEnv
        venv = ResidualVecEnv(venv, residual, env_id, residual_scale)
    return venv


def make_envs(setup: Setup, env_id: str, env_kwargs: dict[str, Any], train_seed: int, eval_episodes: int,
              monitor_path: str | Path | None = None, residual: str | None = None, residual_scale: float = 1.0,
              append_monitor: bool = False) -> tuple[VecEnv, VecEnv]:
    """(training env, evaluation env): the same env kwargs and residual prior for both; the evaluation env
    has one env per episode, seeded from EVAL_SEED0, and, when normalising, frozen observation statistics
    (it reads the training env's) and raw rewards."""
    from stable_baselines3.common.vec_env import VecNormalize
    venv = make_vec(env_id, setup.n_envs, env_kwargs, train_seed, monitor_path, residual, residual_scale,
                    append_monitor)
    eval_env = make_vec(env_id, eval_episodes, env_kwargs, EVAL_SEED0, None, residual, residual_scale)
    if setup.normalize is not None:
        venv = VecNormalize(venv, gamma=setup.gamma, **setup.normalize)
        eval_env = VecNormalize(eval_env, training=False, norm_reward=False,
                                **{k: v for k, v in setup.normalize.items() if k != "norm_reward"})
    return venv, eval_env


def make_model(algo: str, setup: Setup, venv: VecEnv, total_timesteps: int, seed: int, **kwargs: Any) -> BaseAlgorithm:
    """A new model of ``algo`` on ``venv``: action noise where the entry asks for it, and ``learning_starts``
    capped at half the budget so that short runs (smoke tests, sweep trials) still learn."""
    hp = dict(setup.algo_kwargs)
    if "learning_starts" in hp:
        hp["learning_starts"] = min(hp["learning_starts"], total_timesteps // 2)
    if setup.noise_type:
        from stable_baselines3.common.noise import NormalActionNoise
        shape = venv.action_space.shape
        assert shape is not None, "action noise needs a Box action space"
        n_act = shape[0]
        hp["action_noise"] = NormalActionNoise(np.zeros(n_act), setup.noise_std * np.ones(n_act))
    return algo_class(algo)(env=venv, seed=seed, device="cpu", verbose=0, **hp, **kwargs)

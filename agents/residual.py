"""Residual policies: the learned action is added to a classical controller's action.

A residual agent acts through ``a = clip(base(obs) + scale * a_learned, -1, 1)``, where ``base`` is one
of the ``baselines`` controllers. With ``base = "passive"`` (a PD hold of the compensating arm at its
start angle, valves closed) the prior only keeps the unstable arm from falling during early
exploration; everything else the agent does is learned. Training wraps the vectorised env in
:class:`ResidualVecEnv`; evaluation (:class:`agents.policy.SB3Policy`) applies the same sum, so the
learned part always sees and acts on exactly what it was trained on.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import numpy.typing as npt
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

if TYPE_CHECKING:
    from stable_baselines3.common.policies import BasePolicy
    from stable_baselines3.common.running_mean_std import RunningMeanStd
    from stable_baselines3.common.vec_env import VecNormalize


def combine(base_action: np.ndarray, residual: np.ndarray, scale: float) -> np.ndarray:
    return np.clip(base_action + scale * np.asarray(residual, dtype=np.float32), -1.0, 1.0).astype(np.float32)


class ResidualVecEnv(VecEnvWrapper):
    """SB3 VecEnv wrapper: the agent's actions are residuals on top of a baseline controller."""

    def __init__(self, venv: VecEnv, base: str, env_id: str | None = None, scale: float = 1.0) -> None:
        """``env_id`` names the env for the record only: the controller is built for ``venv``'s action space."""
        from baselines import make_controller
        super().__init__(venv)
        if not 0.0 < scale <= 2.0:
            raise ValueError(f"residual scale must lie in (0, 2], got {scale}")
        self.env_id = env_id
        self.controller = make_controller(base, venv.action_space)
        self.scale = float(scale)
        self._obs: VecEnvObs | None = None
        self._state: np.ndarray | None = None
        self._starts = np.ones(venv.num_envs, dtype=bool)

    def reset(self) -> VecEnvObs:
        self._obs = self.venv.reset()
        self._state = None
        self._starts[:] = True
        return self._obs

    def step_async(self, actions: np.ndarray) -> None:
        obs = cast(np.ndarray, self._obs)   # (set by reset: BalArm's observations are one Box, an array)
        base, self._state = self.controller.predict(obs, state=self._state, episode_start=self._starts)
        self._starts[:] = False
        self.venv.step_async(combine(base, actions, self.scale))

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        self._obs = obs
        self._starts = np.asarray(dones, dtype=bool).copy()
        return obs, rewards, dones, infos


# ---------------- the prior inside the saved model ----------------
#
# Training keeps SB3's own policy classes (the prior lives in ResidualVecEnv, so the replay buffer and the
# rollouts hold the learned residual). The models a run *saves for use* (model.zip, best/best_model.zip,
# the shipped agents) are re-saved with one of the classes below in the zip's ``policy_class``, and the
# prior's settings in its ``policy_kwargs``: ``SAC.load(...)`` then returns a policy whose ``predict``
# is base(obs) + scale * learned, so plain stable-baselines3 (``evaluate_policy``) scores what the harness
# scores. The network's weights are untouched.

class ResidualPolicyMixin:
    """``predict`` = clip(prior(raw obs) + scale * the learned action, -1, 1).

    ``prior``: ``{"controller": name in baselines.CONTROLLERS, "scale": float, "env_id": str, "obs_mean",
    "obs_var" (the VecNormalize statistics the network was trained on, or None), "epsilon", "clip_obs"}``.
    The network sees normalised observations (those of ``VecNormalize``, as in training); the controller
    acts on raw ones, which ``predict`` recovers from the normalised ones with the stored statistics (exact
    up to float32 rounding unless VecNormalize clipped an entry at ``clip_obs``). Such a policy serves
    evaluation only: training it (``learn``) raises, because the learned part must be trained through
    :class:`ResidualVecEnv` (``balarm train --residual``).
    """

    def __init__(self, *args: Any, prior: dict[str, Any] | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if not prior or "controller" not in prior:
            raise ValueError(f"{type(self).__name__} needs prior={{'controller': ..., 'scale': ..., 'env_id': ...}}")
        from baselines import make_controller
        self.prior = dict(prior)
        self.prior_controller = make_controller(prior["controller"], prior.get("env_id", "BalArm-v0"))
        self.prior_scale = float(prior.get("scale", 1.0))
        mean, var = prior.get("obs_mean"), prior.get("obs_var")
        self._mean = None if mean is None else np.asarray(mean, dtype=np.float64)
        eps = float(prior.get("epsilon", 1e-8))
        self._std = None if var is None else np.sqrt(np.asarray(var, dtype=np.float64) + eps)

    def raw_observation(self, observation: npt.ArrayLike) -> np.ndarray:
        """The raw observation behind a VecNormalize-normalised one (itself when there are no statistics)."""
        obs = np.asarray(observation, dtype=np.float64)
        if self._mean is None:
            return obs.astype(np.float32)
        return (obs * self._std + self._mean).astype(np.float32)  # type: ignore[operator]  # _std is set with _mean

    def predict(self, observation: np.ndarray, state: np.ndarray | None = None,
                episode_start: np.ndarray | None = None,
                deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        return self.predict_with_raw(observation, self.raw_observation(observation), state, episode_start,
                                     deterministic)

    def predict_with_raw(self, observation: np.ndarray, raw: np.ndarray, state: np.ndarray | None = None,
                         episode_start: np.ndarray | None = None,
                         deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """As ``predict``, with the raw observation given (the harness has it): no reconstruction."""
        learned, _ = super().predict(observation, None, episode_start, deterministic)  # type: ignore[misc]  # (a mixin)
        base, state = self.prior_controller.predict(raw, state=state, episode_start=episode_start)
        return combine(base, learned, self.prior_scale), state

    def set_training_mode(self, mode: bool) -> None:
        if mode:
            raise RuntimeError(f"this saved policy includes its prior ({self.prior['controller']!r}) and serves "
                               "evaluation only; continue training with `balarm train --resume RUN_DIR`, or "
                               "train a new residual agent with `balarm train --residual ...`")
        super().set_training_mode(mode)  # type: ignore[misc]  # (a mixin: the SB3 policy class after it has it)


def _residual_classes() -> dict[type[BasePolicy], type[ResidualPolicyMixin]]:
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.sac.policies import SACPolicy
    from stable_baselines3.td3.policies import TD3Policy
    classes: dict[type[BasePolicy], type[ResidualPolicyMixin]] = {
        ActorCriticPolicy: ResidualActorCriticPolicy, SACPolicy: ResidualSACPolicy, TD3Policy: ResidualTD3Policy}
    if ResidualTQCPolicy is not None:
        from sb3_contrib.tqc.policies import TQCPolicy
        classes[TQCPolicy] = ResidualTQCPolicy
    return classes


from stable_baselines3.common.policies import ActorCriticPolicy as _ACP  # noqa: E402
from stable_baselines3.sac.policies import SACPolicy as _SACP  # noqa: E402
from stable_baselines3.td3.policies import TD3Policy as _TD3P  # noqa: E402

# (each ignore[misc] below: the mixin's ``predict`` passes the prior controller's state, an array, in the place
# where SB3's BasePolicy.predict declares a tuple of recurrent states; SB3 hands it back untouched)


class ResidualActorCriticPolicy(ResidualPolicyMixin, _ACP):  # type: ignore[misc]
    """PPO's MlpPolicy with its prior (see :class:`ResidualPolicyMixin`)."""


class ResidualSACPolicy(ResidualPolicyMixin, _SACP):  # type: ignore[misc]
    """SAC's MlpPolicy with its prior (see :class:`ResidualPolicyMixin`)."""


class ResidualTD3Policy(ResidualPolicyMixin, _TD3P):  # type: ignore[misc]
    """TD3's MlpPolicy with its prior (see :class:`ResidualPolicyMixin`)."""


try:
    from sb3_contrib.tqc.policies import TQCPolicy as _TQCP

    class ResidualTQCPolicy(ResidualPolicyMixin, _TQCP):  # type: ignore[misc]  # (as above)
        """TQC's MlpPolicy with its prior (see :class:`ResidualPolicyMixin`)."""
except ImportError:   # sb3-contrib is optional
    ResidualTQCPolicy = None  # type: ignore[misc, assignment]  # (no TQC variant without sb3-contrib)


def prior_settings(controller: str, scale: float, env_id: str,
                   vecnormalize: VecNormalize | str | Path | None = None) -> dict[str, Any]:
    """The ``prior`` keyword of the classes above; ``vecnormalize``: a VecNormalize, or the path of its pickle."""
    prior = {"controller": controller, "scale": float(scale), "env_id": env_id, "obs_mean": None, "obs_var": None,
             "epsilon": 1e-8, "clip_obs": 10.0}
    if vecnormalize is not None:
        vn: VecNormalize
        if isinstance(vecnormalize, (str, Path)):
            import pickle
            with open(vecnormalize, "rb") as fh:
                vn = pickle.load(fh)
        else:
            vn = vecnormalize
        if vn.norm_obs:
            rms = cast("RunningMeanStd", vn.obs_rms)   # (a Box observation space: one RunningMeanStd, no dict)
            prior.update(obs_mean=[float(x) for x in rms.mean], obs_var=[float(x) for x in rms.var],
                         epsilon=float(vn.epsilon), clip_obs=float(vn.clip_obs))
    return prior


def embed_prior(model_zip: str | Path, prior: dict[str, Any], out_zip: str | Path | None = None) -> None:
    """Re-save ``model_zip`` (to ``out_zip``, default in place) with its policy class swapped for the
    residual one carrying ``prior``; the weights and every other entry stay as they are."""
    from stable_baselines3.common.save_util import load_from_zip_file, save_to_zip_file
    data, params, variables = load_from_zip_file(model_zip, device="cpu")
    data = cast("dict[str, Any]", data)   # (None only for a zip without SB3's "data" entry)
    cls = data["policy_class"]
    base = next((c for c in cls.__mro__ if c in _residual_classes()), None)
    if base is None:
        raise ValueError(f"{model_zip}: no residual version of its policy class {cls.__name__}")
    data["policy_class"] = _residual_classes()[base]
    data["policy_kwargs"] = {**data.get("policy_kwargs", {}), "prior": prior}
    save_to_zip_file(out_zip or model_zip, data=data, params=params, pytorch_variables=variables)

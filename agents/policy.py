"""Load a saved stable-baselines3 agent as a policy for the evaluation harness.

A saved agent is a run directory of ``balarm train`` (``model.zip`` or ``best/best_model.zip``,
``config.yml`` and, when it was trained with normalised observations, ``vecnormalize.pkl``), a run
directory of rl-zoo3 (``<env-id>.zip``, statistics in ``<env-id>/vecnormalize.pkl``), or the path of any
stable-baselines3 ``.zip`` (the algorithm read from the zip itself unless given; ``vecnormalize.pkl``
beside it if there is one). A residual agent's prior travels inside its zip (``agents.residual``).
A shipped agent is found by its name, ``<env-id>/<name>`` (``agents.ship.shipped_agent``); its
statistics are read from ``vecnormalize.npz``, which runs no code, where one is beside the model.

``model.zip`` and ``vecnormalize.pkl`` are pickles: loading one can run any code its author put in it.
:func:`check_pickles` decides on every load of one (docs/security.md, "Loading model files"): a shipped agent,
and a file in the command's own run directory that only this user can write, load without a word; anything
else is refused (:class:`UntrustedFileError`, naming ``--trust``) where the caller says ``trust=False`` (a
command without ``--trust``), and loads after one warning line per file and process otherwise (``--trust``, or
``trust=None``: a Python caller of :func:`load_policy`, as before).
"""
from __future__ import annotations

import os
import pickle
import sys
import zipfile
from collections.abc import Sequence
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.running_mean_std import RunningMeanStd

    from baselines.controllers import Controller

    from .residual import ResidualPolicyMixin
__all__ = ["MlpActor", "SB3Policy", "load_policy", "load_any", "resolve_policy", "check_pickles", "UntrustedFileError",
           "TRUST_HELP", "PICKLE_WARNING"]

PICKLE_WARNING = ("balarm: warning: loading {path} ({names}): pickles can run any code their author put in them, "
                  "and this is neither a shipped agent nor this command's own run; load only files you trust")
TRUST_HELP = ("load model files (model.zip, vecnormalize.pkl, checkpoints: pickles, which can run any code their "
              "author put in them) from outside the shipped agents and this command's own run directory, after one "
              "warning line; without it they are refused. Only for files you trust")


# ---------------- pickles: which load without a word, which after one warning line, which are refused ----------------

class UntrustedFileError(ValueError):
    """A pickle from outside the shipped agents and the command's own run directories, without ``--trust``."""


_warned: set[Path] = set()     # what this process has warned about already (one line each)


@cache
def _private_group(gid: int) -> bool:
    """True for this user's own group (its name is the user's and it has no other member: the user private
    group of a ``umask 002`` system), where group write permission lets no one else write."""
    import grp
    import pwd
    try:
        me = pwd.getpwuid(os.getuid()).pw_name
        g = grp.getgrgid(gid)
    except KeyError:
        return False
    return g.gr_name == me and set(g.gr_mem) <= {me}


def _only_mine(path: Path, top: Path) -> bool:
    """True if ``path`` and each directory from it up to ``top`` belong to this user and no one else can write
    them (no write permission for others, and for the group only where it is this user's private group)."""
    uid = os.getuid()
    p = path
    while True:
        try:
            st = p.stat()
        except OSError:
            return False
        if st.st_uid != uid or st.st_mode & 0o002 or (st.st_mode & 0o020 and not _private_group(st.st_gid)):
            return False
        if p == top or p == p.parent:
            return p == top
        p = p.parent


def _own(path: Path, own: Sequence[Path]) -> bool:
    """True for a file in one of the command's own run directories ``own`` that only this user can write."""
    try:
        real = path.resolve()
        return any(real.is_relative_to(d.resolve()) and _only_mine(real, d.resolve()) for d in own)
    except OSError:
        return False


def check_pickles(paths: Sequence[Path], trust: bool | None = None, own: Sequence[Path] = (),
                  shown: Path | None = None) -> None:
    """Decide whether the pickles ``paths`` (SB3 ``model.zip``, ``vecnormalize.pkl``, a replay buffer, a
    checkpoint) may be loaded; those that do not exist are left out.

    * Without a word: a file of the shipped agents (``agents/trained``), or a file inside one of ``own``, the
      command's own run directories (its ``--out``, the run it resumes), where the file and the directories
      down to it belong to this user and no one else can write them.
    * Otherwise, ``trust`` False (a command without ``--trust``): :class:`UntrustedFileError`, one line that
      says why and names ``--trust``.
    * ``trust`` True (``--trust``) or None (a Python caller): loaded after one warning line on stderr, naming
      ``shown`` (default the first such file), once per process for each ``shown``.
    """
    doubtful = [p for p in paths if p.exists() and not _packaged(p) and not _own(p, own)]
    if not doubtful:
        return
    where = shown or doubtful[0]
    names = ", ".join(dict.fromkeys(p.name for p in doubtful))
    if trust is False:
        raise UntrustedFileError(
            f"refusing to load {where} ({names}): pickles can run any code their author put in them, and this is "
            "neither a shipped agent nor this command's own run directory (one that only you can write); pass "
            "--trust to load it anyway, if you trust its source")
    key = where.absolute()
    if key not in _warned:
        _warned.add(key)
        print(PICKLE_WARNING.format(path=where, names=names), file=sys.stderr, flush=True)


def observation_kwargs_of(model: BaseAlgorithm) -> dict[str, Any]:
    """The env keywords a model's observation needs: ``observe_action=True`` for the 26-entry one,
    ``observe_commands=k`` for 26 + 2k entries, and ``observe_ground=True`` for 13 more (an odd width)."""
    from balarm_env.envs.observation import observation_keywords
    shape = getattr(model.observation_space, "shape", None)
    return observation_keywords(shape[0]) if shape is not None and len(shape) == 1 else {}


class MlpActor:
    """The deterministic action of a stable-baselines3 ``ActorCriticPolicy`` with an MLP (PPO, A2C) in
    numpy: the same layers, the same float32 weights and the same clipping to the action space as
    ``model.predict(obs, deterministic=True)``, without torch's per-call overhead (about 10 µs per action
    instead of about 100–200 µs). :meth:`of` gives None for any other policy (those use ``model.predict``).
    """

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray, str | None]], low: np.ndarray,
                 high: np.ndarray) -> None:
        self.layers = layers          # [(W (out, in), b (out,), activation name or None), ...]
        self.low, self.high = low, high

    @classmethod
    def of(cls, model: BaseAlgorithm) -> MlpActor | None:
        import torch.nn as nn
        from gymnasium import spaces
        from stable_baselines3.common.distributions import DiagGaussianDistribution
        from stable_baselines3.common.policies import ActorCriticPolicy
        from stable_baselines3.common.torch_layers import FlattenExtractor
        pol = model.policy
        if type(pol) is not ActorCriticPolicy or not isinstance(pol.action_space, spaces.Box) \
                or not isinstance(pol.observation_space, spaces.Box) or len(pol.observation_space.shape) != 1 \
                or pol.squash_output or not isinstance(pol.action_dist, DiagGaussianDistribution) \
                or not isinstance(pol.pi_features_extractor, FlattenExtractor):
            return None
        acts = {nn.Tanh: "tanh", nn.ReLU: "relu"}
        layers: list[list[Any]] = []   # [weight, bias, activation name or None]
        for m in [*list(pol.mlp_extractor.policy_net), pol.action_net]:
            if isinstance(m, nn.Linear):
                layers.append([m.weight.detach().numpy().copy(), m.bias.detach().numpy().copy(), None])
            elif type(m) in acts and layers and layers[-1][2] is None:
                layers[-1][2] = acts[type(m)]
            else:
                return None
        if layers[-1][2] is not None:
            return None
        return cls([tuple(x) for x in layers], pol.action_space.low.astype(np.float32),
                   pol.action_space.high.astype(np.float32))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Actions for observations (already normalised): (obs_dim,) -> (act_dim,), (n, obs_dim) -> (n, act_dim)."""
        x = np.asarray(obs, dtype=np.float32)
        for W, b, act in self.layers:
            x = x @ W.T + b
            if act == "tanh":
                x = np.tanh(x)
            elif act == "relu":
                x = np.maximum(x, 0.0)
        return np.clip(x, self.low, self.high)


class SB3Policy:
    """predict() of a saved model, with its VecNormalize observation statistics applied (plain MLP
    actor-critic policies through :class:`MlpActor`, the rest through ``model.predict``)."""

    def __init__(self, model: BaseAlgorithm, obs_rms: RunningMeanStd | _Stats | None = None, clip_obs: float = 10.0,
                 epsilon: float = 1e-8, name: str = "sb3", residual: str | None = None, residual_scale: float = 1.0,
                 env_id: str = "BalArm-v1"):
        from .residual import ResidualPolicyMixin
        self.model = model
        self.embedded = isinstance(model.policy, ResidualPolicyMixin)
        if isinstance(model.policy, ResidualPolicyMixin):   # the model's own prior wins; a config naming another errs
            prior = model.policy.prior
            if residual and (residual, float(residual_scale)) != (prior["controller"], float(prior["scale"])):
                raise ValueError(f"{name}: the config names the residual prior {residual!r} x {residual_scale}, "
                                 f"the model carries {prior['controller']!r} x {prior['scale']}")
            residual, residual_scale = prior["controller"], float(prior["scale"])
        self.residual = residual
        self.residual_scale = residual_scale
        self.base = None
        if residual and not self.embedded:
            from baselines import make_controller
            self.base = make_controller(residual, env_id)
        self.actor = None if (self.embedded or self.base is not None) else MlpActor.of(model)
        self.observation_kwargs = observation_kwargs_of(model)   # the harness makes its env with these
        self.obs_rms = obs_rms
        self.clip_obs = clip_obs
        self.epsilon = epsilon
        self.name = name

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        if self.obs_rms is None:
            return obs
        return np.clip((obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.epsilon),
                       -self.clip_obs, self.clip_obs).astype(np.float32)

    def predict(self, observation: npt.ArrayLike, state: np.ndarray | None = None,
                episode_start: np.ndarray | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """The agent's action; ``state`` carries the residual base controller's memory (None otherwise)."""
        obs = np.asarray(observation, dtype=np.float32)
        if self.embedded:   # the prior travels in the model: give it the raw observation we have
            policy = cast("ResidualPolicyMixin", self.model.policy)
            return policy.predict_with_raw(self.normalize(obs), obs, state, episode_start, deterministic)
        if self.actor is not None and deterministic:
            return self.actor(self.normalize(obs)), None
        action, _ = self.model.predict(self.normalize(obs), deterministic=deterministic)
        if self.base is None:
            return action, None
        from .residual import combine
        base, state = self.base.predict(obs, state=state, episode_start=episode_start)
        return combine(base, action, self.residual_scale), state


def _vecnormalize_beside(model: Path, cfg: Path | None) -> Path | None:
    """VecNormalize statistics for a model: beside it, beside its config, or where rl-zoo3 puts them
    (``<run>/<env-id>/vecnormalize.pkl`` beside ``<run>/<env-id>.zip``); at each place a
    ``vecnormalize.npz`` (no pickle: ``agents.ship.write_normalization``) before a ``vecnormalize.pkl``."""
    dirs = [model.parent, model.parent / model.stem] + ([cfg.parent] if cfg is not None else [])
    cands = [d / f for d in dirs for f in ("vecnormalize.npz", "vecnormalize.pkl")]
    return next((c for c in cands if c.exists()), None)


def _packaged(path: Path) -> bool:
    """True for a file of the agents shipped with this package (``agents/trained``)."""
    from .ship import PACKAGED
    try:
        return path.resolve().is_relative_to(PACKAGED.resolve())
    except OSError:
        return False


def _find(path: Path) -> tuple[Path, Path | None, Path | None]:
    """(model zip, config.yml of ``balarm train`` or None, vecnormalize.pkl or None) for a run directory of
    ``balarm train`` or rl-zoo3, or a model file (any stable-baselines3 ``.zip``)."""
    if path.is_dir():
        zoo = sorted(p for p in path.glob("*.zip") if (path / p.stem).is_dir())   # rl-zoo3: <env-id>.zip + <env-id>/
        for cand in (path / "model.zip", path / "best" / "best_model.zip", *zoo, path / "best_model.zip"):
            if cand.exists():
                return _find(cand)
        raise FileNotFoundError(f"no model in {path}: expected model.zip or best/best_model.zip (balarm train), "
                                "<env-id>.zip (rl-zoo3) or best_model.zip")
    if not path.exists():
        raise FileNotFoundError(f"model file {path} does not exist")
    cfg = next((d / "config.yml" for d in (path.parent, path.parent.parent) if _is_train_config(d / "config.yml")),
               None)
    return path, cfg, _vecnormalize_beside(path, cfg)


def _is_train_config(path: Path) -> bool:
    """True for a ``config.yml`` written by ``balarm train`` (rl-zoo3's has Python tags and other keys)."""
    if not path.exists():
        return False
    import yaml
    try:
        cfg = yaml.safe_load(path.read_text())
    except yaml.YAMLError:
        return False
    return isinstance(cfg, dict) and "algo" in cfg and "env_id" in cfg


def algo_of_zip(path: Path) -> str:
    """The algorithm of a stable-baselines3 ``.zip``, from its own data: its policy class (and, for an
    actor-critic policy, PPO's ``clip_range``). ValueError when it cannot tell (give ``--algo``)."""
    import base64
    import json

    import cloudpickle

    from .experiment import ALGOS
    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
        cls = cloudpickle.loads(base64.b64decode(data["policy_class"][":serialized:"]))
    except Exception as e:
        raise ValueError(f"cannot read the policy class of {path} ({type(e).__name__}: {e}); give --algo") from None
    for c in cls.__mro__:
        parts = c.__module__.split(".")
        if parts[0] in ("stable_baselines3", "sb3_contrib") and len(parts) > 1 and parts[1] in ALGOS:
            return parts[1]
        if c.__module__ == "stable_baselines3.common.policies" and c.__name__ == "ActorCriticPolicy":
            if "clip_range" in data:
                return "ppo"
            break
    raise ValueError(f"cannot tell the algorithm of {path} from its policy class {cls.__name__}; give --algo "
                     f"(one of {', '.join(ALGOS)})")


def load_policy(path: str | Path, env_id: str | None = None, algo: str | None = None, *, trust: bool | None = None,
                own: Sequence[Path] = ()) -> SB3Policy:
    """A :class:`SB3Policy` from a saved agent: a run directory of ``balarm train`` or rl-zoo3, or any
    stable-baselines3 ``.zip`` (the algorithm from ``algo``, the run's config or the zip's own data; the
    VecNormalize statistics from beside it). Errors name the problem and the file. ``trust`` and ``own``:
    :func:`check_pickles` (before anything of the model is unpickled)."""
    import gymnasium as gym
    import yaml

    import balarm_env
    from agents.experiment import algo_class

    model_path, cfg_path, vn_path = _find(Path(path))
    pickles = [model_path] + ([vn_path] if vn_path is not None and vn_path.suffix == ".pkl" else [])
    check_pickles(pickles, trust, own, shown=model_path.parent if Path(path).is_dir() else model_path)
    cfg: dict = {}
    if cfg_path is not None:
        try:
            cfg = yaml.safe_load(cfg_path.read_text())
        except yaml.YAMLError as e:
            raise ValueError(f"{cfg_path} is not a valid training config: {e}") from None
    if not zipfile.is_zipfile(model_path):
        raise ValueError(f"{model_path} is not a stable-baselines3 model (not a zip archive; corrupt or truncated?)")
    algo = algo or cfg.get("algo") or algo_of_zip(model_path)
    # rl-zoo3 names its model after the env: logs/sac/BalArm-v0_1/BalArm-v0.zip
    trained_on = cfg.get("env_id") or (model_path.stem if model_path.stem in balarm_env.ENV_IDS else None)
    cls = algo_class(algo)
    try:
        model = cls.load(model_path, device="cpu")
    except Exception as e:  # SB3 raises many types for a broken archive
        raise ValueError(f"cannot load {model_path} as a {algo.upper()} model: {type(e).__name__}: {e}") from None
    target = env_id or trained_on or "BalArm-v1"
    if target in balarm_env.ENV_IDS:
        env = gym.make(target, **observation_kwargs_of(model))
        if model.observation_space.shape != env.observation_space.shape or \
                model.action_space.shape != env.action_space.shape:
            raise ValueError(f"{model_path} was trained on {trained_on or 'another env'} (obs "
                             f"{model.observation_space.shape}, actions {model.action_space.shape}) and does not "
                             f"fit {target} (obs {env.observation_space.shape}, actions {env.action_space.shape})")
        env.close()
    obs_rms, clip, eps = None, 10.0, 1e-8
    if vn_path is not None and vn_path.suffix == ".npz":   # plain arrays: read without unpickling anything
        from .ship import load_normalization
        try:
            s = load_normalization(vn_path)
        except (OSError, ValueError, KeyError) as e:
            raise ValueError(f"cannot read the normalisation statistics {vn_path}: {type(e).__name__}: {e}") from None
        obs_rms = _Stats(s["obs_mean"], s["obs_var"], s["obs_count"]) if s["norm_obs"] else None
        clip, eps = float(s["clip_obs"]), float(s["epsilon"])
    elif vn_path is not None:
        try:
            with open(vn_path, "rb") as fh:
                vn = pickle.load(fh)
            obs_rms, clip, eps = (vn.obs_rms if vn.norm_obs else None), vn.clip_obs, float(vn.epsilon)
        except Exception as e:
            raise ValueError(f"cannot read the normalisation statistics {vn_path}: {type(e).__name__}: {e}") from None
    elif cfg.get("normalize"):
        raise FileNotFoundError(f"{cfg_path} says the agent was trained with VecNormalize, but no "
                                f"vecnormalize.pkl is beside {model_path}")
    return SB3Policy(model, obs_rms, clip, eps, name=f"{algo}:{model_path}", residual=cfg.get("residual"),
                     residual_scale=float(cfg.get("residual_scale", 1.0)), env_id=target)


class _Stats:
    """Observation statistics read from a ``vecnormalize.npz`` (the attributes of SB3's RunningMeanStd)."""

    def __init__(self, mean: np.ndarray, var: np.ndarray, count: float) -> None:
        self.mean, self.var, self.count = mean, var, float(count)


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

    def predict(self, observation: npt.ArrayLike, state: np.ndarray | None = None,
                episode_start: np.ndarray | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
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


def load_any(path: str | Path, env_id: str | None = None, algo: str | None = None, *,
             trust: bool | None = None, own: Sequence[Path] = ()) -> SB3Policy | RLlibPolicy:
    """A saved stable-baselines3 agent or an RLlib checkpoint (``rllib_checkpoint.json``; its module state is
    pickled too) as a policy; ``trust`` and ``own``: :func:`check_pickles`."""
    path = Path(path)
    if path.is_dir() and (path / "rllib_checkpoint.json").exists():
        check_pickles(sorted(path.rglob("*.pkl")) or [path / "rllib_checkpoint.json"], trust, own, shown=path)
        return RLlibPolicy(path)
    return load_policy(path, env_id, algo, trust=trust, own=own)


def shipped_summary() -> str:
    """The shipped agents by name with their benchmark score, for one line: ``BalArm-v0/dagger_mpc (0.56×
    pi-hydraulic's RMS pitch), ...``."""
    from .ship import shipped_agents
    parts = []
    for a in shipped_agents():
        r = a.scores.get("rms_pitch_vs_pi_hydraulic")
        parts.append(f"{a.name}" + (f" ({r:.2f}× pi-hydraulic's RMS pitch)" if r is not None else ""))
    return ", ".join(parts) or "none"


def resolve_policy(name_or_path: str, env_id: str, gains: dict[str, Any] | None = None,
                   algo: str | None = None, *, trust: bool | None = None,
                   own: Sequence[Path] = ()) -> Controller | SB3Policy | RLlibPolicy:
    """A controller of ``baselines`` by name (its tuned gains overridden by ``gains``), a saved
    stable-baselines3 agent or RLlib checkpoint by path, or a shipped agent by name (``BalArm-v0/dagger_mpc``,
    or ``dagger_mpc`` where only one env has it; ``gains`` must then be empty). An existing path wins
    over a shipped agent's name. ``trust`` and ``own``: for a path, :func:`check_pickles` (a command passes its
    ``--trust``, and its own run directories: ``balarm curves`` its runs' snapshots)."""
    from baselines import CONTROLLERS, make_controller

    from .ship import shipped_agent

    if name_or_path in CONTROLLERS:
        return make_controller(name_or_path, env_id, **(gains or {}))
    if gains:
        raise ValueError(f"gains {sorted(gains)} apply only to a controller ({sorted(CONTROLLERS)}), "
                         f"not to {name_or_path!r}")
    path = Path(name_or_path)
    if path.exists():
        return load_any(path, env_id, algo, trust=trust, own=own)
    try:
        agent = shipped_agent(name_or_path)
    except KeyError as e:
        if "ambiguous" in str(e.args[0]):
            raise ValueError(f"policy {e.args[0]}") from None
    else:
        return load_policy(agent.path, env_id, algo)
    raise ValueError(f"unknown policy {name_or_path!r}: not a controller ({', '.join(sorted(CONTROLLERS))}), not a "
                     f"shipped agent ({shipped_summary()}; `balarm agents` lists them) and no such file or "
                     "directory (or give the path of a saved stable-baselines3 model)")

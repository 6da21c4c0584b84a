"""The shipped agents: find them by name (:func:`shipped_agent`), and copy a finished run's agent into
``agents/trained/<env-id>/<name>/`` (at most 5 MB).

    python -m agents.ship runs/sac_balarm [--name sac] [--final]

Ships EvalCallback's best model (chosen on the evaluation seeds) unless ``--final``, with its
VecNormalize statistics (``vecnormalize.pkl`` for SB3's ``VecNormalize.load``, and the same numbers in
``vecnormalize.npz``, which loads without running code), the run's config, learning curve, timing and the
exact command lines. A residual agent's prior is embedded in the shipped ``model.zip``
(``agents.residual.embed_prior``):

    python -m agents.ship --embed-prior agents/trained/<env-id>/<name>   # a residual agent shipped before
    python -m agents.ship --write-npz agents/trained/<env-id>/<name>     # vecnormalize.npz from its .pkl

A shipped agent is named ``<env-id>/<name>`` (``BalArm-v0/dagger_mpc``), or ``<name>`` alone where only
one env has it; the names work wherever the package is installed (``balarm evaluate --policy NAME``,
``balarm agents``, :func:`shipped_agent`).
"""
from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, cast

import numpy as np

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.running_mean_std import RunningMeanStd
    from stable_baselines3.common.vec_env import VecEnv, VecNormalize

__all__ = ["ShippedAgent", "shipped_agent", "shipped_agents", "load_normalization", "write_normalization",
           "ship"]

LIMIT = 5 * 1024 * 1024
TRAINED = Path(__file__).with_name("trained")
PACKAGED = TRAINED   # the agents that come with the package: loading them prints no warning (agents.policy)
SCORES = "scores.json"   # the benchmark's numbers of a shipped agent (written by python -m agents.benchmark)


def _yaml() -> ModuleType:
    import yaml
    return yaml


@dataclass(frozen=True)
class ShippedAgent:
    """A shipped agent: its name (``<env-id>/<name>``), env id and directory, wherever the package is."""
    name: str
    env_id: str
    path: Path

    @property
    def files(self) -> dict[str, Path]:
        """Its files by name: ``model.zip``, ``vecnormalize.npz`` / ``.pkl``, ``config.yml``, ``scores.json`` ..."""
        return {p.name: p for p in sorted(self.path.iterdir()) if p.is_file()}

    @property
    def model(self) -> Path:
        return self.path / "model.zip"

    @property
    def config(self) -> dict[str, Any]:
        """Its ``config.yml`` (needs pyyaml, in the [train] extra)."""
        return _yaml().safe_load((self.path / "config.yml").read_text()) or {}

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """The env keywords it was trained with (``gym.make(agent.env_id, **agent.env_kwargs)``)."""
        return dict(self.config.get("env_kwargs") or {})

    @property
    def scores(self) -> dict[str, Any]:
        """The benchmark's numbers (``scores.json``), or {} if none were recorded."""
        f = self.path / SCORES
        return json.loads(f.read_text()) if f.exists() else {}

    def load(self) -> tuple[BaseAlgorithm, dict[str, Any]]:
        """(the stable-baselines3 model, its env keywords): ``model.predict`` wants observations normalised
        by :meth:`vecnormalize` (or by ``agents.policy.load_policy(agent.path)``, which does both)."""
        from .experiment import algo_class
        algo = self.config.get("algo", "ppo")
        return algo_class(algo).load(self.model, device="cpu"), self.env_kwargs

    def vecnormalize(self, venv: VecEnv) -> VecNormalize:
        """``venv`` wrapped in SB3's ``VecNormalize`` with this agent's frozen statistics, read from
        ``vecnormalize.npz`` (no pickle: nothing in the file runs code), not training, raw rewards."""
        return vecnormalize_from(self.path / "vecnormalize.npz", venv)


def shipped_agents(root: Path | None = None) -> list[ShippedAgent]:
    """Every shipped agent, by env id then name."""
    root = TRAINED if root is None else root
    if not root.is_dir():
        return []
    return [ShippedAgent(f"{d.parent.name}/{d.name}", d.parent.name, d)
            for d in sorted(root.glob("*/*")) if (d / "model.zip").exists()]


def shipped_agent(name: str) -> ShippedAgent:
    """The shipped agent ``<env-id>/<name>``, or ``<name>`` alone if only one env has one of that name.
    KeyError (its message lists the names) for anything else."""
    agents = shipped_agents()
    hits = [a for a in agents if a.name == name.strip("/")] or [a for a in agents if a.path.name == name]
    if len(hits) == 1:
        return hits[0]
    names = ", ".join(a.name for a in agents) or "none"
    if hits:
        raise KeyError(f"{name!r} is ambiguous: give one of {', '.join(a.name for a in hits)}")
    raise KeyError(f"no shipped agent {name!r} (shipped: {names})")


# ---------------- VecNormalize statistics without pickles ----------------

_NPZ_FIELDS = ("obs_mean", "obs_var", "obs_count", "ret_mean", "ret_var", "ret_count", "clip_obs", "clip_reward",
               "gamma", "epsilon", "norm_obs", "norm_reward")


def write_normalization(vn: VecNormalize, path: Path) -> Path:
    """The numbers of a ``VecNormalize`` (its statistics and settings) as a plain ``.npz`` (no objects)."""
    if getattr(vn, "norm_obs_keys", None):
        raise ValueError("dict observations (norm_obs_keys) have no .npz form here")
    obs_rms = cast("RunningMeanStd", vn.obs_rms)   # (no norm_obs_keys: one RunningMeanStd, not a dict of them)
    arrays = {"obs_mean": np.asarray(obs_rms.mean, np.float64), "obs_var": np.asarray(obs_rms.var, np.float64),
              "obs_count": np.float64(obs_rms.count), "ret_mean": np.asarray(vn.ret_rms.mean, np.float64),
              "ret_var": np.asarray(vn.ret_rms.var, np.float64), "ret_count": np.float64(vn.ret_rms.count),
              "clip_obs": np.float64(vn.clip_obs), "clip_reward": np.float64(vn.clip_reward),
              "gamma": np.float64(vn.gamma), "epsilon": np.float64(vn.epsilon),
              "norm_obs": np.bool_(vn.norm_obs), "norm_reward": np.bool_(vn.norm_reward)}
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]  # (mypy matches **arrays against allow_pickle too)
    return path


def load_normalization(path: Path) -> dict[str, Any]:
    """The numbers :func:`write_normalization` wrote, read with ``allow_pickle=False`` (runs no code)."""
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in _NPZ_FIELDS if k not in z.files]
        if missing:
            raise ValueError(f"{path} lacks {', '.join(missing)}")
        return {k: (z[k].copy() if z[k].ndim else z[k][()]) for k in _NPZ_FIELDS}


def vecnormalize_from(path: Path, venv: VecEnv) -> VecNormalize:
    """SB3's ``VecNormalize`` on ``venv`` with the frozen statistics of an ``.npz`` (not training)."""
    from stable_baselines3.common.vec_env import VecNormalize
    s = load_normalization(path)
    vn = VecNormalize(venv, training=False, norm_obs=bool(s["norm_obs"]), norm_reward=False,
                      clip_obs=float(s["clip_obs"]), clip_reward=float(s["clip_reward"]), gamma=float(s["gamma"]),
                      epsilon=float(s["epsilon"]))
    obs_rms = cast("RunningMeanStd", vn.obs_rms)   # (SB3's type allows dict observations; these are arrays)
    if obs_rms.mean.shape != s["obs_mean"].shape:
        raise ValueError(f"{path}: statistics of {s['obs_mean'].shape} observations, the env gives "
                         f"{obs_rms.mean.shape}")
    obs_rms.mean, obs_rms.var, obs_rms.count = s["obs_mean"], s["obs_var"], float(s["obs_count"])
    vn.ret_rms.mean, vn.ret_rms.var, vn.ret_rms.count = s["ret_mean"], s["ret_var"], float(s["ret_count"])
    return vn


def write_npz_beside(dest: Path) -> Path | None:
    """``dest/vecnormalize.npz`` from ``dest/vecnormalize.pkl`` (a file this project wrote: unpickled)."""
    import pickle
    pkl = dest / "vecnormalize.pkl"
    if not pkl.exists():
        return None
    with open(pkl, "rb") as fh:
        vn = pickle.load(fh)
    return write_normalization(vn, dest / "vecnormalize.npz")


def ship(run: Path, name: str | None = None, final: bool = False) -> Path:
    yaml = _yaml()
    cfg = yaml.safe_load((run / "config.yml").read_text())
    dest = TRAINED / cfg["env_id"] / (name or cfg["algo"])
    dest.mkdir(parents=True, exist_ok=True)
    src_model = run / "model.zip" if final else run / "best" / "best_model.zip"
    src_vn = run / "vecnormalize.pkl" if final else run / "best" / "vecnormalize.pkl"
    shutil.copy(src_model, dest / "model.zip")
    if src_vn.exists():
        shutil.copy(src_vn, dest / "vecnormalize.pkl")
        write_npz_beside(dest)
    for f in ("config.yml", "learning_curve.png", "command.txt", "timing.json"):
        if (run / f).exists():
            shutil.copy(run / f, dest / f)
    if not final:
        _record_best_round(run, dest)
    embed_shipped_prior(dest)
    size = sum(p.stat().st_size for p in dest.iterdir())
    if size > LIMIT:
        raise ValueError(f"{dest} is {size / 2**20:.1f} MB, over the 5 MB limit")
    return dest


def _record_best_round(run: Path, dest: Path) -> None:
    """A distill run's best/ model is one round's (progress.json flags it): the shipped config.yml says which
    round and how many teacher labels that model was fitted on."""
    from .imitation.rundir import read_progress
    best = [ln for ln in read_progress(run / "progress.json") if ln.get("best")]
    if not best:
        return
    yaml = _yaml()
    cfg = yaml.safe_load((dest / "config.yml").read_text())
    cfg.setdefault("distill", {}).update(shipped_round=int(best[-1]["round"]), shipped_labels=int(best[-1]["labels"]),
                                         shipped_eval=best[-1].get("eval"))
    (dest / "config.yml").write_text(yaml.safe_dump(cfg, sort_keys=False))


def embed_shipped_prior(dest: Path) -> bool:
    """Embed a shipped residual agent's prior (its config.yml's ``residual``) in its ``model.zip``, so that
    plain ``SAC.load``/``PPO.load`` returns base + residual; the weights are not touched. False if not residual."""
    from .residual import embed_prior, prior_settings
    cfg = _yaml().safe_load((dest / "config.yml").read_text())
    if not cfg.get("residual"):
        return False
    vn = dest / "vecnormalize.pkl"
    embed_prior(dest / "model.zip", prior_settings(cfg["residual"], cfg.get("residual_scale", 1.0), cfg["env_id"],
                                                   vn if vn.exists() else None))
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="balarm ship", description=__doc__)
    ap.add_argument("--embed-prior", action="store_true",
                    help="RUN is a shipped agent's directory: only embed its residual prior in its model.zip")
    ap.add_argument("--write-npz", action="store_true",
                    help="RUN is a shipped agent's directory: only write its vecnormalize.npz from its .pkl")
    ap.add_argument("run")
    ap.add_argument("--name", default=None, help="directory name under agents/trained/<env>/ (default: algo)")
    ap.add_argument("--final", action="store_true", help="ship the final model instead of the best one")
    a = ap.parse_args(argv)
    if a.embed_prior:
        print(f"{a.run}: prior {'embedded' if embed_shipped_prior(Path(a.run)) else 'none (not a residual agent)'}")
        return 0
    if a.write_npz:
        print(write_npz_beside(Path(a.run)) or f"{a.run}: no vecnormalize.pkl")
        return 0
    try:
        dest = ship(Path(a.run), a.name, a.final)
    except (ValueError, FileNotFoundError) as e:
        print(f"balarm ship: error: {e}", file=sys.stderr)
        return 2
    with (dest / "command.txt").open("a") as fh:   # the exact commands: the run's, then this one
        fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')}  python -m agents.ship {shlex.join(argv or sys.argv[1:])}\n")
    print(dest)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

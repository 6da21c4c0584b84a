"""A distill run directory's files: a round staged for its commit, the held-out scores and references,
``progress.json`` and the learning curve."""
from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.vec_env import VecNormalize

from .. import runguard
from ..checkpoints import atomic_write
from ..experiment import EVAL_SEED0

__all__ = ["held_out_score", "stage_round", "stage_best", "references", "write_references", "read_progress",
           "plot_progress", "best_score", "is_better", "last_wall"]


def held_out_score(policy_dir: Path, env_id: str, episodes: int, env_kwargs: dict | None = None,
                   run: Path | None = None) -> dict:
    """The saved policy's mean return, RMS pitch, max bounce and failures on the evaluation seeds EVAL_SEED0 + k,
    on ``env_id`` made with ``env_kwargs`` (the run's conditions; the policy adds its observation keywords).
    ``policy_dir`` is what this command has just written (a round's staging directory in its run directory
    ``run``): it loads without a word where only this user can write it and ``run``, else after one warning
    line per process (not one a round)."""
    from balarm_env.evaluation import evaluate

    from ..policy import load_policy
    policy = load_policy(policy_dir, trust=True, own=[run or policy_dir])
    res = evaluate(policy, env_id, episodes, EVAL_SEED0, env_kwargs)
    return {m: res["aggregate"][m]["mean"] for m in ("return", "rms_pitch", "max_abs_bounce", "failures")}


def stage_round(commit: runguard.Commit, model: BaseAlgorithm, normalize: VecNormalize, obs: np.ndarray,
                acts: np.ndarray, config: dict[str, Any]) -> None:
    """Data, model, statistics and config of a round, written into the round's commit."""
    with open(commit.path("data.npz"), "wb") as fh:
        np.savez(fh, obs=obs, acts=acts)
    normalize.save(str(commit.path("vecnormalize.pkl")))
    with open(commit.path("model.zip"), "wb") as fh:
        model.save(fh)
    commit.write_text("config.yml", yaml.safe_dump(config, sort_keys=False))


def references(env_id: str, episodes: int, env_kwargs: dict | None = None) -> dict:
    """RMS pitch and return of pi-hydraulic and the mpc-oracle teacher on the rounds' evaluation seeds."""
    from balarm_env.evaluation import evaluate

    from ..policy import resolve_policy
    out = {}
    for name in ("pi-hydraulic", "mpc-oracle"):
        res = evaluate(resolve_policy(name, env_id), env_id, episodes, EVAL_SEED0, env_kwargs)
        out[name] = {**{m: res["aggregate"][m]["mean"] for m in ("return", "rms_pitch")}, "episodes": episodes}
    return out


def write_references(run: Path, env_id: str, episodes: int, env_kwargs: dict | None = None) -> None:
    """``reference.json`` (:func:`references` on the run's env and conditions), once per run directory."""
    if not (run / "reference.json").exists():
        atomic_write(run / "reference.json", lambda p: Path(p).write_text(json.dumps(
            references(env_id, episodes, env_kwargs), indent=1)))


def read_progress(progress: Path) -> list[dict]:
    """The rounds recorded in a run's ``progress.json`` (one JSON object per line; none if it is missing)."""
    return [json.loads(x) for x in progress.read_text().splitlines() if x.strip()] if progress.exists() else []


def plot_progress(run: Path, extra: dict | None = None, title: str | None = None) -> Path | None:
    """``learning_curve.png``: the student's held-out return and RMS pitch after each round, against the
    teacher labels so far (environment steps) and against wall time, with pi-hydraulic and the teacher.
    ``extra`` (``label``, ``labels``, ``wall_s``, ``eval``) adds one more policy's point, e.g. an ensemble;
    ``title`` names the run (default: its directory's name)."""
    lines = [ln for ln in read_progress(run / "progress.json") if ln.get("eval")]
    if not lines:
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ref_path = run / "reference.json"
    refs = json.loads(ref_path.read_text()) if ref_path.exists() else {}
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5), sharey="row")
    # rounds scored on different numbers of held-out episodes (a resumed run) are separate series
    groups: dict[object, list[dict[str, Any]]] = {}
    for ln in lines:
        groups.setdefault(ln.get("eval_episodes"), []).append(ln)
    xs = {"teacher labels (environment steps)": lambda ln: ln["labels"],
          "wall time [min]": lambda ln: ln["wall_s"] / 60}
    ys = {"held-out return": lambda ev: ev["return"], "held-out RMS pitch [mrad]": lambda ev: 1e3 * ev["rms_pitch"]}
    for j, (xl, fx) in enumerate(xs.items()):
        for i, (yl, fy) in enumerate(ys.items()):
            ax = axes[i, j]
            for n, g in groups.items():
                ax.plot([fx(ln) for ln in g], [fy(ln["eval"]) for ln in g], "o-", ms=4,
                        label="student after each round" + (f" ({n} episodes)" if n else ""))
            if extra is not None:
                ax.plot([fx(extra)], [fy(extra["eval"])], "*", ms=13, color="tab:purple", label=extra["label"])
            for (name, r), c in zip(refs.items(), ("tab:red", "tab:green")):
                ax.axhline(fy(r), color=c, ls="--", lw=1,
                           label=name + (f" ({r['episodes']} episodes)" if r.get("episodes") else ""))
            ax.set_xlabel(xl)
            ax.set_ylabel(yl)
            ax.grid(alpha=0.3)
    axes[0, 0].set_yscale("symlog")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"DAgger from the mpc-oracle into a PPO MLP policy: {title or run.name} (held-out seeds "
                 f"{EVAL_SEED0}…)", fontsize=10)
    fig.tight_layout()
    out = run / "learning_curve.png"
    atomic_write(out, lambda p: fig.savefig(p, dpi=100, format="png"))
    plt.close(fig)
    return out


def best_score(progress: Path, key: str, episodes: int) -> float | None:
    """The best held-out score so far (lower rms_pitch or higher return, as ``key`` says) over rounds scored on
    the same ``episodes`` evaluation episodes (a resumed run with another ``--eval-episodes`` starts its best
    afresh: means over different seed sets do not compare), or None."""
    vals = [ln["eval"][key] for ln in read_progress(progress) if ln.get("eval") and ln.get("eval_episodes") == episodes]
    if not vals:
        return None
    return min(vals) if key == "rms_pitch" else max(vals)


def is_better(score: float, best: float | None, key: str) -> bool:
    return best is None or (score < best if key == "rms_pitch" else score > best)


def stage_best(commit: runguard.Commit) -> None:
    """The round being committed also becomes ``best/`` (the layout of SB3's EvalCallback, which agents.ship reads)."""
    import shutil
    for src, dst in (("model.zip", "best/best_model.zip"), ("vecnormalize.pkl", "best/vecnormalize.pkl")):
        shutil.copyfile(commit.path(src), commit.path(dst))


def last_wall(progress: Path) -> float:
    """Wall time of the last complete round (a resumed run's clock goes on from there)."""
    lines = read_progress(progress)
    return float(lines[-1]["wall_s"]) if lines else 0.0


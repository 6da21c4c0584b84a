"""Copy a finished run's agent into ``agents/trained/<env-id>/<algo>/`` (at most 5 MB).

    python -m agents.ship runs/sac_balarm [--name sac] [--final]

Ships EvalCallback's best model (chosen on the evaluation seeds) unless ``--final``, with its
VecNormalize statistics, the run's config, learning curve, timing and the exact command lines. A residual
agent's prior is embedded in the shipped ``model.zip`` (``agents.residual.embed_prior``):

    python -m agents.ship --embed-prior agents/trained/<env-id>/<name>   # a residual agent shipped before
"""
from __future__ import annotations

import argparse
import shlex
import shutil
import sys
import time
from pathlib import Path

import yaml

LIMIT = 5 * 1024 * 1024
TRAINED = Path(__file__).with_name("trained")


def ship(run: Path, name: str | None = None, final: bool = False) -> Path:
    cfg = yaml.safe_load((run / "config.yml").read_text())
    dest = TRAINED / cfg["env_id"] / (name or cfg["algo"])
    dest.mkdir(parents=True, exist_ok=True)
    src_model = run / "model.zip" if final else run / "best" / "best_model.zip"
    src_vn = run / "vecnormalize.pkl" if final else run / "best" / "vecnormalize.pkl"
    shutil.copy(src_model, dest / "model.zip")
    if src_vn.exists():
        shutil.copy(src_vn, dest / "vecnormalize.pkl")
    for f in ("config.yml", "learning_curve.png", "command.txt", "timing.json"):
        if (run / f).exists():
            shutil.copy(run / f, dest / f)
    if not final:
        _record_best_round(run, dest)
    embed_shipped_prior(dest)
    size = sum(p.stat().st_size for p in dest.iterdir())
    if size > LIMIT:
        raise SystemExit(f"{dest} is {size / 2**20:.1f} MB, over the 5 MB limit")
    return dest


def _record_best_round(run: Path, dest: Path) -> None:
    """A distill run's best/ model is one round's (progress.json flags it): the shipped config.yml says which
    round and how many teacher labels that model was fitted on."""
    from .distill import read_progress
    best = [ln for ln in read_progress(run / "progress.json") if ln.get("best")]
    if not best:
        return
    cfg = yaml.safe_load((dest / "config.yml").read_text())
    cfg.setdefault("distill", {}).update(shipped_round=int(best[-1]["round"]), shipped_labels=int(best[-1]["labels"]),
                                         shipped_eval=best[-1].get("eval"))
    (dest / "config.yml").write_text(yaml.safe_dump(cfg, sort_keys=False))


def embed_shipped_prior(dest: Path) -> bool:
    """Embed a shipped residual agent's prior (its config.yml's ``residual``) in its ``model.zip``, so that
    plain ``SAC.load``/``PPO.load`` returns base + residual; the weights are not touched. False if not residual."""
    from .residual import embed_prior, prior_settings
    cfg = yaml.safe_load((dest / "config.yml").read_text())
    if not cfg.get("residual"):
        return False
    vn = dest / "vecnormalize.pkl"
    embed_prior(dest / "model.zip", prior_settings(cfg["residual"], cfg.get("residual_scale", 1.0), cfg["env_id"],
                                                   vn if vn.exists() else None))
    return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m agents.ship", description=__doc__)
    ap.add_argument("--embed-prior", action="store_true",
                    help="RUN is a shipped agent's directory: only embed its residual prior in its model.zip")
    ap.add_argument("run")
    ap.add_argument("--name", default=None, help="directory name under agents/trained/<env>/ (default: algo)")
    ap.add_argument("--final", action="store_true", help="ship the final model instead of the best one")
    a = ap.parse_args(argv)
    if a.embed_prior:
        print(f"{a.run}: prior {'embedded' if embed_shipped_prior(Path(a.run)) else 'none (not a residual agent)'}")
        return 0
    dest = ship(Path(a.run), a.name, a.final)
    with (dest / "command.txt").open("a") as fh:   # the exact commands: the run's, then this one
        fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')}  python -m agents.ship {shlex.join(argv or sys.argv[1:])}\n")
    print(dest)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

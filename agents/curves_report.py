"""The report of ``balarm curves`` (:mod:`agents.curves`): the learning curves' figure, their table in
rl-baselines3-zoo's benchmark format, and the reference controllers' scores on the same held-out seeds (cached in
``<root>/baselines_<env>_<K>.json``, one episode at a time: ``mpc`` and ``limit`` take seconds an episode,
``pi-hydraulic`` a fraction of one).

Every score is the harness's (``balarm_env.evaluation.evaluate``) on the held-out seeds 0 … K-1: a snapshot's
from one call over the K seeds, a baseline's from K calls of one seed each (the same episodes: each is seeded on
its own), so that a stop loses at most one episode of it.
"""
from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from balarm_env._paths import atomic_write

__all__ = ["BASELINES", "SLOW", "HELD_OUT_SEED0", "summarise", "load_curves", "baseline_file", "missing",
           "baselines", "final_row", "table", "caption", "figure"]

BASELINES = ("pi-hydraulic", "mpc", "limit")   # the reference lines, cheapest first
SLOW = ("mpc", "limit")                        # skipped with --no-slow-baselines
HELD_OUT_SEED0 = 0                             # the benchmark's held-out seeds: episode k uses seed k
_STYLE = {"pi-hydraulic": ("tab:gray", "--"), "mpc": ("black", "-."), "limit": ("black", ":")}
HEAD = ("algo", "env_id", "mean_reward", "std_reward", "n_timesteps", "eval_timesteps", "eval_episodes", "seeds",
        "rms_pitch [mrad]", "rms_pitch ×pi-hydraulic", "failures", "train time [s]", "env steps/s", "env share")


def _episode(m: dict[str, Any], steps: int) -> dict[str, Any]:
    return {"seed": int(m["seed"]), "return": float(m["return"]), "rms_pitch": float(m["rms_pitch"]),
            "failures": int(m["failures"]), "steps": int(steps)}


def _pooled(per: Sequence[dict[str, Any]], **extra: Any) -> dict[str, Any]:
    """The scores of a list of episodes: mean and standard deviation of return and RMS pitch, the share that
    failed, their steps."""
    ret = np.array([e["return"] for e in per], float)
    rms = np.array([e["rms_pitch"] for e in per], float)
    return {"episodes": len(per), "mean_return": float(ret.mean()), "std_return": float(ret.std()),
            "rms_pitch": float(rms.mean()), "rms_pitch_std": float(rms.std()),
            "failures": float(np.mean([e["failures"] for e in per])),
            "eval_timesteps": int(sum(e["steps"] for e in per)), **extra, "per_episode": list(per)}


def summarise(result: dict[str, Any]) -> dict[str, Any]:
    """The curve's record of an evaluation (``evaluate(..., keep_traces=True)``): its scores and, per episode,
    seed, return, RMS pitch, failure and steps. The means are the harness's own aggregate."""
    per = [_episode(m, len(tr["reward"])) for m, tr in zip(result["per_episode"], result["traces"])]
    out = _pooled(per, seed=int(result["seed"]), us_per_action=float(result["us_per_action"]))
    agg = result["aggregate"]
    out.update(mean_return=agg["return"]["mean"], std_return=agg["return"]["std"],
               rms_pitch=agg["rms_pitch"]["mean"], rms_pitch_std=agg["rms_pitch"]["std"],
               failures=agg["failures"]["mean"])
    return out


def load_curves(root: Path) -> list[dict[str, Any]]:
    """Every ``<root>/<algo>/<env>_s<seed>/curve.json``, each with ``run`` (its directory) added."""
    out = []
    for p in sorted(Path(root).glob("*/*/curve.json")):
        try:
            data = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"cannot read {p}: {e}") from None
        data["run"] = str(p.parent)
        out.append(data)
    return out


def baseline_file(root: Path, env_id: str, episodes: int) -> Path:
    return Path(root) / f"baselines_{env_id}_{episodes}.json"


def _cached(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text()) if path.exists() else {}
    except ValueError as e:
        raise ValueError(f"cannot read {path} ({e}); move it away to evaluate the baselines afresh") from None


def missing(root: Path, env_id: str, episodes: int, names: Sequence[str]) -> int:
    """How many episodes :func:`baselines` has to evaluate (those not in the cache)."""
    runs = _cached(baseline_file(root, env_id, episodes)).get("per_episode", {})
    return sum(episodes - len({e["seed"] for e in runs.get(n, []) if e["seed"] < HELD_OUT_SEED0 + episodes})
               for n in names)


def baselines(root: Path, env_id: str, episodes: int, names: Sequence[str],
              log: Callable[[str], object] = print, on_episode: Callable[[], object] = lambda: None,
              saved: Callable[[str], object] = lambda what: None) -> dict[str, dict[str, Any]]:
    """The scores of the controllers ``names`` on ``env_id``'s held-out seeds 0 … episodes-1, from the cache
    file (:func:`baseline_file`) where it has them; the missing episodes are evaluated and added one by one."""
    from balarm_env.evaluation import evaluate

    from .policy import resolve_policy
    path = baseline_file(root, env_id, episodes)
    cache = _cached(path)
    cache.setdefault("env", env_id)
    cache.setdefault("seeds", list(range(HELD_OUT_SEED0, HELD_OUT_SEED0 + episodes)))
    runs = cache.setdefault("per_episode", {})
    out = {}
    for name in names:
        per = runs.setdefault(name, [])
        todo = [k for k in range(HELD_OUT_SEED0, HELD_OUT_SEED0 + episodes) if k not in {e["seed"] for e in per}]
        if todo:
            slow = " (seconds an episode)" if name in SLOW else ""
            log(f"evaluating {name} on {env_id}, held-out seeds {todo[0]}…{todo[-1]}{slow}; cached in {path}")
            policy = resolve_policy(name, env_id)
        for k in todo:
            r = evaluate(policy, env_id, 1, k, policy_name=name, keep_traces=True)
            per.append(_episode(r["per_episode"][0], len(r["traces"][0]["reward"])))
            per.sort(key=lambda e: e["seed"])
            atomic_write(path, json.dumps(cache, indent=1) + "\n")
            saved(f"{name}: {len(per)} of {episodes} episodes in {path}")
            on_episode()
        out[name] = _pooled(per, seed=HELD_OUT_SEED0)
    return out


def _latest(curve: dict[str, Any]) -> dict[str, Any] | None:
    done = [s for s in curve["snapshots"] if s.get("eval")]
    return max(done, key=lambda s: s["target"]) if done else None


def final_row(curves: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One (algo, env) group's row: each seed's latest evaluated snapshot (the budget's, once done); the scores
    pooled over all their episodes; the training figures (time, steps per second, env share) averaged over the
    seeds."""
    snaps = [s for s in (_latest(c) for c in curves) if s is not None]
    per = [e for s in snaps for e in s["eval"]["per_episode"]]
    row = _pooled(per) if per else {}
    row.update(seeds=len(snaps), steps=float(np.mean([s["steps"] for s in snaps])) if snaps else math.nan,
               wall_s=float(np.mean([s["wall_s"] for s in snaps])) if snaps else math.nan,
               steps_per_s=float(np.mean([s["steps"] / s["wall_s"] for s in snaps])) if snaps else math.nan,
               env_share=float(np.mean([s["env_s"] / s["wall_s"] for s in snaps])) if snaps else math.nan)
    return row


def variant(curve: dict[str, Any], named_files: bool = False) -> str:
    """A run's name in the table and the figure: its algorithm, then (``named_files``: where runs of one
    algorithm and id read different files) the hyperparameter file's name, and the env keywords it trained
    under, e.g. ``ppo (ppo_g995) reward_log_scale=1.0``."""
    name = curve["algo"]
    hp = curve.get("hyperparams")
    if named_files:
        name += f" ({Path(hp).stem if hp else curve['algo']})"
    for k, v in sorted((curve.get("env_kwargs") or {}).items()):
        name += f" {k}={v}"
    return name


def _groups(curves: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    files: dict[tuple[str, str], set[str | None]] = {}
    for c in curves:
        files.setdefault((c["env_id"], c["algo"]), set()).add(c.get("hyperparams"))
    named = {c["run"]: variant(c, len(files[(c["env_id"], c["algo"])]) > 1) for c in curves}
    out: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for c in sorted(curves, key=lambda c: (c["env_id"], named[c["run"]], c["seed"])):
        out.setdefault((c["env_id"], named[c["run"]]), []).append(c)
    return out


def table(curves: Sequence[dict[str, Any]], refs: dict[str, dict[str, dict[str, Any]]]) -> str:
    """The zoo's benchmark table (``| algo | env_id | mean_reward | std_reward | n_timesteps | eval_timesteps |
    eval_episodes |``) and BalArm's columns, one row per (algo, env), then the reference controllers of each
    env (``refs``: env → name → scores)."""
    lines = ["| " + " | ".join(HEAD) + " |", "|" + "---|" * len(HEAD)]
    envs = sorted({c["env_id"] for c in curves})
    for (env, algo), group in _groups(curves).items():
        r = final_row(group)
        if not r["seeds"]:
            continue
        pi = refs.get(env, {}).get("pi-hydraulic")
        ratio = f"{r['rms_pitch'] / pi['rms_pitch']:.2f}×" if pi else "–"
        lines.append(f"| {algo} | {env} | {r['mean_return']:.3f} | {r['std_return']:.3f} | {r['steps']:.0f} | "
                     f"{r['eval_timesteps']} | {r['episodes']} | {r['seeds']} | {1e3 * r['rms_pitch']:.3f} | "
                     f"{ratio} | {r['failures']:.2f} | {r['wall_s']:.1f} | {r['steps_per_s']:.1f} | "
                     f"{100 * r['env_share']:.1f} % |")
    for env in envs:
        pi = refs.get(env, {}).get("pi-hydraulic")
        for name, b in refs.get(env, {}).items():
            ratio = f"{b['rms_pitch'] / pi['rms_pitch']:.2f}×" if pi else "–"
            lines.append(f"| {name} | {env} | {b['mean_return']:.3f} | {b['std_return']:.3f} | – | "
                         f"{b['eval_timesteps']} | {b['episodes']} | – | {1e3 * b['rms_pitch']:.3f} | {ratio} | "
                         f"{b['failures']:.2f} | – | – | – |")
    return "\n".join(lines)


def caption(curves: Sequence[dict[str, Any]]) -> str:
    """What the table's numbers are, and which runs have not reached their budget yet."""
    ks = sorted({c["eval"]["episodes"] for c in curves})
    unfinished = []
    for c in curves:
        last = _latest(c)
        if last is None or last["target"] < c["budget_steps"]:
            unfinished.append(f"{c['algo']}/{Path(c['run']).name} ({last['steps'] if last else 0} of "
                              f"{c['budget_steps']} steps evaluated)")
    text = (f"Each row: every seed's final snapshot (the model at its step budget), evaluated by "
            f"`balarm_env.evaluation.evaluate` on the held-out seeds 0 … {ks[-1] - 1 if ks else 0} "
            "(deterministic actions); mean_reward, std_reward, rms_pitch and failures (the share of episodes that "
            "failed) over all their episodes; n_timesteps, train time (wall clock of training alone, without "
            "evaluation), env steps/s and env share (of the training time spent in the env's step) averaged over "
            "the seeds. The controllers' rows: the same seeds.")
    if unfinished:
        text += " Not at the budget yet (their latest snapshot counts): " + ", ".join(unfinished) + "."
    return text


def _points(group: Sequence[dict[str, Any]]) -> list[tuple[float, float, float, float, float, float]]:
    """(mean steps, mean wall s, mean, min, max RMS pitch over the seeds, share of failed episodes) for each
    snapshot target that at least one seed has evaluated, in order."""
    by: dict[int, list[dict[str, Any]]] = {}
    for c in group:
        for s in c["snapshots"]:
            if s.get("eval"):
                by.setdefault(int(s["target"]), []).append(s)
    out = []
    for t in sorted(by):
        rms = [s["eval"]["rms_pitch"] for s in by[t]]
        out.append((float(np.mean([s["steps"] for s in by[t]])), float(np.mean([s["wall_s"] for s in by[t]])),
                    float(np.mean(rms)), float(np.min(rms)), float(np.max(rms)),
                    float(np.mean([s["eval"]["failures"] for s in by[t]]))))
    return out


def figure(curves: Sequence[dict[str, Any]], refs: dict[str, dict[str, dict[str, Any]]], out: Path) -> Path:
    """One row per env id, two columns (RMS pitch on the held-out seeds against env steps and against training
    wall time): per algorithm the mean over its seeds and, with more than one, their min–max band; the
    reference controllers as horizontal lines."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import ticker
    groups = _groups(curves)
    envs = sorted({env for env, _ in groups})
    wall_max = max((p[1] for g in groups.values() for p in _points(g)), default=0.0)
    minutes = wall_max > 120
    fig, axes = plt.subplots(len(envs), 2, figsize=(10, 3.3 * len(envs) + 0.4), squeeze=False)
    colours = plt.get_cmap("tab10")
    algos = sorted({a for _, a in groups})
    for row, env in zip(axes, envs):
        ks = sorted({c["eval"]["episodes"] for c in curves if c["env_id"] == env})
        first_failing = next((algo for algo in algos if any(p[5] > 0 for p in _points(groups.get((env, algo), [])))),
                             None)
        for algo in algos:
            group = groups.get((env, algo))
            pts = _points(group) if group else []
            if not pts:
                continue
            tint = colours(algos.index(algo) % 10)
            p = np.array(pts)
            n = len(group or [])
            head, _, rest = algo.partition(" ")   # (the algorithm in capitals, what names the variant as it is)
            label = f"{' '.join([head.upper(), rest]).strip()} ({n} seed{'s' if n != 1 else ''})"
            for ax, x in zip(row, (p[:, 0], p[:, 1] / (60 if minutes else 1))):
                ax.plot(x, 1e3 * p[:, 2], "o-", ms=3, color=tint, label=label)
                if len(group or []) > 1:
                    ax.fill_between(x, 1e3 * p[:, 3], 1e3 * p[:, 4], color=tint, alpha=0.2, lw=0)
                failed = p[:, 5] > 0
                ax.plot(x[failed], 1e3 * p[failed, 2], "x", ms=7, color="tab:red",
                        label="some episodes failed" if failed.any() and algo == first_failing else None)
        for name, b in refs.get(env, {}).items():
            colour, style = _STYLE.get(name, ("tab:gray", "--"))
            for ax in row:
                ax.axhline(1e3 * b["rms_pitch"], color=colour, ls=style, lw=1,
                           label=f"{name} ({1e3 * b['rms_pitch']:.2f} mrad)")
        for ax in row:
            ax.set_yscale("log")
            ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
            ax.yaxis.set_minor_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}" if f"{v:.0e}"[0] in "235" else ""))
            ax.set_ylabel("RMS pitch [mrad], lower is better")
            ax.grid(alpha=0.3, which="both")
        row[0].set_xlabel("env steps")
        row[1].set_xlabel(f"training wall time [{'min' if minutes else 's'}] (evaluation excluded)")
        row[0].set_title(f"{env}: held-out seeds 0 … {ks[-1] - 1}", fontsize=10, loc="left")
        row[1].set_title("mean over seeds, band: min–max", fontsize=9, loc="right")
        row[0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, lambda p: fig.savefig(p, dpi=150))
    plt.close(fig)
    return out

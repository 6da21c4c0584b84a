"""The benchmark: every baseline and every shipped agent, same harness, held-out seeds.

    python -m agents.benchmark [--out results/benchmark] [--random-episodes 50] [--balarm-episodes 20]

Held-out seeds start at 0 (episode k uses seed k). They are disjoint from the baselines' tuning seeds
(10 000 …), the agents' training seeds (200 000 + 1000·seed + i) and their evaluation-callback seeds
(500 000 …). Writes ``benchmark.md``, ``benchmark.json``, ``benchmark_page.md`` (the result page's section of
every id, in its units) and ``benchmark.png`` (bars of RMS and max
pitch, with the targets against pi-hydraulic marked, and each policy's RMS pitch as a multiple of
``mpc-oracle``'s, the floor).

``mpc-oracle`` knows the true task (an upper bound, not a fair baseline); ``mpc`` acts from the sensors.
``limit`` knows the whole episode in advance (the non-causal optimum of its return: the true floor). Every
policy is reported against it on its seeds: its RMS pitch as a multiple of ``limit``'s, and its normalised
score, 100 (R - R_passive) / (R_limit - R_passive) of the mean returns R (D4RL's normalisation: 0 is
``passive``, 100 the floor).
A distilled agent whose teacher ran with other options (its config.yml's ``distill.teacher_kwargs``) gets
that teacher as a row of its own, ``mpc-oracle key=value``, and its ratio to it.
On the deterministic ``BalArm-v0`` every seed gives the same episode, so the two MPCs (much slower than
the other baselines) run ``MPC_DETERMINISTIC_EPISODES`` episodes there.

SIGINT and SIGTERM stop it at any moment with one line and exit 130 or 143 (agents/runguard.py). Each finished
row is kept in ``<out>/benchmark.partial.json`` (:class:`Rows`), so a rerun of the same command resumes: it
reuses every row computed alike and computes the rest; the file goes once the outputs are written. Every
output is written whole (a temporary file, then a rename), so an earlier result is never torn.
"""
from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

from balarm_env._paths import atomic_write
from balarm_env.evaluation import evaluate, format_table

from . import runguard
from .policy import resolve_policy
from .progress import add_flag, bar

TRAINED = Path(__file__).with_name("trained")
BASELINES = ("passive", "pi-fixed", "pi-hydraulic", "model-based", "mpc", "mpc-oracle", "limit")
MPCS = ("mpc", "mpc-oracle")
MPC_DETERMINISTIC_EPISODES = 2
# (about 10 s per task). Not on BalArmRough-v0: its pushes after the first step and its torque lag are outside
# limit's model, and there it does worse than mpc-oracle (measured: 3.7x its RMS pitch on 10 tasks)
LIMIT_EPISODES = {"BalArm-v0": 1, "BalArmRandom-v0": 10}
# the learned policies' targets against pi-hydraulic (rms_pitch, max_abs_bounce: None for none), and their
# decision time
TARGETS = {"BalArm-v0": 0.6, "BalArmRandom-v0": 0.5, "BalArmRough-v0": 0.6, "BalArmRough-v1": 0.6}
BOUNCE_TARGETS = {"BalArm-v0": 3.0, "BalArmRandom-v0": 2.0, "BalArmRough-v0": None, "BalArmRough-v1": None}
US_PER_ACTION_MAX = 100.0
MPC_TARGETS = {"BalArm-v0": 0.7, "BalArmRandom-v0": 0.6}   # the sensor-only mpc's rms_pitch vs pi-hydraulic


# ids benchmarked with the agents shipped for another: BalArmRough-v1 draws its conditions from their own
# streams (the same levels, other draws), and its failure costs more; the v0 agent is checked there too
AGENTS_OF = {"BalArmRough-v1": "BalArmRough-v0"}


def shipped_agents(env_id: str) -> list[Path]:
    root = TRAINED / AGENTS_OF.get(env_id, env_id)
    return sorted(p for p in root.glob("*") if (p / "config.yml").exists()) if root.exists() else []


def teacher_of(agent: Path) -> tuple[str, dict] | None:
    """(teacher name, its options) of a distilled agent whose teacher ran with non-default options, from
    its config.yml; None otherwise (the default teacher is already a benchmark row)."""
    import yaml
    d = (yaml.safe_load((agent / "config.yml").read_text()) or {}).get("distill") or {}
    return (d["teacher"], dict(d["teacher_kwargs"])) if d.get("teacher_kwargs") else None


def teacher_name(teacher: str, kwargs: dict) -> str:
    return f"{teacher} " + ",".join(f"{k}={v}" for k, v in sorted(kwargs.items()))


PARTIAL = "benchmark.partial.json"


class Rows:
    """The rows finished so far, by what they were computed from (env, policy, episodes, seed, options and, for a
    shipped agent, its model file's size and time), kept in ``path`` (rewritten whole after each row) so that a
    stopped benchmark resumes; no ``path``: in memory only."""

    def __init__(self, path: Path | None = None, log: Callable[[str], object] = print,
                 saved: Callable[[str], object] = lambda what: None) -> None:
        self.path, self.saved = path, saved
        self.rows: dict[str, dict] = {}
        if path is not None and path.exists():
            try:
                self.rows = {r["key"]: r["row"] for r in json.loads(path.read_text())["rows"]}
            except (OSError, ValueError, KeyError, TypeError) as e:
                log(f"{path}: unreadable ({type(e).__name__}); its rows are computed again")
            if self.rows:
                log(f"resuming: {len(self.rows)} finished rows in {path} (each reused where computed alike)")
                self._saved()

    def _saved(self) -> None:
        self.saved(f"{len(self.rows)} finished rows are kept in {self.path}; rerun the same command to resume")

    def get(self, key: list[Any], compute: Callable[[], dict]) -> dict:
        """The row of ``key``: the one kept, else ``compute()`` (then kept, and a test point ``row``)."""
        k = json.dumps(key, sort_keys=True)
        if k not in self.rows:
            self.rows[k] = {f: v for f, v in compute().items() if f != "traces"}
            if self.path is not None:
                atomic_write(self.path, json.dumps({"rows": [{"key": q, "row": r} for q, r in self.rows.items()]})
                             + "\n")
                self._saved()
                runguard.point("row")
        return dict(self.rows[k])


def _model_id(path: Path) -> list[int] | None:
    """A shipped agent's model file, as the size and time that tell a retrained one apart."""
    f = path / "model.zip"
    return [f.stat().st_size, f.stat().st_mtime_ns] if f.exists() else None


def _row(name: str, env_id: str, episodes: int, seed: int, kwargs: dict | None = None,
         row_name: str | None = None) -> dict:
    """One row: the policy ``name`` (with the options ``kwargs``) on ``env_id``, named ``row_name`` (default
    ``name``; a shipped agent's is its directory's)."""
    r = evaluate(resolve_policy(name, env_id, kwargs), env_id, episodes, seed,
                 policy_name=None if row_name else name)
    if row_name:
        r["policy"] = row_name
    return r


Job = tuple[list[Any], Callable[[], dict], str | None]   # (a row's key, how to compute it, its teacher's row name)


def plan(episodes: dict[str, int], seed: int = 0, include_agents: bool = True, include_mpc: bool = True,
         baselines: Sequence[str] = BASELINES) -> list[Job]:
    """The rows to compute, in the table's order: per env every baseline (of ``baselines``), then (``include_agents``)
    every shipped agent, then the teacher of a distilled agent where it ran with other options than the
    ``mpc-oracle`` row's (named ``mpc-oracle key=value``)."""
    def mpc_episodes(env_id: str, n: int) -> int:   # the slow MPCs on the deterministic task
        return min(n, MPC_DETERMINISTIC_EPISODES) if env_id in ("BalArm-v0", "BalArm-v1") else n

    jobs: list[Job] = []
    for env_id, n in episodes.items():
        for name in baselines:
            if name in (*MPCS, "limit") and not include_mpc:
                continue
            k = mpc_episodes(env_id, n) if name in MPCS else n
            if name == "limit" and env_id not in LIMIT_EPISODES:
                continue
            k = min(n, LIMIT_EPISODES[env_id]) if name == "limit" else k
            jobs.append(([env_id, name, k, seed], partial(_row, name, env_id, k, seed), None))
        if include_agents:
            teachers = []
            for path in shipped_agents(env_id):
                t = teacher_of(path)
                jobs.append(([env_id, str(path), n, seed, _model_id(path)],
                             partial(_row, str(path), env_id, n, seed, None,
                                     f"{path.name} (agents/trained/{path.parent.name}/{path.name})"),
                             teacher_name(*t) if t is not None and include_mpc else None))
                if t is not None and include_mpc and t not in teachers:
                    teachers.append(t)
            for name, kw in teachers:
                k = mpc_episodes(env_id, n)
                jobs.append(([env_id, name, k, seed, kw],
                             partial(_row, name, env_id, k, seed, kw, teacher_name(name, kw)), None))
    return jobs


def run(episodes: dict[str, int], seed: int = 0, include_agents: bool = True, include_mpc: bool = True,
        baselines: Sequence[str] = BASELINES, rows: Rows | None = None, progress: bool = False) -> list[dict]:
    """Every row of :func:`plan`. ``rows``: the rows kept by an earlier, stopped run (:class:`Rows`), reused where
    alike. ``progress``: a bar over the rows on stderr (where it is a terminal: :mod:`agents.progress`)."""
    rows = Rows() if rows is None else rows
    jobs = plan(episodes, seed, include_agents, include_mpc, baselines)
    done = bar(len(jobs), "benchmark", "row", progress)
    results = []
    try:
        for key, compute, teacher in jobs:
            r = rows.get(key, compute)
            if teacher is not None:
                r["teacher"] = teacher   # its row's name (ratios compares the agent with it)
            results.append(r)
            done.update()
    finally:
        done.close()
    return results


def _is_mpc(policy: str) -> bool:
    return policy.split(" ")[0] in MPCS and "(" not in policy


def against_limit(results: list[dict]) -> dict[tuple[str, str], dict]:
    """Per (env, policy): its RMS pitch over ``limit``'s and its normalised score, both on ``limit``'s seeds
    (the first ones of every policy's), from the per-episode numbers."""
    by = {(r["env"], r["policy"]): r for r in results}
    out = {}
    for (env, name), r in by.items():
        lim, pas = by.get((env, "limit")), by.get((env, "passive"))
        if lim is None or pas is None:
            continue
        seeds = {e["seed"] for e in lim["per_episode"]}
        r_lim, r_pas = _seed_mean(lim, "return", seeds), _seed_mean(pas, "return", seeds)
        rms_lim = _seed_mean(lim, "rms_pitch", seeds)
        out[(env, name)] = {"episodes": len(seeds), "rms_pitch_vs_limit": _seed_mean(r, "rms_pitch", seeds) / rms_lim,
                            "normalised_score": 100.0 * (_seed_mean(r, "return", seeds) - r_pas) / (r_lim - r_pas)}
    return out


def _seed_mean(res: dict, key: str, seeds: set) -> float:
    """The mean of a metric over the episodes of ``seeds`` (nan unless the result has them all)."""
    vals = [e[key] for e in res["per_episode"] if e["seed"] in seeds]
    return sum(vals) / len(vals) if len(vals) == len(seeds) else float("nan")


def limit_table(results: list[dict]) -> str:
    """Every policy against the true floor, per env (on ``limit``'s seeds)."""
    vs = against_limit(results)
    rows = []
    for env in dict.fromkeys(r["env"] for r in results):
        cells = [(name, v) for (e, name), v in vs.items() if e == env]
        if not cells:
            continue
        rows += [f"Against `limit` on {env} ({cells[0][1]['episodes']} seeds):", "",
                 "| policy | RMS pitch / limit's | normalised score (passive 0, limit 100) |", "|---|---|---|"]
        rows += [f"| {name} | {v['rms_pitch_vs_limit']:.2f} | {v['normalised_score']:.1f} |" for name, v in cells]
        rows.append("")
    return "\n".join(rows)


def ratios(results: list[dict]) -> list[str]:
    """Lines comparing each MPC and agent with pi-hydraulic (and the agents with the mpc-oracle floor)."""
    lines = []
    by = {(r["env"], r["policy"]): r for r in results}
    for r in results:
        if _is_mpc(r["policy"]) and (r["env"], "pi-hydraulic") in by:
            ref = by[(r["env"], "pi-hydraulic")]["aggregate"]
            a = r["aggregate"]
            q = {k: a[k]["mean"] / ref[k]["mean"] for k in ("rms_pitch", "max_abs_bounce", "rms_pitch_after_1s")}
            tail = ""
            if r["policy"] == "mpc" and r["env"] in MPC_TARGETS:
                t = MPC_TARGETS[r["env"]]
                ok = q["rms_pitch"] <= t and a["failures"]["mean"] == 0
                tail = f" (target ≤ {t}, no failures) — {'meets' if ok else 'misses'} the target"
            lines.append(f"- {r['policy']} on {r['env']}: rms_pitch {q['rms_pitch']:.2f}× pi-hydraulic{tail}; "
                         f"max_abs_bounce {q['max_abs_bounce']:.2f}×, rms_pitch_after_1s "
                         f"{q['rms_pitch_after_1s']:.3f}×, failures {a['failures']['mean']:.2f}")
            continue
        if r["policy"] in BASELINES or r["policy"].startswith("mpc-oracle "):
            continue
        env = r["env"]
        ref = by[(env, "pi-hydraulic")]["aggregate"]
        floor = by.get((env, "mpc-oracle"))
        a = r["aggregate"]
        rp = a["rms_pitch"]["mean"] / ref["rms_pitch"]["mean"]
        mp = a["max_abs_pitch"]["mean"] / ref["max_abs_pitch"]["mean"]
        bb = a["max_abs_bounce"]["mean"] / ref["max_abs_bounce"]["mean"]
        fl = f", {a['rms_pitch']['mean'] / floor['aggregate']['rms_pitch']['mean']:.2f}× mpc-oracle" if floor else ""
        teacher = by.get((env, r.get("teacher")))
        if teacher is not None:
            fl += (f", {a['rms_pitch']['mean'] / teacher['aggregate']['rms_pitch']['mean']:.2f}× "
                   f"its teacher ({r['teacher']})")
        us = r.get("us_per_action", float("nan"))
        bt = BOUNCE_TARGETS[env]
        ok = (rp <= TARGETS[env] and (bt is None or bb <= bt) and a["failures"]["mean"] == 0
              and us <= US_PER_ACTION_MAX)
        lines.append(f"- {r['policy']} on {env}: rms_pitch {rp:.2f}× pi-hydraulic (target ≤ {TARGETS[env]}){fl}; "
                     f"max_abs_bounce {bb:.2f}×{'' if bt is None else f' (target ≤ {bt})'}, max_abs_pitch {mp:.2f}×, "
                     f"failures {a['failures']['mean']:.2f}, {us:.0f} µs per action "
                     f"(target ≤ {US_PER_ACTION_MAX:.0f}) — "
                     f"{'meets' if ok else 'misses'} the targets")
    return lines


def _seeds(n: int) -> str:
    return f"{n} held-out seed{'' if n == 1 else 's'}"


def bar_labels(results: list[dict]) -> dict[str, dict[str, Any]]:
    """What the bar chart writes, per env: its ``title`` and, per policy, the ``label`` over its RMS-pitch bar
    (its RMS pitch as a multiple of the floor's, where the results have one, and of pi-hydraulic's)."""
    vs = against_limit(results)
    out: dict[str, dict[str, Any]] = {}
    for env in dict.fromkeys(r["env"] for r in results):
        rs = [r for r in results if r["env"] == env]
        ref = next(r for r in rs if r["policy"] == "pi-hydraulic")["aggregate"]["rms_pitch"]["mean"]
        # the floor: limit (on its own seeds, as its table), else mpc-oracle's mean; none without the MPCs
        floor = next((r for r in rs if r["policy"] == "limit"), None) or next(
            (r for r in rs if r["policy"] == "mpc-oracle"), None)
        labels = {}
        for r in rs:
            rms = r["aggregate"]["rms_pitch"]["mean"]
            text = f"{rms / ref:.2f}×"
            if floor is not None:
                lim = vs.get((env, r["policy"]))
                q = lim["rms_pitch_vs_limit"] if lim is not None else rms / floor["aggregate"]["rms_pitch"]["mean"]
                text = f"{q:.2f}×\n{text}"
            labels[r["policy"]] = text
        n = rs[0]["episodes"]
        if floor is None:
            what = "labels: RMS pitch / pi-hydraulic's"
        else:
            on = f" on its {_seeds(floor['episodes'])}" if floor["policy"] == "limit" else ""
            what = f"labels: RMS pitch / {floor['policy']}'s{on}, / pi-hydraulic's"
        out[env] = {"title": f"{env}, {_seeds(n)} ({what})", "labels": labels}
    return out


def bar_chart(results: list[dict], path: Path | str) -> None:
    """One panel per env, stacked (10 inches wide: legible at a page's width), RMS and max pitch per policy."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    envs = list(dict.fromkeys(r["env"] for r in results))
    text = bar_labels(results)
    fig, axes = plt.subplots(len(envs), 1, figsize=(10, 3.9 * len(envs)), squeeze=False)
    for ax, env in zip(axes[:, 0], envs):
        rs = [r for r in results if r["env"] == env]
        names = [r["policy"].split(" (")[0] for r in rs]
        x = np.arange(len(rs))
        rms = [1e3 * r["aggregate"]["rms_pitch"]["mean"] for r in rs]
        rms_e = [1e3 * r["aggregate"]["rms_pitch"]["std"] for r in rs]
        mx = [1e3 * r["aggregate"]["max_abs_pitch"]["mean"] for r in rs]
        ax.bar(x - 0.2, rms, 0.4, yerr=rms_e, capsize=3, label="RMS pitch")
        ax.bar(x + 0.2, mx, 0.4, label="max |pitch|", alpha=0.7)
        ref = next(r for r in rs if r["policy"] == "pi-hydraulic")["aggregate"]["rms_pitch"]["mean"] * 1e3
        ax.axhline(TARGETS[env] * ref, color="k", ls="--", lw=1,
                   label=f"target: {TARGETS[env]}× pi-hydraulic RMS")
        for r, xi, v, e in zip(rs, x, rms, rms_e):
            ax.annotate(text[env]["labels"][r["policy"]], (xi - 0.2, v + e), textcoords="offset points",
                        xytext=(0, 2), ha="center", fontsize=8)
        ax.set_xticks(x, names, rotation=15, ha="right", fontsize=9)
        ax.set_ylabel("pitch [mrad], lower is better", fontsize=9)
        ax.set_title(text[env]["title"], fontsize=10)
        ax.grid(alpha=0.3, axis="y")
        ax.margins(y=0.18)
        ax.tick_params(axis="y", labelsize=9)
        ax.legend(fontsize=8.5)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# the result page's sections per id (benchmark_page.md, for docs/benchmark.md): the titles, and each table's columns
# as (header, metric, factor to the page's unit)
PAGE_TITLES = {"BalArm-v0": "the paper's scenario", "BalArmRandom-v0": "random tasks",
               "BalArmRough-v0": "random tasks under real conditions",
               "BalArmRough-v1": "real conditions, each its own random stream"}
_MAIN = (("return", "return", 1.0), ("RMS pitch [mrad]", "rms_pitch", 1e3),
         ("RMS pitch after 1 s [mrad]", "rms_pitch_after_1s", 1e3), ("max \\|pitch\\| [mrad]", "max_abs_pitch", 1e3),
         ("failures", "failures", 1.0))
_MORE = (("RMS bounce [µm]", "rms_bounce", 1e6), ("max \\|bounce\\| [µm]", "max_abs_bounce", 1e6),
         ("initial error torque [N·m]", "initial_error_torque", 1.0),
         ("error torque settles [s]", "error_torque_settle_s", 1.0),
         ("compensating energy [J]", "comp_energy_j", 1.0), ("fluid moved [kg]", "fluid_moved_kg", 1.0))
_SPREAD = (("return", "return", 1.0), ("RMS pitch", "rms_pitch", 1e3), ("after 1 s", "rms_pitch_after_1s", 1e3),
           ("max \\|pitch\\|", "max_abs_pitch", 1e3), ("RMS bounce", "rms_bounce", 1e6),
           ("max \\|bounce\\|", "max_abs_bounce", 1e6), ("settles", "error_torque_settle_s", 1.0),
           ("energy", "comp_energy_j", 1.0), ("fluid", "fluid_moved_kg", 1.0), ("failures", "failures", 1.0))


def _num(x: float) -> str:
    """A page's number: four significant digits, no exponent (the units are chosen for it)."""
    if x == 0.0 or not math.isfinite(x):
        return "0" if x == 0.0 else f"{x}"
    digits = max(0, 3 - math.floor(math.log10(abs(x))))
    return f"{x:.{min(digits, 4)}f}"


def _short(policy: str) -> str:
    return policy.split(" (agents/trained/")[0] + (" (shipped)" if "(agents/trained/" in policy else "")


def _page_table(rs: list[dict], cols: tuple, which: str, timed: bool = False) -> list[str]:
    head = "| policy | " + " | ".join(c[0] for c in cols) + (" | µs per action |" if timed else " |")
    rows = [head, "|" + "---|" * (len(cols) + 1 + timed)]
    for r in rs:
        cells = [f"{_stat(r, m, which):.2f}" if m == "failures" else _num(_stat(r, m, which) * f) for _, m, f in cols]
        if timed:
            cells.append(f"{r.get('us_per_action', float('nan')):.0f}")
        rows.append(f"| {_short(r['policy'])} | " + " | ".join(cells) + " |")
    return rows


def _stat(r: dict, metric: str, which: str) -> float:
    """A metric's mean or std over a row's episodes (a std below 1e-9 of the mean is the rounding of identical
    episodes: 0)."""
    a = r["aggregate"][metric]
    if which == "std" and a["std"] <= 1e-9 * max(abs(a["mean"]), 1e-300):
        return 0.0
    return float(a[which])


def page_sections(results: list[dict]) -> str:
    """The result page's section of every id: the seeds, the means (two tables that fit a page) and the
    spread over the episodes, in the page's units (mrad, µm)."""
    out = []
    for env in dict.fromkeys(r["env"] for r in results):
        rs = [r for r in results if r["env"] == env]
        n = max(r["episodes"] for r in rs)
        fewer = sorted({(r["policy"].split(" ")[0], r["episodes"]) for r in rs if r["episodes"] != n})
        note = "; ".join(f"`{p}` {_seed_range(k)}" for p, k in fewer)
        title = PAGE_TITLES.get(env, env)
        out += [f"## `{env}`: {title}", "", f"Seeds {_seed_range(n)}" + (f" ({note})" if note else "") + ".", ""]
        out += [*_page_table(rs, _MAIN, "mean", timed=True), "", *_page_table(rs, _MORE, "mean"), ""]
        if all(_stat(r, m, "std") == 0.0 for r in rs for _, m, _f in _SPREAD):
            out += ["The task is deterministic: every spread is 0.", ""]
        else:
            out += ["The spread (the standard deviation over each policy's episodes, in the units above):", ""]
            out += [*_page_table(rs, _SPREAD, "std"), ""]
    return "\n".join(out)


def _seed_range(n: int) -> str:
    return "0" if n == 1 else f"0–{n - 1}"


def write(results: list[dict], out: Path) -> str:
    """``benchmark.json`` (first: the numbers are kept whatever follows), ``.md`` and ``.png``, each written whole."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "benchmark.json", json.dumps(
        [{k: v for k, v in r.items() if k != "traces"} for r in results], indent=2) + "\n")
    md = "\n\n".join(format_table([r for r in results if r["env"] == env])
                     for env in dict.fromkeys(r["env"] for r in results))
    comp = ratios(results)
    if comp:
        md += "\n\n" + "\n".join(comp)
    lt = limit_table(results)
    if lt:
        md += "\n\n" + lt
    atomic_write(out / "benchmark.md", md + "\n")
    atomic_write(out / "benchmark_page.md", page_sections(results) + "\n")
    atomic_write(out / "benchmark.png", lambda p: bar_chart(results, p))   # (p ends in benchmark.png)
    return md


def agent_scores(results: list[dict], seed: int = 0) -> dict[str, dict]:
    """Each shipped agent's numbers in ``results`` (its mean return, RMS pitch, max bounce, failures,
    decision time, and the ratios to pi-hydraulic and mpc-oracle), by its name ``<env-id>/<name>``: what
    ``scores.json`` beside the agent holds, and ``balarm agents`` prints."""
    by = {(r["env"], r["policy"]): r for r in results}
    out = {}
    for r in results:
        pol = r["policy"]
        if "(agents/trained/" not in pol:
            continue
        name = pol.split("(agents/trained/")[1].rstrip(")")
        a, env = r["aggregate"], r["env"]
        if name.split("/")[0] != env:   # an agent checked on another id (AGENTS_OF): its scores are its own id's
            continue
        ref = by.get((env, "pi-hydraulic"), {}).get("aggregate")
        floor = by.get((env, "mpc-oracle"), {}).get("aggregate")
        d = {"agent": name, "env": env, "episodes": r["episodes"], "seed": seed, "return": a["return"]["mean"],
             "rms_pitch": a["rms_pitch"]["mean"], "max_abs_bounce": a["max_abs_bounce"]["mean"],
             "max_abs_pitch": a["max_abs_pitch"]["mean"], "failures": a["failures"]["mean"],
             "us_per_action": r.get("us_per_action")}
        if ref:
            d["rms_pitch_vs_pi_hydraulic"] = a["rms_pitch"]["mean"] / ref["rms_pitch"]["mean"]
            d["max_abs_bounce_vs_pi_hydraulic"] = a["max_abs_bounce"]["mean"] / ref["max_abs_bounce"]["mean"]
        if floor:
            d["rms_pitch_vs_mpc_oracle"] = a["rms_pitch"]["mean"] / floor["rms_pitch"]["mean"]
        vs = against_limit(results).get((env, pol))
        if vs:
            d["rms_pitch_vs_limit"], d["normalised_score"] = vs["rms_pitch_vs_limit"], vs["normalised_score"]
            d["limit_episodes"] = vs["episodes"]
        d["source"] = "python -m agents.benchmark (means over the held-out seeds seed, seed + 1, ...)"
        out[name] = d
    return out


def write_scores(results: list[dict], seed: int = 0, root: Path | None = None) -> list[Path]:
    """``scores.json`` of every shipped agent in ``results``, beside its model."""
    root = TRAINED if root is None else root
    paths = []
    for name, d in agent_scores(results, seed).items():
        if (root / name).is_dir():
            p = root / name / "scores.json"
            atomic_write(p, json.dumps(d, indent=2) + "\n")
            paths.append(p)
    return paths


ENV_EPISODES = (("BalArm-v0", "balarm_episodes"), ("BalArmRandom-v0", "random_episodes"),
                ("BalArmRough-v0", "rough_episodes"), ("BalArmRough-v1", "rough_episodes"))


def main(argv: list[str] | None = None) -> int:
    """0 done, 130/143 stopped by SIGINT/SIGTERM (the finished rows kept: a rerun resumes), 2 a refused request,
    1 a filesystem fault."""
    return runguard.run_command("balarm benchmark", _main, argv, refused=(TypeError, FileNotFoundError))


def _main(argv: list[str] | None, state: dict[str, Any]) -> int:
    ap = argparse.ArgumentParser(prog="balarm benchmark", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/benchmark")
    ap.add_argument("--balarm-episodes", type=int, default=20)
    ap.add_argument("--random-episodes", type=int, default=50)
    ap.add_argument("--rough-episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-agents", action="store_true", help="baselines only")
    ap.add_argument("--baselines", nargs="+", default=list(BASELINES), choices=BASELINES, metavar="NAME",
                    help=f"these baselines only (default: all: {', '.join(BASELINES)}; the shipped agents' scores "
                         "are written only with all of them)")
    ap.add_argument("--envs", nargs="+", default=[e for e, _ in ENV_EPISODES], choices=[e for e, _ in ENV_EPISODES],
                    help="run these envs only (parts of one benchmark can run in parallel, then --merge)")
    ap.add_argument("--merge", nargs="+", default=None, metavar="DIR",
                    help="run nothing: merge the benchmark.json of these --out directories into --out")
    add_flag(ap)
    a = ap.parse_args(argv)
    out = Path(a.out)
    if a.merge:
        res = [r for d in a.merge for r in json.loads((Path(d) / "benchmark.json").read_text())
               if r["policy"] != "limit" or r["env"] in LIMIT_EPISODES]
    else:
        if not a.no_agents:
            import torch
            torch.set_num_threads(1)   # decision times on one core
        out.mkdir(parents=True, exist_ok=True)

        def saved(what: str) -> None:
            state["saved"] = what
        res = run({e: getattr(a, k) for e, k in ENV_EPISODES if e in a.envs}, a.seed, not a.no_agents,
                  baselines=[b for b in BASELINES if b in a.baselines], rows=Rows(out / PARTIAL, saved=saved),
                  progress=not a.no_progress)
    print(write(res, out))
    (out / PARTIAL).unlink(missing_ok=True)     # the outputs are whole: the next run starts afresh
    state["saved"] = f"the benchmark is complete in {out}"
    print(f"wrote {a.out}/benchmark.md, benchmark.json, benchmark.png")
    episodes = {r["env"]: r["episodes"] for r in res if r["policy"] == "passive"}
    defaults = (episodes == {e: ap.get_default(k) for e, k in ENV_EPISODES} and all(r["seed"] == 0 for r in res)
                and sorted(a.baselines) == sorted(BASELINES))
    if defaults and not a.no_agents:   # the benchmark's own seeds and episodes: the shipped agents' scores
        for p in write_scores(res, 0):
            print(f"wrote {p}")
    elif not a.no_agents:
        print("scores.json of the shipped agents not written (only the default episodes and seed 0 of every env "
              "are recorded)")
    return 0



if __name__ == "__main__":
    raise SystemExit(main())

"""The robustness sweep's report (``balarm robustness``, :mod:`agents.robustness`): its Markdown tables, its figure
and the figure's data rebuilt from a published table. One unit per condition (:data:`UNITS`: the delay and the
torque lag in ms), a colour per family of policies and a line style per member (:func:`styles`)."""
from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from balarm_env.envs.condition_specs import CONDITION_SPECS
from balarm_env.envs.condition_specs import ROAD_SPEED as _ROAD_SPEED
from balarm_env.physics import DEFAULT_DT

Level = float | str | None   # a condition's level: a number (int or float), a road class, or None (no road)

ENV = "BalArmRandom-v0"
MPCS = ("mpc", "mpc-oracle")
# the swept conditions' labels, units and Rough tops: their entries of the conditions' table (each one's Sweep)
SWEEPS = {s.name: s.sweep for s in CONDITION_SPECS if s.sweep is not None}
ROAD_SPEED = _ROAD_SPEED   # [m/s]: the road levels' speed (Rough's top)
TITLES = {c: sw.title for c, sw in SWEEPS.items()}
X_LABELS = {c: sw.x_label for c, sw in SWEEPS.items()}
SHORT = {c: sw.short for c, sw in SWEEPS.items()}


def rough_top() -> dict[str, Level]:
    """``BalArmRough-v0``'s top level of each condition, in the sweep's units (marked in the figure)."""
    from balarm_env.envs import RoughLevels
    r = RoughLevels()
    return {c: sw.rough_top(r) for c, sw in SWEEPS.items()}


def label(level: Level) -> str:
    """A level as it appears in file names and tables: ``none``, ``A``, ``2``, ``0.5``, ``0.005``."""
    if level is None:
        return "none"
    return level if isinstance(level, str) else f"{level:g}"


def is_mpc(policy: str) -> bool:
    return policy in MPCS


def _cell_text(row: dict, key: str = "rms_pitch") -> str:
    s = f"{1e3 * row[key]:.3f}"
    return s + (f" (✗{row['failed_episodes']})" if row["failed_episodes"] else "")


# Each condition's levels in one unit, the same in the tables and the figure: delays and lags in ms.
UNITS = {c: sw.unit for c, sw in SWEEPS.items()}
CONTROL_STEP_MS = 1e3 * DEFAULT_DT   # the env's control period


def level_value(condition: str, lab: str) -> float:
    """A level's label (``label``) as a number in the condition's unit (:data:`UNITS`): ms for the delay (control
    steps of 10 ms) and the lag (seconds); the road classes have none (their index)."""
    sw = SWEEPS.get(condition)
    if sw is not None and not sw.unit:
        raise ValueError("the road classes are categories, not numbers")
    v = 0.0 if lab == "none" else float(lab)
    return v if sw is None else v * sw.factor


def level_text(condition: str, lab: str) -> str:
    """A level as the tables and the figure show it: ``×0.5``, ``20 ms``, ``5 N·m``, ``A``."""
    if not UNITS[condition]:
        return "none" if lab == "none" else f"class {lab}"
    v = level_value(condition, lab)
    unit = UNITS[condition]
    return f"×{v:g}" if unit == "×" else f"{v:g} {unit}"


def markdown(data: dict) -> str:
    res, levels = data["results"], data["levels"]
    pols = list(res)
    cols = []   # (header, condition, index of the level)
    if any(lab in ("0", "none") for labs in levels.values() for lab in labs):
        c0 = next(c for c, labs in levels.items() if labs[0] in ("0", "none"))
        cols.append(("ideal", c0, 0))
    for c, labs in levels.items():
        for i, lab in enumerate(labs):
            if lab not in ("0", "none"):
                cols.append((f"{SHORT[c]}{level_text(c, lab)}", c, i))
    eps = ", ".join(f"{p}: {n}" for p, n in data["episodes"].items())
    steps = f"; episodes cut at {data['max_steps']} steps" if data["max_steps"] else ""
    lines = [f"# Robustness on {data['env']}: one condition at a time", "",
             f"Held-out seeds from {data['seed']}, the same at every level (episodes per policy: {eps}){steps}. "
             f"{data['note']}. Road classes at {data['road_speed']:g} m/s. BalArmRough-v0's top levels: "
             + ", ".join(f"{TITLES[c]} {level_text(c, v)}" for c, v in data["rough_top"].items() if c in TITLES)
             + ". (✗k): k episodes failed (their RMS is over the steps before the failure).", ""]
    for key, what in (("rms_pitch", "RMS pitch"), ("rms_pitch_after_1s", "RMS pitch after 1 s")):
        if not all(key in res[p][c][i] for p in pols for _, c, i in cols):
            continue
        lines += [f"## {what} [mrad]", "", "| policy | " + " | ".join(h for h, _, _ in cols) + " |",
                  "|---|" + "---|" * len(cols)]
        for p in pols:
            lines.append(f"| {p} | " + " | ".join(_cell_text(res[p][c][i], key) for _, c, i in cols) + " |")
        lines.append("")
    deg = data["degradation"]
    if deg:
        conds = list(deg)
        lines += ["## Which degrades most", "",
                  "RMS pitch at each condition's top level over the same policy's at its lowest (the same seeds):", "",
                  "| policy | " + " | ".join(f"{TITLES[c]} {level_text(c, levels[c][-1])}" for c in conds)
                  + " | worst |", "|---|" + "---|" * (len(conds) + 1)]
        for p in pols:
            r = {c: deg[c][p] for c in conds if p in deg[c]}
            worst = TITLES[max(r, key=lambda c: r[c])] if r else "–"
            lines.append(f"| {p} | " + " | ".join(f"{r[c]:.2f}×" if c in r else "–" for c in conds) + f" | {worst} |")
        lines.append("")
        for c in conds:
            hi = max(deg[c], key=lambda p: deg[c][p])
            lo = min(deg[c], key=lambda p: deg[c][p])
            fails = [p for p in pols if res[p][c][-1]["failed_episodes"]]
            tail = f"; failures at the top level: {', '.join(fails)}" if fails else ""
            lines.append(f"- {TITLES[c]} at {level_text(c, levels[c][-1])}: {hi} degrades most ({deg[c][hi]:.2f}×), "
                         f"{lo} least ({deg[c][lo]:.2f}×){tail}")
    return "\n".join(lines) + "\n"


# The figure's families: one colour each, one line style (and marker) per member, so that members of a family
# that lie on top of each other (pi-fixed and pi-hydraulic-lp, mpc and mpc-oracle) still tell apart.
# Each family's colours run from dark to light, one per member (after the last, they repeat).
FAMILIES = (("passive", ("passive",), ("0.4",)),
            ("classical", ("pi-fixed", "pi-hydraulic", "pi-hydraulic-lp"), ("#08306b", "#2171b5", "#6baed6")),
            ("model-based", ("model-based",), ("#6a3d9a",)),
            ("MPC", ("mpc", "mpc-oracle", "limit"), ("#a63603", "#f16913", "#fdae6b")),
            ("learned", (), ("#00441b", "#41ab5d", "#a1d99b")))
LINE_STYLES = ("-", "--", ":", "-.", (0, (5, 1, 1, 1, 1, 1)))
MARKERS = ("o", "s", "^", "D", "v", "P", "X")


def styles(policies: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Per policy its matplotlib line keywords: the family's colour (a shipped or saved agent is "learned"), and
    the member's shade, line style and marker within its family (the family's order, then the policies' order)."""
    members: dict[str, list[str]] = {name: [] for name, _, _ in FAMILIES}
    colour = {name: c for name, _, c in FAMILIES}
    for p in policies:
        fam = next((name for name, names, _ in FAMILIES if p in names), "learned")
        members[fam].append(p)
    out = {}
    for name, names, _ in FAMILIES:
        ordered = sorted(members[name], key=lambda p: names.index(p) if p in names else len(names))
        for j, p in enumerate(ordered):
            out[p] = {"color": colour[name][j % len(colour[name])], "ls": LINE_STYLES[j % len(LINE_STYLES)],
                      "marker": MARKERS[j % len(MARKERS)], "family": name}
    return out


def _log_ticks(ax: Any) -> None:
    """A log axis with ticks at 1, 2, 3, 5 of each decade (at 1, 1.5, 2, 3, 4, 5, 7 where it spans less than a factor
    of 6), each labelled as a plain number (2, 3, 5, 10, 20)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter
    lo, hi = ax.get_ylim()
    subs = (1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 7.0) if hi / lo < 6 else (1.0, 2.0, 3.0, 5.0)
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=subs))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_locator(LogLocator(base=10, subs=tuple(range(1, 10))))
    ax.yaxis.set_minor_formatter(NullFormatter())


def figure(data: dict, path: Path | str) -> None:
    """One panel per condition, two columns: RMS pitch [mrad] against the level (in one unit per condition: ms for
    the delay and the lag), one line per policy, each family its colour and each member its line style; failures
    marked with their count inside the panel; Rough's top level marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    res, levels = data["results"], data["levels"]
    conds = list(levels)
    ncol = min(2, len(conds))
    nrow = math.ceil(len(conds) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(5.0 * ncol, 3.3 * nrow + 1.6), squeeze=False)
    top = data["rough_top"]
    look = styles(list(res))
    for ax, c in zip(axes.flat, conds):
        labs = levels[c]
        categorical = not UNITS[c]
        xs = list(range(len(labs))) if categorical else [level_value(c, lab) for lab in labs]
        for p in res:
            rows = res[p][c]
            y = [1e3 * r["rms_pitch"] for r in rows]
            st = look[p]
            ax.plot(xs, y, color=st["color"], ls=st["ls"], marker=st["marker"], ms=4.5, lw=1.6,
                    label=f"{p} ({data['episodes'][p]} ep.)")
            for x, yy, r in zip(xs, y, rows):
                if r["failed_episodes"]:
                    ax.plot([x], [yy], "x", color="red", ms=10, mew=2.2, zorder=5)
                    right = x >= xs[-1] - 1e-9   # at the right edge: the count goes left of the mark, inside
                    ax.annotate(f"{r['failed_episodes']}/{r['episodes']}", (x, yy), textcoords="offset points",
                                xytext=(-7 if right else 6, 3), ha="right" if right else "left", fontsize=8.5,
                                color="red", annotation_clip=True)
        t = top.get(c)
        if t is not None:
            tx = (labs.index(t) if t in labs else None) if categorical else level_value(c, str(t))
            if tx is not None and min(xs) <= tx <= max(xs):
                ax.axvline(tx, color="0.4", ls="--", lw=0.9)
                ax.annotate("Rough's top", (tx, 1), xycoords=("data", "axes fraction"), xytext=(3, -12),
                            textcoords="offset points", fontsize=8, color="0.3",
                            bbox={"fc": "white", "ec": "none", "alpha": 0.8, "pad": 1})
        ax.set_xticks(xs, [level_text(c, lab) for lab in labs] if categorical else [f"{x:g}" for x in xs])
        ax.set_yscale("log")
        ax.margins(x=0.06, y=0.1)
        _log_ticks(ax)
        ax.set_title(TITLES[c], fontsize=11)
        ax.set_xlabel(X_LABELS[c], fontsize=9.5)
        ax.set_ylabel("RMS pitch [mrad], lower is better", fontsize=9)
        ax.grid(alpha=0.45, which="major")
        ax.grid(alpha=0.15, which="minor")
        ax.tick_params(labelsize=9)
    for ax in list(axes.flat)[len(conds):]:
        ax.set_visible(False)
    handles, names = axes.flat[0].get_legend_handles_labels()
    handles.append(plt.Line2D([], [], ls="", marker="x", color="red", ms=9, mew=2))
    names.append("failures (k of n episodes)")
    ncols = 2
    fig.legend(handles, names, loc="lower center", ncol=ncols, fontsize=9, frameon=False)
    steps = f", episodes cut at {data['max_steps']} steps" if data["max_steps"] else ""
    fig.suptitle(f"Robustness on {data['env']}: one condition at a time\n(held-out seeds from {data['seed']}, the "
                 f"same at every level{steps})", fontsize=12)
    nleg = math.ceil(len(names) / ncols)
    fig.tight_layout(rect=(0, 0.02 + 0.022 * nleg * 3.3 / (3.3 * nrow + 1.6) * nrow, 1, 0.96))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def from_markdown(text: str, episodes: dict[str, int] | None = None, mpc_episodes: int = 5, other_episodes: int = 10,
                  seed: int = 0) -> dict:
    """The figure's data rebuilt from the RMS pitch table that :func:`markdown` writes, or from a page that quotes
    it, whole or split by condition: every table whose header starts ``| policy | ideal |``, up to the first
    ``## ... after 1 s`` heading. Its levels are read off the header (in the units of :data:`UNITS`, or the older
    headers: ``delay 2`` in control steps, ``road A``). The numbers are the table's (3 decimals of mrad);
    ``episodes``: per policy (default: the MPCs ``mpc_episodes``, the others ``other_episodes``). Enough for
    :func:`figure`, not a sweep's JSON."""
    text = re.split(r"^## .*after 1 s", text, maxsplit=1, flags=re.M)[0]
    lines = text.splitlines()
    starts = [i for i, line in enumerate(lines) if line.replace(" ", "").startswith("|policy|ideal|")]
    if not starts:
        raise ValueError("no table whose header starts '| policy | ideal |'")
    prefix = {v.strip(): c for c, v in SHORT.items()}
    levels: dict[str, list[str]] = {}
    cells: dict[str, dict[tuple[str, str], dict]] = {}
    ideal: dict[str, dict] = {}

    def row(cell: str) -> dict:
        m = re.match(r"([\d.]+)(?: \(✗(\d+)\))?$", cell)
        if m is None:
            raise ValueError(f"not an RMS pitch cell: {cell!r}")
        return {"rms_pitch": float(m.group(1)) / 1e3, "failed_episodes": int(m.group(2) or 0)}
    for start in starts:
        head = [h.strip() for h in lines[start].strip().strip("|").split("|")][2:]
        keys = []
        for h in head:
            word, _, rest = h.partition(" ")
            cond = prefix.get(word)
            if cond is None:
                raise ValueError(f"unknown column {h!r}")
            v = rest.replace("×", "").replace("class", "").replace("ms", "").replace("N·m", "").strip()
            if not UNITS[cond]:   # (categories: a road class)
                lab = v
            elif cond == "action_delay" and "ms" not in rest:   # (the older headers: control steps)
                lab = f"{float(v):g}"
            else:
                lab = f"{float(v) / SWEEPS[cond].factor:g}"
            keys.append((cond, lab))
            levels.setdefault(cond, ["0" if UNITS[cond] else "none"]).append(lab)
        for line in lines[start + 2:]:
            if not line.startswith("|"):
                break
            vals = [x.strip() for x in line.strip().strip("|").split("|")]
            pol = vals[0]
            ideal.setdefault(pol, row(vals[1]))
            cells.setdefault(pol, {}).update({k: row(cell) for k, cell in zip(keys, vals[2:])})
    results: dict = {}
    for pol in cells:
        n = (episodes or {}).get(pol, mpc_episodes if is_mpc(pol) else other_episodes)
        results[pol] = {c: [dict(ideal[pol], episodes=n)] + [dict(cells[pol][(c, lab)], episodes=n) for lab in labs[1:]]
                        for c, labs in levels.items()}
    return {"env": ENV, "seed": seed, "episodes": {p: results[p][next(iter(levels))][0]["episodes"] for p in results},
            "max_steps": None, "levels": levels, "rough_top": {c: label(v) for c, v in rough_top().items()},
            "results": results}

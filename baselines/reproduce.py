"""``balarm reproduce``: the paper's study (its Table 2 and Figs. 10-16) on the corrected model.

Three comparisons of the paper's scenario, each a row of Table 2 with a verdict computed from the numbers:

1. **Same gains** (the paper's way): one PI, one gain set (``baselines/gains.json``'s ``paper-comparison``
   entry, chosen by the criterion it records), run with the tip mass fixed (``pi-fixed`` on
   ``BalArmFixedMass-v0``) and with the paper's hydraulic logic on (``pi-hydraulic`` on ``BalArm-v0``).
   The PI part is the same class with the same gains; only the valve logic differs.
2. **Separately tuned**: ``pi-fixed`` and ``pi-hydraulic`` each with its own RMS-tuned gains.
3. **Valve logic with the stiff gains**: the RMS-tuned ``pi-fixed`` gains in all three cases: fixed tip
   mass, the paper's valve logic, and the low-passed valve logic (``pi-hydraulic-lp``, not the paper's).

``--sensitivity`` adds the sweep of :mod:`baselines.sensitivity` over the PI gains and the deadband
(``sensitivity.json``, ``sensitivity.png``, ``sensitivity_map.png``); ``--record-gains`` then writes the
criterion's choice to ``gains.json``. The numbers are what the corrected model gives; nothing is tuned to
agree with the paper.

Every file is written whole (``balarm_env._paths.atomic_write``: a temporary file, then a rename), so a stop, a
kill or a full disk never tears an earlier result. As ``balarm reproduce`` it keeps the stop contract (a stop
at any moment: one line, exit 130 or 143; ``agents.cli.with_stops``); a stopped run resumes by running again
(the study takes seconds; ``--sensitivity`` is computed again too, a few minutes).
"""
from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from balarm_env._paths import atomic_write
from balarm_env.evaluation import SETTLE_THRESHOLD, episode_metrics, run_episode
from balarm_env.physics import paper_scenario, static_equilibrium

from . import GAINS_FILE, make_controller, tuned_gains
from .sensitivity import PI_KEYS, verdict

PAPER = {  # the paper's Table 2
    "initial_error_torque": {"varying": 5.5, "fixed": 9.0, "lower_pct": 38.9},
    "settle_s": {"varying": 3.0, "fixed": 8.5},
    "max_abs_bounce": {"varying": 0.95e-4, "fixed": 2.3e-4, "lower_pct": 58.7},
    "max_abs_pitch": {"varying": 0.028, "fixed": 0.068, "lower_pct": 58.8},
}
SAME_GAIN = "paper-comparison"   # the gains.json entry of the same-gain comparison
CLAIM_ROWS = ("initial_error_torque", "settle_s", "max_abs_bounce", "max_abs_pitch")   # the paper's claims
EPISODE_S = 10.0

NOTES = [
    "Pitch is about ten times smaller than the paper's because the paper's Eq. 11 prints the pitch "
    "stiffness as k1h1² − k2h2², zero for its equal springs; this model uses k1h1² + k2h2² "
    "(docs/model.md, erratum 1).",
    "Both cases start from the same configuration and the same 5 kg tip, at the static equilibrium, so "
    "their initial error torque is the same (the start's static imbalance, the model's check value −5.7 N·m on a level "
    "base, −6.1 N·m at the pitched equilibrium). The paper's 9 N·m for the fixed case cannot come from "
    "its own Table 1 (errata 3); its '% lower' for this row has no counterpart here.",
    "Bounce is the deviation from the static equilibrium (−3.62 mm, as the paper's −3.58 … −3.68 mm). The "
    "paper's base has no mass, inertia or damping (Eq. 11 is static, errata 2); this one does, so its "
    "oscillations are those of a real half car.",
    f"The error torque settles when |T_arms| last exceeds {SETTLE_THRESHOLD} N·m; 10.00 s (never) means it "
    "still exceeds it in the episode's last step.",
    "Verdict: the paper's claim for the row (lower with the varied tip mass) holds if the varied case is "
    "lower, fails if it is higher, and is 'equal' if the two are the same; measured only for these gains.",
]


def _pct_lower(varying: float, fixed: float) -> float | None:
    return None if fixed == 0 else 100.0 * (fixed - varying) / fixed


def run_case(policy: str, env_id: str, gains: dict | None = None) -> dict:
    """One episode of the paper's scenario; the controller's actual gains are recorded with the trace."""
    env = gym.make(env_id)
    ctrl = make_controller(policy, env, **(gains or {}))
    trace = run_episode(env, ctrl, seed=0)
    env.close()
    return {"policy": policy, "env": env_id, "gains": {k: float(v) for k, v in ctrl.gains.items()},
            "trace": trace, "metrics": episode_metrics(trace)}


def same_gain_set() -> dict:
    """The same-gain comparison's gains (PI and deadband) from ``gains.json``."""
    g = tuned_gains(SAME_GAIN)
    if not g:
        raise ValueError(f"{GAINS_FILE} has no {SAME_GAIN!r} entry; run `balarm reproduce --sensitivity "
                         "--record-gains`")
    return g


def run_study() -> dict:
    """The three comparisons (see the module's docstring): {name: {case: run}}."""
    same = same_gain_set()
    pi = {k: same[k] for k in PI_KEYS}
    stiff = {k: tuned_gains("pi-fixed")[k] for k in PI_KEYS}
    db = same["deadband"]
    return {
        "same_gain": {"fixed": run_case("pi-fixed", "BalArmFixedMass-v0", pi),
                      "varying": run_case("pi-hydraulic", "BalArm-v0", {**pi, "deadband": same["deadband"]})},
        "separately_tuned": {"fixed": run_case("pi-fixed", "BalArmFixedMass-v0"),
                             "varying": run_case("pi-hydraulic", "BalArm-v0")},
        "valve_logic": {"fixed": run_case("pi-fixed", "BalArmFixedMass-v0", stiff),
                        "varying": run_case("pi-hydraulic", "BalArm-v0", {**stiff, "deadband": db}),
                        "filtered": run_case("pi-hydraulic-lp", "BalArm-v0", {**stiff, "deadband": db})},
    }


def _settled_text(v: float) -> str:
    return f"{v:.2f} s (never)" if v >= EPISODE_S - 1e-6 else f"{v:.2f} s"


def table2(runs: dict, title: str = "") -> dict:
    """Table 2 of one comparison ({"fixed": run, "varying": run}): every row with its computed verdict."""
    f, v = runs["fixed"]["metrics"], runs["varying"]["metrics"]
    rows = {
        "initial_error_torque": (abs(v["initial_error_torque"]), abs(f["initial_error_torque"])),
        "settle_s": (v["error_torque_settle_s"], f["error_torque_settle_s"]),
        "max_abs_bounce": (v["max_abs_bounce"], f["max_abs_bounce"]),
        "max_abs_pitch": (v["max_abs_pitch"], f["max_abs_pitch"]),
        "rms_pitch": (v["rms_pitch"], f["rms_pitch"]),
        "fluid_moved_kg": (v["fluid_moved_kg"], f["fluid_moved_kg"]),
    }
    out = {}
    for k, (vv, ff) in rows.items():
        out[k] = {"varying": vv, "fixed": ff, "lower_pct": _pct_lower(vv, ff), "paper": PAPER.get(k),
                  "verdict": verdict(vv, ff) if k != "fluid_moved_kg" else None}
    for run in runs.values():
        if run["metrics"]["failures"]:
            raise RuntimeError(f"{run['policy']} failed the paper's scenario ({run['trace'].get('failure')}); "
                               "Table 2 needs whole episodes")
    holds = [k for k in CLAIM_ROWS if out[k]["verdict"] == "holds"]
    fails = [k for k in CLAIM_ROWS if out[k]["verdict"] == "fails"]
    equal = [k for k in CLAIM_ROWS if out[k]["verdict"] == "equal"]
    gf, gv = runs["fixed"]["gains"], runs["varying"]["gains"]
    cond = (f"paper's scenario (BalArm-v0 / BalArmFixedMass-v0, seed 0); fixed: {runs['fixed']['policy']} "
            f"{_gains_text(gf)}; varied: {runs['varying']['policy']} {_gains_text(gv)}; settle threshold "
            f"{SETTLE_THRESHOLD} N·m")
    summary = (f"the paper's claim holds for {', '.join(holds) or 'no row'}; fails for {', '.join(fails) or 'no row'}; "
               f"equal for {', '.join(equal) or 'no row'}")
    notes = [*list(NOTES), f"Measured with {cond}: {summary}."]
    return {"title": title, "conditions": cond, "rows": out, "summary": summary,
            "paper_claim_holds": not fails and not equal,
            "holds_for": holds, "fails_for": fails, "equal_for": equal,
            "pi_gains_identical": all(gf.get(k) == gv.get(k) for k in PI_KEYS),
            "gains": {c: runs[c]["gains"] for c in runs}, "notes": notes,
            "policies": {c: runs[c]["policy"] for c in runs}, "envs": {c: runs[c]["env"] for c in runs}}


def valve_logic_table(runs: dict) -> dict:
    """The paper's valve logic and the low-passed one against the fixed tip mass, one PI gain set."""
    keys = ("settle_s", "max_abs_bounce", "max_abs_pitch", "rms_pitch", "fluid_moved_kg")
    names = {"settle_s": "error_torque_settle_s"}
    rows = {}
    for k in keys:
        row = {c: runs[c]["metrics"][names.get(k, k)] for c in runs}
        for c in ("varying", "filtered"):
            row[f"{c}_verdict"] = verdict(row[c], row["fixed"]) if k != "fluid_moved_kg" else None
        rows[k] = row
    return {"title": "valve logic with the stiff, RMS-tuned pi-fixed gains", "rows": rows,
            "gains": {c: runs[c]["gains"] for c in runs}, "policies": {c: runs[c]["policy"] for c in runs},
            "envs": {c: runs[c]["env"] for c in runs},
            "filtered_settles_sooner": rows["settle_s"]["filtered"] < rows["settle_s"]["fixed"],
            "paper_logic_settles_sooner": rows["settle_s"]["varying"] < rows["settle_s"]["fixed"]}


def _gains_text(g: dict) -> str:
    return "(" + ", ".join(f"{k} {v:g}" for k, v in g.items()) + ")"


def _fmt(v: float | None, unit: str) -> str:
    if v is None:
        return "–"
    if unit == "m":
        return f"{v:.3e} m"
    if unit == "rad":
        return f"{v:.3g} rad"
    if unit == "%":
        return f"{v:.1f} %"
    if unit == "s":
        return _settled_text(v)
    return f"{v:.2f} {unit}"


SPEC = [("Error torque, initial value", "initial_error_torque", "N m"),
        ("Error torque settling time", "settle_s", "s"),
        ("Max. \\|bounce\\| (deviation)", "max_abs_bounce", "m"),
        ("Max. \\|pitch\\|", "max_abs_pitch", "rad"),
        ("RMS pitch (not in the paper)", "rms_pitch", "rad"),
        ("Fluid moved (not in the paper)", "fluid_moved_kg", "kg")]


def table2_markdown(t: dict) -> str:
    r = t["rows"]
    pv, pf = t["policies"]["varying"], t["policies"]["fixed"]
    lines = [f"**{t['title']}** — {t['conditions']}.", "",
             f"| Metric | varied tip mass ({pv}) | fixed tip mass ({pf}) | % lower with varying mass | verdict "
             "| paper: varied | paper: fixed | paper: % lower |", "|---|---|---|---|---|---|---|---|"]
    for label, key, unit in SPEC:
        row = r[key]
        paper = row["paper"] or {}
        lines.append(f"| {label} | {_fmt(row['varying'], unit)} | {_fmt(row['fixed'], unit)} | "
                     f"{_fmt(row['lower_pct'], '%')} | {row['verdict'] or '–'} | "
                     f"{_fmt(paper.get('varying'), unit)} | {_fmt(paper.get('fixed'), unit)} | "
                     f"{_fmt(paper.get('lower_pct'), '%')} |")
    return "\n".join(lines) + "\n"


def valve_logic_markdown(t: dict) -> str:
    g = t["gains"]
    lines = [f"**{t['title']}** — paper's scenario; fixed: {t['policies']['fixed']} {_gains_text(g['fixed'])}; "
             f"paper's logic: {t['policies']['varying']} {_gains_text(g['varying'])}; low-passed: "
             f"{t['policies']['filtered']} {_gains_text(g['filtered'])}; settle threshold {SETTLE_THRESHOLD} N·m.",
             "", "| Metric | fixed tip mass | paper's valve logic | verdict | low-passed valve logic | verdict |",
             "|---|---|---|---|---|---|"]
    for label, key, unit in SPEC[1:]:
        row = t["rows"][key]
        lines.append(f"| {label} | {_fmt(row['fixed'], unit)} | {_fmt(row['varying'], unit)} | "
                     f"{row['varying_verdict'] or '–'} | {_fmt(row['filtered'], unit)} | "
                     f"{row['filtered_verdict'] or '–'} |")
    return "\n".join(lines) + "\n"


def report_markdown(tables: dict) -> str:
    parts = ["## Table 2, same PI gains in both cases (the paper's comparison)", "",
             table2_markdown(tables["same_gain"]), "## Table 2, each case with its own RMS-tuned gains", "",
             table2_markdown(tables["separately_tuned"]), "## The valve logic with the stiff gains", "",
             valve_logic_markdown(tables["valve_logic"]), "Notes:"]
    parts += [f"{i + 1}. {n}" for i, n in enumerate(NOTES)]
    parts.append("")
    parts.append("Verdicts:")
    for name in ("same_gain", "separately_tuned"):
        parts.append(f"- {tables[name]['title']}: {tables[name]['summary']}.")
    v = tables["valve_logic"]["rows"]["settle_s"]
    parts.append(f"- {tables['valve_logic']['title']}: the error torque settles at {_settled_text(v['fixed'])} "
                 f"with the tip mass fixed, {_settled_text(v['varying'])} with the paper's valve logic and "
                 f"{_settled_text(v['filtered'])} with the low-passed one.")
    return "\n".join(parts) + "\n"


def _savefig(fig: Any, path: Path, dpi: int) -> None:
    """``fig`` saved whole to ``path`` (its temporary file ends in the same name: the same format)."""
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi))


def figures(runs: dict, out: Path, overview: str = "reproduce_overview.png", per_figure: bool = True,
            title: str = "The paper's study on the corrected model") -> list[Path]:
    """The per-figure analogues of Figs. 10-16 (if ``per_figure``) and one overview of a comparison."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc = paper_scenario()
    y_s = static_equilibrium(*sc.plan.starts, sc.q3_start, sc.fluid_start).y
    tv, tf = runs["varying"]["trace"], runs["fixed"]["trace"]
    t = lambda tr: np.concatenate([[0.0], tr["time"]])  # noqa: E731
    s = lambda tr, k, k0=None: np.concatenate([[tr[k0] if k0 else tr[k][0]], tr[k]])  # noqa: E731
    specs = [
        ("fig10_torques.png", "Fig. 10 analogue: torque compensation (varied tip mass)",
         [(tv, "t_main", "main arm T_main"), (tv, "t_comp", "compensating arm T_comp")], "moment on base [N·m]"),
        ("fig11_tip_mass.png", "Fig. 11 analogue: tip mass variation", [(tv, "fluid_mass", "bellows fluid")],
         "tip mass [kg]"),
        ("fig12_error_torque.png", "Fig. 12 analogue: error torque",
         [(tv, "t_arms", "varied tip mass"), (tf, "t_arms", "fixed tip mass")], "error torque T_arms [N·m]"),
        ("fig13_bounce_varying.png", "Fig. 13 analogue: bounce, varied tip mass", [(tv, "bounce", "y")],
         "bounce y [m]"),
        ("fig14_bounce_fixed.png", "Fig. 14 analogue: bounce, fixed tip mass", [(tf, "bounce", "y")], "bounce y [m]"),
        ("fig15_pitch_varying.png", "Fig. 15 analogue: pitch, varied tip mass", [(tv, "pitch", "θ")], "pitch [rad]"),
        ("fig16_pitch_fixed.png", "Fig. 16 analogue: pitch, fixed tip mass", [(tf, "pitch", "θ")], "pitch [rad]"),
    ]
    paths = []
    for fname, ftitle, series, ylabel in (specs if per_figure else []):
        fig, ax = plt.subplots(figsize=(6.4, 3.4))
        for tr, key, label in series:
            k0 = {"t_arms": "t_arms0", "fluid_mass": "fluid0"}.get(key)
            if key == "bounce":
                y = np.concatenate([[0.0], tr["bounce"]]) + y_s
            elif key == "pitch":
                y = np.concatenate([[tr["info0"]["pitch"]], tr["pitch"]])
            elif key in ("t_main", "t_comp"):
                y = np.concatenate([[tr["info0"][key]], tr[key]])
            else:
                y = s(tr, key, k0)
            ax.plot(t(tr), y, label=label)
        ax.set_title(ftitle, fontsize=10)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if len(series) > 1:
            ax.legend(fontsize=8)
        fig.tight_layout()
        p = out / fname
        _savefig(fig, p, 100)
        plt.close(fig)
        paths.append(p)
    # one overview for the docs (docs/paper-study.md)
    fig, axs = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for tr, lab in ((tv, f"varied tip mass ({runs['varying']['policy']})"),
                    (tf, f"fixed tip mass ({runs['fixed']['policy']})")):
        axs[0, 0].plot(t(tr), np.concatenate([[tr["t_arms0"]], tr["t_arms"]]), label=lab)
        axs[0, 1].plot(t(tr), np.concatenate([[tr["info0"]["pitch"]], tr["pitch"]]), label=lab)
        axs[1, 0].plot(t(tr), 1e3 * (np.concatenate([[0.0], tr["bounce"]]) + y_s), label=lab)
        axs[1, 1].plot(t(tr), np.concatenate([[tr["fluid0"]], tr["fluid_mass"]]), label=lab)
    for a, yl in zip(axs.flat, ("error torque [N·m]", "pitch [rad]", "bounce y [mm]", "tip mass [kg]")):
        a.set_ylabel(yl)
        a.grid(alpha=0.3)
    axs[1, 0].set_xlabel("time [s]")
    axs[1, 1].set_xlabel("time [s]")
    axs[0, 0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    p = out / overview
    _savefig(fig, p, 100)
    plt.close(fig)
    paths.append(p)
    return paths


def limit_cycle_figure(runs: dict, out: Path) -> Path:
    """``limit_cycle.png``: error torque, valve opening and the error torque's spectrum after the motion,
    for the fixed tip mass, the paper's valve logic and the low-passed one (one PI gain set)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = (("fixed", "fixed tip mass", "k"), ("varying", "paper's valve logic", "tab:red"),
             ("filtered", "low-passed valve logic", "tab:blue"))
    fig, axs = plt.subplots(1, 3, figsize=(15, 3.8))
    for key, label, color in cases:
        tr = runs[key]["trace"]
        t = np.concatenate([[0.0], tr["time"]])
        e = np.concatenate([[tr["t_arms0"]], tr["t_arms"]])
        axs[0].plot(t, e, color=color, lw=0.9, label=label)
        axs[1].plot(tr["time"], tr["valve_opening"], color=color, lw=0.9, label=label)
        f, amp = spectrum(tr)
        axs[2].plot(f, amp, color=color, lw=0.9, label=label)
    for ax in axs[:2]:
        ax.set_xlabel("time [s]")
    axs[0].axhspan(-SETTLE_THRESHOLD, SETTLE_THRESHOLD, color="0.85", label=f"±{SETTLE_THRESHOLD} N·m (settled)")
    axs[0].set_ylabel("error torque T_arms [N·m]")
    axs[1].set_ylabel("valve opening (+ charge, − discharge)")
    axs[2].set_xlabel("frequency [Hz]")
    axs[2].set_ylabel("|T_arms| amplitude over 4–10 s [N·m]")
    axs[2].set_xlim(0, 6)
    f0 = pitch_oscillation_hz(runs["varying"]["trace"])
    axs[2].axvline(f0, color="0.5", ls=":", label=f"peak {f0:.2f} Hz")
    for ax in axs:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    g = runs["fixed"]["gains"]
    fig.suptitle("The limit cycle: the same PI " + _gains_text(g) + ", deadband "
                 f"{runs['varying']['gains']['deadband']:g} N·m, low-pass "
                 f"{runs['filtered']['gains']['cutoff_hz']:g} Hz", fontsize=10)
    fig.tight_layout()
    p = out / "limit_cycle.png"
    _savefig(fig, p, 90)
    plt.close(fig)
    return p


def spectrum(trace: dict, t0: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Amplitude spectrum of T_arms after ``t0`` (the mission motion ends at 3.5 s), mean removed, Hann
    window (amplitude-corrected), zero-padded eightfold."""
    t = np.asarray(trace["time"])
    e = np.asarray(trace["t_arms"])[t > t0]
    e = e - e.mean()
    w = np.hanning(len(e))
    n = 8 * len(e)   # zero-padded: a finer frequency grid for the peak
    amp = 2.0 * np.abs(np.fft.rfft(e * w, n=n)) / w.sum()
    return np.fft.rfftfreq(n, d=float(t[1] - t[0])), amp


def pitch_oscillation_hz(trace: dict) -> float:
    """Frequency of the largest peak of T_arms's spectrum after the motion, above 0.5 Hz."""
    f, amp = spectrum(trace)
    band = f > 0.5
    return float(f[band][np.argmax(amp[band])])


def sensitivity(out: Path, record: bool) -> dict:
    """The sweep of :mod:`baselines.sensitivity`: its JSON, its summary, its figures and the criterion's
    choice (written to ``gains.json`` if ``record``)."""
    from . import sensitivity as S

    res = S.sweep(cutoffs=(0.25, 0.5, 1.0))
    res["summary"] = S.summarize(res)
    rank = S.rank_fixed(res["fixed"])
    best = int(rank[0])
    pick = {k: res["pi"][k][best] for k in PI_KEYS}
    dbs = res["deadbands"]
    top = [{**{k: res["pi"][k][i] for k in PI_KEYS}, "fixed_settle_s": res["fixed"]["settle_s"][i],
            "hydraulic_settle_s": dict(zip(map(str, dbs), (res["hydraulic"]["settle_s"][j][i]
                                                            for j in range(len(dbs)))))} for i in rank[:10]]
    for entry in top:
        entry["fixed_settle_s"] = round(entry["fixed_settle_s"], 6)
        entry["hydraulic_settle_s"] = {k: round(x, 6) for k, x in entry["hydraulic_settle_s"].items()}
    res["choice"] = {"gains": {**pick, "deadband": SETTLE_THRESHOLD}, "criterion": S.CRITERION,
                     "deadband_rule": f"the settle threshold, {SETTLE_THRESHOLD} N·m: the valves act until "
                                      "the error torque is inside the band the settling time counts as settled",
                     "fixed_settle_s": round(res["fixed"]["settle_s"][best], 6),
                     "fixed_rms_pitch": res["fixed"]["rms_pitch"][best], "top10": top}
    atomic_write(out / "sensitivity.json", json.dumps(res, indent=1) + "\n")
    md = S.summary_markdown(res["summary"])
    atomic_write(out / "sensitivity.md", md)
    print(md)
    anchors = {"same-gain choice": pick, "RMS-tuned pi-fixed": {k: tuned_gains("pi-fixed")[k] for k in PI_KEYS}}
    S.figures(res, anchors, out)
    if record:
        data = json.loads(GAINS_FILE.read_text())
        data[SAME_GAIN] = {**res["choice"], "grid": res["grid"], "combinations": len(res["pi"]["kp"]),
                           "failures_in_grid": int(sum(res["fixed"]["failures"])),
                           "command": "balarm reproduce --sensitivity --record-gains", "seconds": res["seconds"]}
        del data[SAME_GAIN]["top10"]
        atomic_write(GAINS_FILE, json.dumps(data, indent=2) + "\n")
        print(f"wrote the {SAME_GAIN!r} entry of {GAINS_FILE}")
    return res


def main(argv: Sequence[str] | None = None, progress: Callable[[str, str], object] = lambda where, saved: None) -> int:
    """``progress(point, saved)`` after each unit of work: what a stop now leaves (``agents.cli.with_stops``)."""
    import argparse

    from balarm_env._paths import dir_arg
    ap = argparse.ArgumentParser(prog="balarm reproduce", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/reproduce", type=dir_arg,
                    help="output directory (checked before the study runs)")
    ap.add_argument("--sensitivity", action="store_true",
                    help="also sweep the PI gains and the deadband for both cases (a few minutes)")
    ap.add_argument("--record-gains", action="store_true",
                    help=f"with --sensitivity: write the criterion's choice to gains.json ({SAME_GAIN!r})")
    args = ap.parse_args(argv)
    if args.record_gains and not args.sensitivity:
        ap.error("--record-gains needs --sensitivity")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    again = "rerun the same command (the study takes seconds" + (
        "; the sensitivity sweep is computed again, a few minutes)" if args.sensitivity else ")")
    if args.sensitivity:
        sensitivity(out, args.record_gains)
        progress("sensitivity", f"the sensitivity sweep is written in {out}, the study not: {again}")
    runs = run_study()
    progress("study", f"nothing of the study was written yet: {again}")
    tables = {"same_gain": table2(runs["same_gain"], "Same PI gains in both cases"),
              "separately_tuned": table2(runs["separately_tuned"], "Each case with its own RMS-tuned gains"),
              "valve_logic": valve_logic_table(runs["valve_logic"]),
              "pitch_oscillation_hz": pitch_oscillation_hz(runs["valve_logic"]["varying"]["trace"]),
              "settle_threshold": SETTLE_THRESHOLD, "scenario": "the paper's (BalArm-v0 / BalArmFixedMass-v0, seed 0)"}
    atomic_write(out / "table2.json", json.dumps(tables, indent=2) + "\n")
    md = report_markdown(tables)
    atomic_write(out / "table2.md", md)
    progress("tables", f"table2.json and table2.md are written in {out}, the figures not: {again}")
    paths = figures(runs["same_gain"], out, title="The paper's study on the corrected model: the same PI gains, "
                    "tip mass fixed and varied")
    paths += figures(runs["separately_tuned"], out, "reproduce_overview_tuned.png", per_figure=False,
                     title="Each case with its own RMS-tuned gains")
    paths.append(limit_cycle_figure(runs["valve_logic"], out))
    progress("figures", f"the study is complete in {out}")
    print(md)
    print(f"wrote {out / 'table2.md'}, {out / 'table2.json'} and {len(paths)} figures in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

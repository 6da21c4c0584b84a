"""``balarm reproduce``: the paper's study (its Table 2 and Figs. 10-16) on the corrected model.

Two runs of the paper's scenario: ``pi-fixed`` on ``BalArmFixedMass-v0`` (tip mass fixed at 5 kg) and
``pi-hydraulic`` on ``BalArm-v0`` (tip mass varied by the bellows), both with the tuned gains of
``baselines/gains.json``. The numbers are what the corrected model gives; nothing is tuned to agree
with the paper.
"""
from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np

from balarm_env.evaluation import episode_metrics, run_episode
from balarm_env.physics import paper_scenario, static_equilibrium

from . import make_controller

PAPER = {  # the paper's Table 2
    "initial_error_torque": {"varying": 5.5, "fixed": 9.0, "lower_pct": 38.9},
    "settle_s": {"varying": 3.0, "fixed": 8.5},
    "max_abs_bounce": {"varying": 0.95e-4, "fixed": 2.3e-4, "lower_pct": 58.7},
    "max_abs_pitch": {"varying": 0.028, "fixed": 0.068, "lower_pct": 58.8},
}

NOTES = [
    "Pitch is about ten times smaller than the paper's because the paper's Eq. 11 prints the pitch "
    "stiffness as k1h1² − k2h2², zero for its equal springs; MODEL.md (and this model) use k1h1² + k2h2² "
    "(README, errata 1).",
    "Both cases start from the same configuration and the same 5 kg tip, at the static equilibrium, so "
    "their initial error torque is the same (the start's static imbalance, MODEL.md's −5.7 N·m on a level "
    "base, −6.1 N·m at the pitched equilibrium). The paper's 9 N·m for the fixed case cannot come from "
    "its own Table 1 (errata 3); its '% lower' for this row has no counterpart here.",
    "Bounce is the deviation from the static equilibrium (−3.62 mm, as the paper's −3.58 … −3.68 mm). The "
    "paper's base has no mass, inertia or damping (Eq. 11 is static, errata 2); this one does, so its "
    "oscillations are those of a real half car.",
    "The error torque settles when |T_arms| last exceeds 0.5 N·m.",
]


def _pct_lower(varying: float, fixed: float) -> float | None:
    return None if fixed == 0 else 100.0 * (fixed - varying) / fixed


def run_study() -> dict:
    runs = {}
    for case, policy, env_id in (("fixed", "pi-fixed", "BalArmFixedMass-v0"),
                                 ("varying", "pi-hydraulic", "BalArm-v0")):
        env = gym.make(env_id)
        trace = run_episode(env, make_controller(policy, env), seed=0)
        env.close()
        runs[case] = {"policy": policy, "env": env_id, "trace": trace, "metrics": episode_metrics(trace)}
    return runs


def table2(runs: dict) -> dict:
    f, v = runs["fixed"]["metrics"], runs["varying"]["metrics"]
    rows = {
        "initial_error_torque": (abs(v["initial_error_torque"]), abs(f["initial_error_torque"])),
        "settle_s": (v["error_torque_settle_s"], f["error_torque_settle_s"]),
        "max_abs_bounce": (v["max_abs_bounce"], f["max_abs_bounce"]),
        "max_abs_pitch": (v["max_abs_pitch"], f["max_abs_pitch"]),
        "rms_pitch": (v["rms_pitch"], f["rms_pitch"]),
    }
    out = {}
    for k, (vv, ff) in rows.items():
        out[k] = {"varying": vv, "fixed": ff, "lower_pct": _pct_lower(vv, ff), "paper": PAPER.get(k)}
    claim = all(out[k]["varying"] <= out[k]["fixed"] for k in ("max_abs_bounce", "max_abs_pitch", "settle_s"))
    notes = list(NOTES)
    if not claim:
        worse = [k for k in ("max_abs_bounce", "max_abs_pitch", "settle_s") if out[k]["varying"] > out[k]["fixed"]]
        notes.append("The paper's claim that varying the tip mass beats a fixed tip mass does NOT hold in the "
                     f"corrected model for: {', '.join(worse)} (measured, not tuned away).")
    else:
        notes.append("The paper's claim holds in the corrected model: varying the tip mass gives lower pitch, "
                     "bounce and settling time than a fixed tip mass.")
    return {"rows": out, "paper_claim_holds": claim, "notes": notes,
            "policies": {c: runs[c]["policy"] for c in runs}, "envs": {c: runs[c]["env"] for c in runs}}


def _fmt(v, unit):
    if v is None:
        return "–"
    if unit == "m":
        return f"{v:.3e} m"
    if unit == "rad":
        return f"{v:.3g} rad"
    if unit == "%":
        return f"{v:.1f} %"
    return f"{v:.2f} {unit}"


def table2_markdown(t: dict) -> str:
    r = t["rows"]
    lines = ["| Metric | varied tip mass (pi-hydraulic) | fixed tip mass (pi-fixed) | % lower with varying mass "
             "| paper: varied | paper: fixed | paper: % lower |", "|---|---|---|---|---|---|---|"]
    spec = [("Error torque, initial value", "initial_error_torque", "N m"),
            ("Error torque settling time", "settle_s", "s"),
            ("Max. \\|bounce\\| (deviation)", "max_abs_bounce", "m"),
            ("Max. \\|pitch\\|", "max_abs_pitch", "rad"),
            ("RMS pitch (not in the paper)", "rms_pitch", "rad")]
    for label, key, unit in spec:
        row = r[key]
        paper = row["paper"] or {}
        lines.append(f"| {label} | {_fmt(row['varying'], unit)} | {_fmt(row['fixed'], unit)} | "
                     f"{_fmt(row['lower_pct'], '%')} | {_fmt(paper.get('varying'), unit)} | "
                     f"{_fmt(paper.get('fixed'), unit)} | {_fmt(paper.get('lower_pct'), '%')} |")
    lines.append("")
    lines.append("Notes:")
    lines += [f"{i + 1}. {n}" for i, n in enumerate(t["notes"])]
    return "\n".join(lines) + "\n"


def figures(runs: dict, out: Path) -> list[Path]:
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
        ("fig13_bounce_varying.png", "Fig. 13 analogue: bounce, varied tip mass", [(tv, "bounce", "y")], "bounce y [m]"),
        ("fig14_bounce_fixed.png", "Fig. 14 analogue: bounce, fixed tip mass", [(tf, "bounce", "y")], "bounce y [m]"),
        ("fig15_pitch_varying.png", "Fig. 15 analogue: pitch, varied tip mass", [(tv, "pitch", "θ")], "pitch [rad]"),
        ("fig16_pitch_fixed.png", "Fig. 16 analogue: pitch, fixed tip mass", [(tf, "pitch", "θ")], "pitch [rad]"),
    ]
    paths = []
    for fname, title, series, ylabel in specs:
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
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if len(series) > 1:
            ax.legend(fontsize=8)
        fig.tight_layout()
        p = out / fname
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    # one overview for the README
    fig, axs = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for tr, lab in ((tv, "varied tip mass (pi-hydraulic)"), (tf, "fixed tip mass (pi-fixed)")):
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
    fig.suptitle("The paper's study on the corrected model")
    fig.tight_layout()
    p = out / "reproduce_overview.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    paths.append(p)
    return paths


def main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="balarm reproduce", description=__doc__)
    ap.add_argument("--out", default="results/reproduce", help="output directory")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = run_study()
    t = table2(runs)
    (out / "table2.json").write_text(json.dumps(t, indent=2) + "\n")
    md = table2_markdown(t)
    (out / "table2.md").write_text(md)
    paths = figures(runs, out)
    print(md)
    print(f"wrote {out / 'table2.md'}, {out / 'table2.json'} and {len(paths)} figures in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The paper's comparison done the paper's way, and how it depends on the gains.

The paper compares one PI run twice on its scenario: once with the tip mass fixed and once with the
hydraulic logic varying it. Here "tip mass fixed" is :class:`PIFixed` on ``BalArm-v0`` with the valves
closed (its valve command is 0; a test checks that this is bit-for-bit ``BalArmFixedMass-v0``), and
"hydraulic logic on" is :class:`PIHydraulic` (the same PI, the same gains, plus the paper's valve logic)
on ``BalArm-v0``. Only the valve logic differs.

:func:`paper_batch` runs many gain sets of one controller on the paper's scenario in one batch of the
native vector env, with the harness's metrics (:func:`balarm_env.evaluation.episode_metrics`: the error
torque settles when |T_arms| last exceeds 0.5 N·m). :func:`sweep` runs the sensitivity grids for both
cases; :func:`choose_same_gain` picks the comparison's gain set by a stated criterion; :func:`figures`
draws them (``balarm reproduce --sensitivity``).
"""
from __future__ import annotations

import itertools
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from balarm_env.envs.balarm import BalArmEnv
from balarm_env.envs.vector import BalArmVectorEnv
from balarm_env.evaluation import SETTLE_THRESHOLD

from .controllers import Controller, PIFixed, PIHydraulic, PIHydraulicFiltered

PI_KEYS = ("kp", "kd", "kp_t", "ki_t")   # the PI and its inner loop: identical in both cases

# The criterion's grid: the PI's gains (inner loop kp, kd; outer kp_t, ki_t)
CHOICE_GRID = {"kp": [25.0, 50.0, 100.0, 200.0, 400.0, 800.0, 1600.0],
               "kd": [10.0, 20.0, 40.0, 80.0, 160.0, 320.0],
               "kp_t": [0.0, 0.0005, 0.001], "ki_t": [0.005, 0.01, 0.02, 0.03, 0.04, 0.08]}
DEADBANDS = [0.1, 0.25, 0.5, 1.0, 2.0]   # [N m]
CRITERION = ("the PI gains (kp, kd, kp_t, ki_t) on the criterion grid that settle the fixed-mass case fastest "
             "on the paper's scenario (|T_arms| last above 0.5 N·m; failed episodes excluded), ties broken by the "
             "lower RMS pitch; the "
             "paper's study adds the hydraulics to one PI, so the fair test of its claim is the best PI "
             "without them")


def paper_batch(controller_cls: type[Controller], gains: Mapping[str, npt.ArrayLike],
                keep_t_arms: bool = False) -> dict[str, np.ndarray]:
    """Metrics of the paper's scenario for every gain set in ``gains`` (arrays of one length, or scalars).

    One batch of ``BalArmVectorEnv(BalArmEnv, N)``; the metrics are those of ``episode_metrics``:
    ``settle_s``, ``rms_pitch``, ``max_abs_pitch``, ``max_abs_bounce``, ``fluid_moved_kg``, ``failures``
    (and ``t_arms``, (N, 1001) from the reset on, if ``keep_t_arms``).
    """
    arrays = {k: np.atleast_1d(np.asarray(v, dtype=float)) for k, v in gains.items()}
    n = max((len(a) for a in arrays.values()), default=1)
    arrays = {k: np.broadcast_to(a, (n,)).copy() for k, a in arrays.items()}
    venv = BalArmVectorEnv(BalArmEnv, n)
    ctrl = controller_cls(action_dim=2, params=None, **arrays)
    obs, info = venv.reset(seed=0)
    t_arms0 = info["t_arms"].copy()
    fluid = info["fluid_mass"].copy()
    settle = np.where(np.abs(t_arms0) > SETTLE_THRESHOLD, 0.0, -1.0)
    sq, steps = np.zeros(n), np.zeros(n)
    max_p, max_b, moved = np.zeros(n), np.zeros(n), np.zeros(n)
    alive, failed = np.ones(n, dtype=bool), np.zeros(n, dtype=bool)
    trace = [t_arms0] if keep_t_arms else None
    state = None
    for _ in range(venv.max_episode_steps):
        act, state = ctrl.predict(obs, state)
        obs, _r, term, trunc, info = venv.step(act)
        p, b, ta = info["pitch"], info["bounce"], info["t_arms"]
        sq += np.where(alive, p * p, 0.0)
        steps += alive
        max_p = np.where(alive, np.maximum(max_p, np.abs(p)), max_p)
        max_b = np.where(alive, np.maximum(max_b, np.abs(b)), max_b)
        moved += np.where(alive, np.abs(info["fluid_mass"] - fluid), 0.0)
        fluid = info["fluid_mass"].copy()
        settle = np.where(alive & (np.abs(ta) > SETTLE_THRESHOLD), info["time"], settle)
        if trace is not None:   # (keep_t_arms)
            trace.append(ta.copy())
        failed |= alive & term
        alive &= ~(term | trunc)
        if not alive.any():
            break
    venv.close()
    out = {"settle_s": np.maximum(settle, 0.0), "rms_pitch": np.sqrt(sq / np.maximum(steps, 1)),
           "max_abs_pitch": max_p, "max_abs_bounce": max_b, "fluid_moved_kg": moved,
           "failures": failed.astype(int)}
    if trace is not None:   # (keep_t_arms)
        out["t_arms"] = np.stack(trace, axis=1)
    return out


def pi_grid(grid: Mapping[str, Sequence[float]]) -> dict[str, np.ndarray]:
    """The grid's combinations as arrays, one entry per combination (itertools.product order)."""
    keys = list(grid)
    combos = np.array(list(itertools.product(*(grid[k] for k in keys))), dtype=float)
    return {k: combos[:, j] for j, k in enumerate(keys)}


def rank_fixed(fixed: dict) -> np.ndarray:
    """PI combinations by the criterion: fastest fixed-mass settling, then the lower RMS pitch; failed
    episodes last."""
    settle = np.where(np.asarray(fixed["failures"]) > 0, np.inf, np.round(np.asarray(fixed["settle_s"]), 6))
    return np.lexsort((np.asarray(fixed["rms_pitch"]), settle))


def choose_same_gain(fixed: dict) -> int:
    """Index of the criterion's choice (see :data:`CRITERION`)."""
    return int(rank_fixed(fixed)[0])


def sweep(grid: dict[str, list[float]] | None = None, deadbands: Sequence[float] | None = None,
          cutoffs: Sequence[float] = (0.5,)) -> dict[str, Any]:
    """Both cases over the PI grid x the deadbands (and the filtered logic over the cutoffs), in batches.

    Returns plain lists (JSON-ready): the PI combinations, the fixed case's metrics per combination, and
    the hydraulic (and filtered) case's metrics per (deadband, combination).
    """
    grid = grid or CHOICE_GRID
    deadbands = list(DEADBANDS if deadbands is None else deadbands)
    t0 = time.perf_counter()
    pis = pi_grid(grid)
    m = len(next(iter(pis.values())))
    fixed = paper_batch(PIFixed, pis)
    tile = {k: np.tile(v, len(deadbands)) for k, v in pis.items()}
    db = np.repeat(deadbands, m)
    hyd = paper_batch(PIHydraulic, {**tile, "deadband": db})
    res: dict[str, Any] = {"grid": grid, "deadbands": deadbands, "pi": {k: v.tolist() for k, v in pis.items()},
           "fixed": {k: v.tolist() for k, v in fixed.items()},
           "hydraulic": {k: v.reshape(len(deadbands), m).tolist() for k, v in hyd.items()}}
    if cutoffs:
        filt = {}
        for fc in cutoffs:
            r = paper_batch(PIHydraulicFiltered, {**tile, "deadband": db, "cutoff_hz": fc})
            filt[str(fc)] = {k: v.reshape(len(deadbands), m).tolist() for k, v in r.items()}
        res["filtered"] = filt
    res["seconds"] = round(time.perf_counter() - t0, 1)
    return res


def verdict(varying: float, fixed: float) -> str:
    """The paper's claim for one metric ("lower with the varied tip mass"), as measured: ``holds`` when the
    varied case is lower, ``fails`` when it is higher, ``equal`` when the two are the same (to 1e-9)."""
    if abs(varying - fixed) <= 1e-9 * max(abs(varying), abs(fixed), 1e-300):
        return "equal"
    return "holds" if varying < fixed else "fails"


CLAIM_METRICS = ("settle_s", "max_abs_pitch", "max_abs_bounce")   # the paper's Table 2 rows that can differ


def summarize(res: dict) -> dict:
    """Counts over the PI grid, per deadband (and per cutoff for the filtered logic): where the paper's
    claim holds, fails or ties for each metric, among the gain sets where neither case failed."""
    fixed = {k: np.asarray(v) for k, v in res["fixed"].items()}
    horizon = 10.0 - 1e-6

    def one(case: dict) -> dict:
        out = {}
        for j, db in enumerate(res["deadbands"]):
            v = {k: np.asarray(a)[j] for k, a in case.items()}
            both = (fixed["failures"] == 0) & (v["failures"] == 0)
            row: dict[str, Any]   # counts, and per metric a dict of verdict counts
            row = {"gain_sets": len(both), "both_ran": int(both.sum()),
                   "varied_failed_only": int(((fixed["failures"] == 0) & (v["failures"] > 0)).sum()),
                   "fixed_never_settles": int((both & (fixed["settle_s"] >= horizon)).sum()),
                   "varied_never_settles": int((both & (v["settle_s"] >= horizon)).sum())}
            for m in (*CLAIM_METRICS, "rms_pitch"):
                verdicts = [verdict(a, b) for a, b in zip(v[m][both], fixed[m][both])]
                row[m] = {w: verdicts.count(w) for w in ("holds", "fails", "equal")}
            settles = both & (fixed["settle_s"] < horizon)
            verdicts = [verdict(a, b) for a, b in zip(v["settle_s"][settles], fixed["settle_s"][settles])]
            row["fixed_settles"] = int(settles.sum())
            row["settle_s_where_fixed_settles"] = {w: verdicts.count(w) for w in ("holds", "fails", "equal")}
            row["settle_s_where_fixed_settles"]["varied_never"] = int((settles & (v["settle_s"] >= horizon)).sum())
            row["by_inner_loop"] = {}
            for group, sel in _inner_loop_groups(res).items():
                g = settles & sel
                row["by_inner_loop"][group] = {
                    "fixed_settles": int(g.sum()),
                    "varied_sooner": int((g & (v["settle_s"] < fixed["settle_s"])).sum()),
                    "varied_later": int((g & (v["settle_s"] > fixed["settle_s"])).sum()),
                    "varied_never": int((g & (v["settle_s"] >= horizon)).sum())}
            all_hold = both & np.logical_and.reduce([v[m] < fixed[m] for m in CLAIM_METRICS])
            row["all_three_hold"] = int(all_hold.sum())
            out[str(db)] = row
        return out

    summary = {"hydraulic": one(res["hydraulic"])}
    if res.get("filtered"):
        summary["filtered"] = {fc: one(case) for fc, case in res["filtered"].items()}
    return summary


def _inner_loop_groups(res: dict) -> dict:
    kp, kd = np.asarray(res["pi"]["kp"]), np.asarray(res["pi"]["kd"])
    return {"soft (kp <= 100, kd <= 40)": (kp <= 100) & (kd <= 40),
            "stiff (kp >= 400 or kd >= 160)": (kp >= 400) | (kd >= 160)}


def summary_markdown(summary: dict, deadband: str = "0.5", cutoff: str = "0.5") -> str:
    """The sweep's findings in a few lines (``sensitivity.md``)."""
    h = summary["hydraulic"][deadband]
    lines = [f"Deadband {deadband} N·m, the paper's scenario, settle threshold {SETTLE_THRESHOLD} N·m:",
             f"- PI gain sets: {h['gain_sets']}; both cases ran without failure: {h['both_ran']}; of those the "
             f"fixed tip mass settles within the episode in {h['fixed_settles']}.",
             "- where the fixed case settles, the paper's valve logic settles sooner in "
             f"{h['settle_s_where_fixed_settles']['holds']}, later in {h['settle_s_where_fixed_settles']['fails']} "
             f"(never in {h['settle_s_where_fixed_settles']['varied_never']}).",
             f"- max |pitch| lower with the hydraulics in {h['max_abs_pitch']['holds']} of {h['both_ran']}; "
             f"max |bounce| lower in {h['max_abs_bounce']['holds']}; RMS pitch lower in {h['rms_pitch']['holds']}; "
             f"settling, max |pitch| and max |bounce| all lower in {h['all_three_hold']}."]
    cases = [("paper's valve logic", summary["hydraulic"][deadband])]
    if cutoff in summary.get("filtered", {}):
        cases.append((f"low-passed valve logic ({cutoff} Hz)", summary["filtered"][cutoff][deadband]))
    for name, row in cases:
        for group, g in row["by_inner_loop"].items():
            lines.append(f"- {name}, {group} inner loop: of {g['fixed_settles']} gain sets where the fixed case "
                         f"settles, sooner in {g['varied_sooner']}, later in {g['varied_later']} (never in "
                         f"{g['varied_never']}).")
    return "\n".join(lines) + "\n"


def _index(res: dict) -> dict:
    pi = res["pi"]
    return {tuple(pi[k][i] for k in PI_KEYS): i for i in range(len(pi["kp"]))}


def _lines(res: dict[str, Any], anchor: Mapping[str, float], key: str) -> tuple[np.ndarray, np.ndarray]:
    """Grid indices and x values varying ``key`` around ``anchor`` ("stiffness": kp and kd together at the
    anchor's kd/kp)."""
    idx = _index(res)
    xs, ids = [], []
    if key == "stiffness":
        ratio = anchor["kd"] / anchor["kp"]
        for kp in res["grid"]["kp"]:
            i = idx.get((kp, kp * ratio, anchor["kp_t"], anchor["ki_t"]))
            if i is not None:
                xs.append(kp)
                ids.append(i)
    else:
        for val in res["grid"][key]:
            i = idx.get(tuple(val if k == key else anchor[k] for k in PI_KEYS))
            if i is not None:
                xs.append(val)
                ids.append(i)
    return np.array(xs), np.array(ids, dtype=int)


def _metric(case: Mapping[str, Any], metric: str, ids: np.ndarray, j: int | None = None) -> np.ndarray:
    a = np.asarray(case[metric], dtype=float)
    f = np.asarray(case["failures"])
    if j is not None:
        a, f = a[j], f[j]
    return np.where(f[ids] > 0, np.nan, a[ids])


def figures(res: dict[str, Any], anchors: Mapping[str, Mapping[str, float]], out: str | Path,
            deadband: float = 0.5, cutoff: str = "0.5") -> list[Path]:
    """``sensitivity.png`` (settling time and RMS pitch against each gain, both cases, around each anchor)
    and ``sensitivity_map.png`` (settling times over kp x kd at each anchor's PI gains)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    dbs = res["deadbands"]
    j = dbs.index(deadband)
    filt = (res.get("filtered") or {}).get(cutoff)
    styles = ["-", "--", ":"]
    cols = [("stiffness", "inner-loop stiffness kp [N·m/rad]\n(kd at the anchor's kd/kp)", True),
            ("ki_t", "PI integral gain ki_t [rad/(N·m·s)]", True),
            ("kp_t", "PI proportional gain kp_t [rad/(N·m)]", False),
            ("deadband", "valve deadband [N·m]", True)]
    fig, axs = plt.subplots(2, 4, figsize=(15, 7), sharey="row")
    for c, (key, xlabel, logx) in enumerate(cols):
        for a, (aname, anchor) in enumerate(anchors.items()):
            ls = styles[a % len(styles)]
            for r, (metric, scale) in enumerate((("settle_s", 1.0), ("rms_pitch", 1e3))):
                ax = axs[r, c]
                if key == "deadband":
                    i = np.array([_index(res)[tuple(anchor[q] for q in PI_KEYS)]])
                    x = np.array(dbs)
                    fx = np.full(len(dbs), _metric(res["fixed"], metric, i)[0])
                    hy = np.array([_metric(res["hydraulic"], metric, i, jj)[0] for jj in range(len(dbs))])
                    fl = None if filt is None else np.array([_metric(filt, metric, i, jj)[0]
                                                             for jj in range(len(dbs))])
                else:
                    x, ids = _lines(res, anchor, key)
                    fx = _metric(res["fixed"], metric, ids)
                    hy = _metric(res["hydraulic"], metric, ids, j)
                    fl = None if filt is None else _metric(filt, metric, ids, j)
                if key == "kp_t":
                    x = x * 1e3
                ax.plot(x, fx * scale, ls, color="k", marker="o", ms=3, label=f"fixed tip mass ({aname})")
                ax.plot(x, hy * scale, ls, color="tab:red", marker="s", ms=3,
                        label=f"paper's valve logic ({aname})")
                if fl is not None:
                    ax.plot(x, fl * scale, ls, color="tab:blue", marker="^", ms=3,
                            label=f"low-passed valve logic, {cutoff} Hz ({aname})")
                if logx:
                    ax.set_xscale("log")
                    ax.minorticks_off()
                    ax.set_xticks(x, [f"{v:g}" for v in x], fontsize=7)
                ax.grid(alpha=0.3)
        axs[1, c].set_xlabel(xlabel if key != "kp_t" else "PI proportional gain kp_t [mrad/(N·m)]")
    axs[0, 0].set_ylabel("error torque settling time [s]\n(10 s: never settles)")
    axs[1, 0].set_ylabel("RMS pitch [mrad]")
    handles, labels = axs[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8)
    anchor_text = "; ".join(f"{'solid' if a == 0 else 'dashed'}: around the {n} "
                            f"(kp {g['kp']:g}, kd {g['kd']:g}, kp_t {g['kp_t']:g}, ki_t {g['ki_t']:g})"
                            for a, (n, g) in enumerate(anchors.items()))
    fig.suptitle(f"The paper's scenario: one PI with the tip mass fixed and with the hydraulics (deadband "
                 f"{deadband} N·m except in the last column), one gain varied at a time; gaps: the episode "
                 f"failed\n{anchor_text}", fontsize=9)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    p1 = out / "sensitivity.png"
    fig.savefig(p1, dpi=90)
    plt.close(fig)
    return [p1, _map_figure(res, anchors, out, deadband, j)]


def _map_figure(res: dict[str, Any], anchors: Mapping[str, Mapping[str, float]], out: Path, deadband: float,
                j: int) -> Path:
    """``sensitivity_map.png``: settling times over kp x kd at each anchor's PI gains (deadband index ``j``)."""
    import matplotlib.pyplot as plt
    idx = _index(res)
    kps, kds = res["grid"]["kp"], res["grid"]["kd"]
    fig, axs = plt.subplots(len(anchors), 3, figsize=(14, 4.2 * len(anchors)), squeeze=False)
    for a, (aname, anchor) in enumerate(anchors.items()):
        F = np.full((len(kds), len(kps)), np.nan)
        H = np.full_like(F, np.nan)
        for u, kd in enumerate(kds):
            for v, kp in enumerate(kps):
                gi = idx.get((kp, kd, anchor["kp_t"], anchor["ki_t"]))
                if gi is None:
                    continue
                F[u, v] = np.nan if res["fixed"]["failures"][gi] else res["fixed"]["settle_s"][gi]
                H[u, v] = np.nan if res["hydraulic"]["failures"][j][gi] else res["hydraulic"]["settle_s"][j][gi]
        never = (F >= 10.0 - 1e-6) & (H >= 10.0 - 1e-6)
        D = np.where(never, np.nan, H - F)
        for b, (M, title, cmap, lim) in enumerate((
                (F, "fixed tip mass: settling time [s]", "viridis", (0, 10)),
                (H, f"paper's valve logic, deadband {deadband} N·m: settling time [s]", "viridis", (0, 10)),
                (D, "varied − fixed [s]; blue: the claim holds", "RdBu_r", (-6, 6)))):
            ax = axs[a, b]
            im = ax.imshow(M, origin="lower", cmap=cmap, vmin=lim[0], vmax=lim[1], aspect="auto")
            for u in range(len(kds)):
                for v in range(len(kps)):
                    if np.isnan(F[u, v]) or np.isnan(H[u, v]):
                        txt = "F"
                    elif np.isnan(M[u, v]):
                        txt = "both\nnever"
                    else:
                        txt = f"{M[u, v]:.1f}"
                    ax.text(v, u, txt, ha="center", va="center", fontsize=6.5)
            ax.set_xticks(range(len(kps)), [f"{k:g}" for k in kps])
            ax.set_yticks(range(len(kds)), [f"{k:g}" for k in kds])
            ax.set_xlabel("inner loop kp [N·m/rad]")
            ax.set_ylabel(f"{aname}\n(kp_t {anchor['kp_t']:g}, ki_t {anchor['ki_t']:g})\ninner loop kd [N·m·s/rad]",
                          fontsize=8)
            ax.set_title(title, fontsize=9)
            fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle("The paper's scenario, settling time of the error torque (|T_arms| last above 0.5 N·m) over "
                 "the inner loop's gains, at each anchor's PI gains; F: an episode failed", fontsize=10)
    fig.tight_layout()
    p2 = out / "sensitivity_map.png"
    fig.savefig(p2, dpi=90)
    plt.close(fig)
    return p2

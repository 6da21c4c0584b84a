"""``balarm robustness``: a tiny sweep through the real code path (the process pool, the cell files, the JSON,
Markdown and figure), its numbers against a direct evaluation of the same cells, the resume, and the errors."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from agents import robustness as rb
from agents.cli import main as balarm
from agents.policy import resolve_policy
from balarm_env.envs import RoughLevels
from balarm_env.envs.conditions import SENSOR_NAMES
from balarm_env.evaluation import evaluate

STEPS = 60
TINY = ["--policies", "passive", "pi-hydraulic", "--conditions", "sensor_noise", "road_class", "--quick",
        "--episodes", "1", "--max-steps", str(STEPS)]


def test_levels_go_from_none_to_at_least_twice_roughs_top():
    top = RoughLevels()
    lv = rb.LEVELS
    assert set(lv) == {"sensor_noise", "sensor_bias", "action_delay", "torque_lag", "road_class", "push_torque"}
    assert all(rb.is_zero(v[0]) for v in lv.values())
    assert lv["sensor_noise"][-1] >= 2 and lv["sensor_bias"][-1] >= 2            # factors of the top vectors
    assert lv["action_delay"][-1] >= 2 * top.delay_top
    assert lv["torque_lag"][-1] >= 2 * top.lag_range[1]
    assert lv["push_torque"][-1] >= 2 * top.push_top
    assert lv["road_class"][1] == top.road_class and rb.ROAD_SPEED == top.speed_range[1]
    assert rb.QUICK_LEVELS == {c: (v[0], v[-1]) for c, v in lv.items()}


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("robustness")
    fig = out / "copy" / "robustness.png"
    assert balarm(["robustness", *TINY, "--workers", "2", "--out", str(out / "sweep"), "--figure", str(fig)]) == 0
    return out / "sweep", fig


def test_the_json_is_a_direct_evaluation_of_each_cell(swept):
    out, fig = swept
    data = json.loads((out / "robustness.json").read_text())
    assert data["levels"] == {"sensor_noise": ["0", "2"], "road_class": ["none", "B"]}
    assert list(data["results"]) == ["passive", "pi-hydraulic"] and data["max_steps"] == STEPS
    noise2 = dict(zip(SENSOR_NAMES, 2.0 * np.array(RoughLevels().noise_top)))   # the kwargs by another route
    for pol in ("passive", "pi-hydraulic"):
        cases = (("sensor_noise", 0, {}), ("sensor_noise", 1, {"sensor_noise": noise2}),
                 ("road_class", 0, {}), ("road_class", 1, {"road_class": "B", "speed": 0.5}))
        for cond, i, kw in cases:
            row = data["results"][pol][cond][i]
            ref = evaluate(resolve_policy(pol, "BalArmRandom-v0"), "BalArmRandom-v0", 1, 0,
                           dict(kw, max_episode_steps=STEPS))["aggregate"]
            for key in ("rms_pitch", "rms_pitch_after_1s", "failures"):
                assert row[key] == pytest.approx(ref[key]["mean"], rel=1e-12, abs=0), (pol, cond, i, key)
            assert row["episodes"] == 1
    cells = sorted(p.name for p in (out / "cells").iterdir())
    assert cells == sorted(f"{p}__{c}__{lv}.json" for p in ("passive", "pi-hydraulic")
                           for c, lv in (("ideal", "0"), ("sensor_noise", "2"), ("road_class", "B")))
    md = (out / "robustness.md").read_text()
    assert "| policy |" in md and "| passive |" in md and "degrades most" in md
    for png in (out / "robustness.png", fig):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_rerun_keeps_finished_cells_and_recomputes_stale_ones(swept, tmp_path, capsys):
    out = tmp_path / "again"
    shutil.copytree(swept[0], out)
    kept = out / "cells" / "passive__road_class__B.json"
    d = json.loads(kept.read_text())
    d["result"]["aggregate"]["rms_pitch"]["mean"] = 0.123      # recognisable: a rerun must not overwrite it
    kept.write_text(json.dumps(d))
    stale = out / "cells" / "pi-hydraulic__sensor_noise__2.json"
    d = json.loads(stale.read_text())
    d["episodes"] = 3                                          # written with other settings: computed again
    stale.write_text(json.dumps(d))
    capsys.readouterr()
    assert balarm(["robustness", *TINY, "--workers", "1", "--out", str(out)]) == 0
    log = capsys.readouterr().out
    assert "5 of 6 cells already" in log and "1 to run" in log, log
    data = json.loads((out / "robustness.json").read_text())
    assert data["results"]["passive"]["road_class"][1]["rms_pitch"] == 0.123
    assert json.loads(stale.read_text())["episodes"] == 1
    assert not list((out / "cells").glob("*.tmp"))


@pytest.mark.parametrize("args, what", [
    (["--policies", "no-such-policy"], "unknown policy 'no-such-policy'"),
    (["--policies", "passive", "--conditions", "gravity"], "invalid choice: 'gravity'"),
    (["--policies", "passive", "--episodes", "0"], "expected a positive integer, got 0"),
    (["--policies", "passive", "--workers", "0"], "expected a positive integer, got 0"),
])
def test_bad_arguments_are_one_line_errors(args, what, tmp_path, capsys):
    out = tmp_path / "never"
    try:
        rc = balarm(["robustness", *args, "--out", str(out)])
        lines = 1                # the command's own: one line
    except SystemExit as e:      # argparse's: usage, then the one error line
        rc, lines = e.code, None
    err = capsys.readouterr().err
    assert rc == 2 and what in err, err
    assert lines is None or len(err.strip().splitlines()) == lines, err
    assert err.strip().splitlines()[-1].startswith("balarm robustness: error: "), err
    assert not out.exists()


def test_help_says_it_resumes(capsys):
    with pytest.raises(SystemExit) as e:
        balarm(["robustness", "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and out.startswith("usage: balarm robustness")
    assert "resume" in out and "robustness" in balarm.__globals__["__doc__"]


# ---------------- the figure and the tables: one unit per condition, a colour per family ----------------

def _synthetic(policies=("passive", "pi-fixed", "pi-hydraulic-lp", "mpc", "mpc-oracle", "BalArmRandom-v0/x")):
    """A sweep's data, made up: RMS pitch growing with the level, one failure at the top delay."""
    levels = {c: [rb.label(v) for v in vs] for c, vs in rb.LEVELS.items()}
    results = {}
    for j, p in enumerate(policies):
        results[p] = {c: [{"level": lab, "rms_pitch": (2 + j + 0.5 * i) * 1e-3, "rms_pitch_after_1s": 1e-3,
                           "failed_episodes": int(c == "action_delay" and i == len(labs) - 1), "episodes": 10}
                          for i, lab in enumerate(labs)] for c, labs in levels.items()}
    return {"env": rb.ENV, "seed": 0, "episodes": dict.fromkeys(policies, 10), "max_steps": None, "levels": levels,
            "rough_top": {c: rb.label(v) for c, v in rb.rough_top().items()}, "results": results,
            "note": "made up", "road_speed": rb.ROAD_SPEED, "degradation": rb.degradation(results)}


def test_levels_are_shown_in_one_unit_per_condition():
    assert rb.level_text("torque_lag", "0.02") == "20 ms" and rb.level_text("action_delay", "2") == "20 ms"
    assert rb.level_text("sensor_noise", "0.5") == "×0.5" and rb.level_text("road_class", "A") == "class A"
    assert rb.level_text("push_torque", "10") == "10 N·m"
    md = rb.markdown(_synthetic())
    assert "lag 20 ms" in md and "torque lag 20 ms" in md and "action delay 40 ms" in md
    assert "torque lag 0.02" not in md and "delay 4 |" not in md


def test_each_family_has_its_colour_and_each_member_its_line_style():
    st = rb.styles(["passive", "pi-fixed", "pi-hydraulic", "pi-hydraulic-lp", "model-based", "mpc", "mpc-oracle",
                    "BalArmRandom-v0/dagger_ensemble", "BalArmRough-v0/dagger_rough"])
    fam = {p: s["family"] for p, s in st.items()}
    assert fam["pi-fixed"] == fam["pi-hydraulic-lp"] == "classical" and fam["mpc"] == fam["mpc-oracle"] == "MPC"
    assert fam["BalArmRough-v0/dagger_rough"] == "learned"
    for a, b in (("pi-fixed", "pi-hydraulic-lp"), ("mpc", "mpc-oracle"),
                 ("BalArmRandom-v0/dagger_ensemble", "BalArmRough-v0/dagger_rough")):
        assert st[a]["ls"] != st[b]["ls"] and st[a]["marker"] != st[b]["marker"], (a, b)   # told apart on top
    families = {}
    for s in st.values():
        families.setdefault(s["family"], set()).update({s["color"]})
    shades = [c for cs in families.values() for c in cs]
    assert len(shades) == len(set(shades))                      # no colour shared across families


def test_the_figure_is_drawn_from_its_table(tmp_path):
    """The published table rebuilds the figure's data (the docs figure was redrawn so, by ``from_markdown``),
    and the figure draws from it."""
    pytest.importorskip("matplotlib")
    data = _synthetic()
    back = rb.from_markdown(rb.markdown(data))
    assert back["levels"] == data["levels"]
    for p in data["results"]:
        for c, rows in data["results"][p].items():
            assert [(round(r["rms_pitch"], 6), r["failed_episodes"]) for r in back["results"][p][c]] == \
                [(round(r["rms_pitch"], 6), r["failed_episodes"]) for r in rows], (p, c)
    from conftest import ROOT
    page = rb.from_markdown((ROOT / "docs" / "benchmark.md").read_text())
    assert len(page["results"]) >= 9 and set(page["levels"]) == set(rb.LEVELS)
    assert page["episodes"]["mpc"] == 5 and page["episodes"]["passive"] == 10
    out = tmp_path / "r.png"
    rb.figure(data, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

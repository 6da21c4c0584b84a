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

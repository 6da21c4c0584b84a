"""Baseline controllers, the evaluation harness and the paper's study."""
from __future__ import annotations

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import balarm_env  # noqa: F401
from balarm_env.evaluation import METRICS, episode_metrics, evaluate, resolve_policy
from baselines import CONTROLLERS, make_controller


@pytest.fixture(scope="module")
def paper_results():
    out = {}
    for name in CONTROLLERS:
        out[(name, "BalArm-v0")] = evaluate(name, "BalArm-v0", 1, 0, keep_traces=True)
    out[("pi-fixed", "BalArmFixedMass-v0")] = evaluate("pi-fixed", "BalArmFixedMass-v0", 1, 0, keep_traces=True)
    return out


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_each_controller_keeps_base_within_limits_on_paper_scenario(paper_results, name):
    r = paper_results[(name, "BalArm-v0")]
    m = r["per_episode"][0]
    assert m["failures"] == 0
    assert m["max_abs_pitch"] < 0.5 * 0.05
    assert len(r["traces"][0]["pitch"]) == 1000   # the whole episode ran


def test_pi_fixed_same_on_fixed_mass_env(paper_results):
    a = paper_results[("pi-fixed", "BalArm-v0")]["per_episode"][0]
    b = paper_results[("pi-fixed", "BalArmFixedMass-v0")]["per_episode"][0]
    assert a["rms_pitch"] == pytest.approx(b["rms_pitch"], rel=1e-12)
    assert b["fluid_moved_kg"] == 0.0


def test_pi_hydraulic_against_pi_fixed_settling(paper_results):
    """The paper: varying the tip mass settles the error torque sooner (3 s against 8.5 s).

    Measured on the corrected model, with both controllers' gains tuned for RMS pitch, the opposite holds:
    the bang-bang valves keep cycling around the deadband, so |T_arms| keeps crossing 0.5 N m until the
    end (settling time 10 s) while pi-fixed settles in about 4.7 s. The hydraulics do lower the RMS pitch.
    This test pins that measured behaviour; README and table2.md report it.
    """
    hyd = paper_results[("pi-hydraulic", "BalArm-v0")]["per_episode"][0]
    fix = paper_results[("pi-fixed", "BalArmFixedMass-v0")]["per_episode"][0]
    assert hyd["fluid_moved_kg"] > 0.1            # the hydraulics act
    assert hyd["error_torque_settle_s"] > fix["error_torque_settle_s"]   # the paper's claim fails here
    assert hyd["rms_pitch"] < fix["rms_pitch"]                           # but pitch is lower


def test_controllers_predict_batches_like_single_observations():
    env = gym.make("BalArmRandom-v0")
    obs = np.stack([env.reset(seed=s)[0] for s in range(5)])
    for name in CONTROLLERS:
        if getattr(CONTROLLERS[name], "needs_env", False):   # mpc-oracle controls the one env it is bound to
            continue
        c = make_controller(name)
        batch, state = c.predict(obs)
        assert batch.shape == (5, 2) and batch.dtype == np.float32
        for i in range(5):
            single, _ = c.predict(obs[i])
            np.testing.assert_allclose(single, batch[i], rtol=1e-6, atol=1e-7)
        again, _ = c.predict(obs, state=state, episode_start=np.ones(5, bool))
        np.testing.assert_allclose(again, batch, rtol=1e-6, atol=1e-7)
    assert make_controller("pi-fixed", "BalArmFixedMass-v0").predict(obs[0])[0].shape == (1,)


def test_controller_errors():
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("lqr")
    with pytest.raises(TypeError, match="no gain"):
        make_controller("pi-fixed", ki=1.0)
    with pytest.raises(ValueError, match="observation"):
        make_controller("passive").predict(np.zeros(7))


def test_metrics_on_synthetic_trajectory():
    n = 1000
    t = 0.01 * np.arange(1, n + 1)
    k = np.arange(n)
    pitch = np.where(k < 500, 0.002, -0.001)       # first 5 s at +2 mrad, then -1 mrad
    bounce = 1e-5 * np.sin(2 * np.pi * t)
    t_arms = np.where(k < 300, 2.0, 0.1)           # above 0.5 N m until t = 3.00 s
    tau3 = np.full(n, 10.0)
    q3_rate = np.where(k < 200, 0.5, -0.5)
    fluid = 5.0 - 0.1 * np.minimum(t, 1.0)        # 0.1 kg out over the first second
    trace = dict(reward=-np.ones(n), pitch=pitch, bounce=bounce, t_arms=t_arms, tau3=tau3, q3_rate=q3_rate,
                 fluid_mass=fluid, time=t, t_arms0=-6.0, fluid0=5.0, failed=False)
    m = episode_metrics(trace)
    assert set(m) == set(METRICS)
    assert m["return"] == -1000
    assert m["rms_pitch"] == pytest.approx(np.sqrt(0.5 * 0.002 ** 2 + 0.5 * 0.001 ** 2))
    assert m["max_abs_pitch"] == 0.002
    assert m["rms_bounce"] == pytest.approx(1e-5 / np.sqrt(2), rel=1e-3)
    assert m["max_abs_bounce"] == pytest.approx(1e-5, rel=1e-4)
    assert m["initial_error_torque"] == -6.0
    assert m["error_torque_settle_s"] == pytest.approx(3.0)
    assert m["comp_energy_j"] == pytest.approx(10 * 0.5 * 10.0)
    assert m["fluid_moved_kg"] == pytest.approx(0.1)
    assert m["failures"] == 0


def test_harness_json_layout(tmp_path):
    out = tmp_path / "r.json"
    rc = subprocess.run([sys.executable, "-m", "balarm_env.cli", "evaluate", "--policy", "passive", "--env",
                         "BalArmRandom-v0", "--episodes", "2", "--seed", "7", "--json", str(out)],
                        capture_output=True, text=True)
    assert rc.returncode == 0, rc.stderr
    assert "rms_pitch" in rc.stdout
    data = json.loads(out.read_text())
    assert {"policy", "env", "episodes", "seed", "aggregate", "per_episode"} <= set(data)
    assert set(data["aggregate"]) == set(METRICS)
    assert [e["seed"] for e in data["per_episode"]] == [7, 8]
    m = np.array([e["rms_pitch"] for e in data["per_episode"]])
    assert data["aggregate"]["rms_pitch"]["mean"] == pytest.approx(m.mean())
    assert data["aggregate"]["rms_pitch"]["std"] == pytest.approx(m.std())


@pytest.mark.parametrize("args,message", [
    (["--policy", "no/such/model.zip"], "unknown policy"),
    (["--policy", "passive", "--env", "CartPole-v9"], "unknown env id"),
    (["--policy", "passive", "--env-kwargs", "{bad json"], "not valid JSON"),
    (["--policy", "passive", "--env-kwargs", "[1, 2]"], "JSON object"),
    (["--policy", "passive", "--env-kwargs", '{"pitch_limt": 1}'], "pitch_limt"),
])
def test_evaluate_cli_errors(args, message):
    rc = subprocess.run([sys.executable, "-m", "balarm_env.cli", "evaluate", "--episodes", "1", *args],
                        capture_output=True, text=True)
    assert rc.returncode == 2
    assert message in rc.stderr


def test_resolve_policy_unknown():
    with pytest.raises(ValueError, match="unknown policy"):
        resolve_policy("nothing-here", "BalArm-v0")


def test_reproduce_end_to_end(tmp_path):
    from balarm_env.reproduce import main
    assert main(["--out", str(tmp_path)]) == 0
    expected = ["table2.md", "table2.json", "fig10_torques.png", "fig11_tip_mass.png", "fig12_error_torque.png",
                "fig13_bounce_varying.png", "fig14_bounce_fixed.png", "fig15_pitch_varying.png",
                "fig16_pitch_fixed.png", "reproduce_overview.png"]
    for f in expected:
        assert (tmp_path / f).stat().st_size > 500, f
    t = json.loads((tmp_path / "table2.json").read_text())
    assert t["rows"]["initial_error_torque"]["varying"] == pytest.approx(6.08, rel=0.01)
    assert "paper" in (tmp_path / "table2.md").read_text()

"""Baseline controllers, the evaluation harness and the paper's study."""
from __future__ import annotations

import json
import subprocess
import sys
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest

import balarm_env  # noqa: F401
from agents.policy import resolve_policy
from balarm_env.evaluation import METRICS, episode_metrics, evaluate
from baselines import CONTROLLERS, make_controller, tuned_gains


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_each_controller_keeps_base_within_limits_on_paper_scenario(paper_run, name):
    r = paper_run(name)
    m = r["per_episode"][0]
    assert m["failures"] == 0
    assert m["max_abs_pitch"] < 0.5 * 0.05
    assert len(r["traces"][0]["pitch"]) == 1000   # the whole episode ran


def test_pi_fixed_same_on_fixed_mass_env(paper_run):
    a = paper_run("pi-fixed")["per_episode"][0]
    b = paper_run("pi-fixed", "BalArmFixedMass-v0")["per_episode"][0]
    assert a["rms_pitch"] == pytest.approx(b["rms_pitch"], rel=1e-12)
    assert b["fluid_moved_kg"] == 0.0


def test_pi_hydraulic_against_pi_fixed_settling(paper_run):
    """The paper: varying the tip mass settles the error torque sooner (3 s against 8.5 s).

    Measured on the corrected model, with both controllers' gains tuned for RMS pitch, the opposite holds:
    the bang-bang valves keep cycling around the deadband, so |T_arms| keeps crossing 0.5 N m until the
    end (settling time 10 s) while pi-fixed settles in about 4.7 s. The hydraulics do lower the RMS pitch.
    This test pins that measured behaviour; README and table2.md report it.
    """
    hyd = paper_run("pi-hydraulic")["per_episode"][0]
    fix = paper_run("pi-fixed", "BalArmFixedMass-v0")["per_episode"][0]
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


def test_classical_controllers_default_gains_are_frozen():
    """Each classical controller's gains are a frozen dataclass and its ``defaults`` their read-only
    mapping: neither changes in place, and a controller made with other gains leaves them as they were."""
    import dataclasses

    from baselines import controllers as C
    pairs = [(C.Passive, C.PassiveGains), (C.PIFixed, C.PIFixedGains), (C.PIHydraulic, C.PIHydraulicGains),
             (C.PIHydraulicFiltered, C.PIHydraulicFilteredGains), (C.ModelBased, C.ModelBasedGains)]
    for cls, gains_cls in pairs:
        assert cls.gains_class is gains_cls and CONTROLLERS[cls.name] is cls
        assert dict(cls.defaults) == dataclasses.asdict(gains_cls())
        first = gains_cls.names()[0]
        with pytest.raises(TypeError):
            cls.defaults[first] = 1.0
        with pytest.raises(TypeError):
            del cls.defaults[first]
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(gains_cls(), first, 1.0)
    # the defaults as they were when they were class-level dicts, in the same order (self.gains keeps it)
    assert list(C.PIHydraulicFiltered.defaults.items()) == [("kp", 400.0), ("kd", 40.0), ("kp_t", 0.01),
                                                            ("ki_t", 0.02), ("deadband", 0.5), ("cutoff_hz", 0.5)]
    assert dict(C.Passive.defaults) == {"kp": 400.0, "kd": 40.0}
    assert C.ModelBased.defaults["torque_weight"] == C.ModelBased.defaults["valve_weight"] == 0.01
    c = make_controller("pi-fixed", kp=123.0)
    c.gains["kd"] = np.asarray(1.0)
    assert C.PIFixed.defaults["kp"] == 400.0 and C.PIFixed.defaults["kd"] == 40.0
    assert make_controller("pi-fixed").gains.keys() == C.PIFixed.defaults.keys()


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
    rc = subprocess.run([sys.executable, "-m", "agents.cli", "evaluate", "--policy", "passive", "--env",
                         "BalArmRandom-v0", "--episodes", "2", "--seed", "7", "--json", str(out)],
                        capture_output=True, text=True, timeout=300)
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
    rc = subprocess.run([sys.executable, "-m", "agents.cli", "evaluate", "--episodes", "1", *args],
                        capture_output=True, text=True, timeout=300)
    assert rc.returncode == 2
    assert message in rc.stderr


def test_resolve_policy_unknown():
    with pytest.raises(ValueError, match="unknown policy"):
        resolve_policy("nothing-here", "BalArm-v0")


def test_reproduce_end_to_end(tmp_path):
    from baselines.reproduce import main
    assert main(["--out", str(tmp_path)]) == 0
    expected = ["table2.md", "table2.json", "fig10_torques.png", "fig11_tip_mass.png", "fig12_error_torque.png",
                "fig13_bounce_varying.png", "fig14_bounce_fixed.png", "fig15_pitch_varying.png",
                "fig16_pitch_fixed.png", "reproduce_overview.png", "reproduce_overview_tuned.png",
                "limit_cycle.png"]
    for f in expected:
        assert (tmp_path / f).stat().st_size > 500, f
    t = json.loads((tmp_path / "table2.json").read_text())
    for name in ("same_gain", "separately_tuned"):
        assert t[name]["rows"]["initial_error_torque"]["varying"] == pytest.approx(6.08, rel=0.01)
        for key, row in t[name]["rows"].items():      # every verdict is the one the numbers give
            if row["verdict"] is not None:
                want = "equal" if row["varying"] == pytest.approx(row["fixed"], rel=1e-9) else \
                    ("holds" if row["varying"] < row["fixed"] else "fails")
                assert row["verdict"] == want, (name, key)
    # the same-gain comparison: identical PI gains in both cases, the recorded ones, only the valves differ
    same = t["same_gain"]
    fixed, varying = same["gains"]["fixed"], same["gains"]["varying"]
    assert same["policies"] == {"fixed": "pi-fixed", "varying": "pi-hydraulic"}
    assert set(varying) - set(fixed) == {"deadband"}
    assert {k: varying[k] for k in fixed} == fixed
    recorded = tuned_gains("paper-comparison")
    assert fixed == {k: recorded[k] for k in ("kp", "kd", "kp_t", "ki_t")}
    assert varying["deadband"] == recorded["deadband"]
    assert same["pi_gains_identical"]
    # the separately tuned comparison keeps each controller's own tuned gains
    assert t["separately_tuned"]["gains"]["fixed"] == {**CONTROLLERS["pi-fixed"].defaults, **tuned_gains("pi-fixed")}
    logic = t["valve_logic"]
    assert {k: logic["gains"]["filtered"][k] for k in fixed} == logic["gains"]["fixed"]
    assert 1.4 < t["pitch_oscillation_hz"] < 2.0      # the closed-loop pitch oscillation the valves chase
    md = (tmp_path / "table2.md").read_text()
    assert "paper" in md and "verdict" in md


# ---- issue 13: the paper's comparison with one PI, --policy-kwargs, the low-passed valve logic ----

def _cli_evaluate(*args):
    return subprocess.run([sys.executable, "-m", "agents.cli", "evaluate", "--episodes", "1", *args],
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("kwargs,message", [
    ('{"ki": 1.0}', "controller 'pi-hydraulic' (PIHydraulic) has no gain(s) ['ki']; its gains: deadband, kd, "
                    "ki_t, kp, kp_t"),
    ('{kp: 100', "--policy-kwargs is not valid JSON"),
    ('{"kp": NaN}', "gain kp of controller 'pi-hydraulic' (PIHydraulic) must be finite"),
    ('{"kp": "stiff"}', "gain kp must be a number"),
    ('{"kp": true}', "gain kp of controller 'pi-hydraulic' (PIHydraulic) must be a number, got True"),
    ('[100, 20]', "must be a JSON object"),
])
def test_evaluate_policy_kwargs_errors(kwargs, message):
    rc = _cli_evaluate("--policy", "pi-hydraulic", "--policy-kwargs", kwargs)
    assert rc.returncode == 2
    lines = rc.stderr.strip().splitlines()
    assert len(lines) == 1, rc.stderr
    assert message in lines[0]


def test_policy_kwargs_take_a_switch_as_true_or_false():
    from agents.cli import policy_kwargs
    pol = resolve_policy("mpc-oracle", "BalArm-v0", gains=policy_kwargs('{"push_preview": false, "horizon": 20}'))
    assert pol.config.push_preview is False and pol.config.horizon == 20
    with pytest.raises(ValueError, match="MPC horizon must be a real number"):
        resolve_policy("mpc-oracle", "BalArm-v0", gains=policy_kwargs('{"horizon": true}'))


def test_policy_kwargs_rejected_for_a_saved_agent():
    with pytest.raises(ValueError, match="apply only to a controller"):
        resolve_policy("agents/trained", "BalArm-v0", gains={"kp": 1.0})


def test_controller_gain_errors_name_the_controller():
    with pytest.raises(ValueError, match=r"gain deadband of controller 'pi-hydraulic'.*finite"):
        make_controller("pi-hydraulic", deadband=float("nan"))
    with pytest.raises(TypeError, match=r"'pi-hydraulic-lp'.*cutoff_hz"):
        make_controller("pi-hydraulic-lp", cutof_hz=1.0)


def _settle_s(trace, threshold=0.5):
    """The README's settling time, computed here from a trace: the time |T_arms| was last above 0.5 N m."""
    over = np.flatnonzero(np.abs(np.asarray(trace["t_arms"])) > threshold)
    return float(np.asarray(trace["time"])[over[-1]]) if len(over) else 0.0


# Regression pins: settling times the code gave for the PI rows on the paper's scenario (soft PI with
# the hydraulics 5.70 s; stiff PI 10.0 s with them, i.e. never within the episode, and 7.60 s on the fixed
# mass). Each test that pins one also recomputes it from an episode's trace by _settle_s.
PIN_SOFT_HYDRAULIC_SETTLE_S, PIN_STIFF_HYDRAULIC_SETTLE_S, PIN_STIFF_FIXED_SETTLE_S = 5.70, 10.0, 7.60


def test_evaluate_policy_kwargs_override_gains(tmp_path):
    """The issue's soft PI row, rerun by hand: 5.70 s (a regression pin) with the hydraulics on the paper's
    scenario, through the CLI, and the same from the trace of a harness episode with those gains."""
    out = tmp_path / "r.json"
    gains = {"kp": 100, "kd": 20, "kp_t": 0, "ki_t": 0.01, "deadband": 0.5}
    rc = _cli_evaluate("--policy", "pi-hydraulic", "--policy-kwargs", json.dumps(gains), "--json", str(out))
    assert rc.returncode == 0, rc.stderr
    data = json.loads(out.read_text())
    assert data["policy_kwargs"] == gains
    assert data["per_episode"][0]["error_torque_settle_s"] == pytest.approx(PIN_SOFT_HYDRAULIC_SETTLE_S)
    from balarm_env.evaluation import run_episode
    env = gym.make("BalArm-v0")
    trace = run_episode(env, make_controller("pi-hydraulic", env, **gains), seed=0)
    assert _settle_s(trace) == pytest.approx(data["per_episode"][0]["error_torque_settle_s"], abs=1e-9)


def test_lowpass_passes_slow_drift_and_rejects_the_pitch_oscillation():
    from baselines.controllers import lowpass
    dt, fc = 0.01, 0.5
    t = dt * np.arange(1000)
    drift = -6.0 + 0.6 * t                                  # a slow drift of the imbalance [N m]
    osc = np.sin(2 * np.pi * 2.3 * t)                        # ±1 N m at the base's pitch mode
    assert lowpass(np.full(500, -6.0), fc, dt) == pytest.approx(-6.0, abs=1e-12)   # starts at rest, DC gain 1
    y = lowpass(drift + osc, fc, dt)
    late = t > 4.0
    lag = 2 ** 0.5 / (2 * np.pi * fc)                        # a 2nd-order Butterworth's ramp lag [s]
    residual = y[late] - (drift[late] - 0.6 * lag)
    assert np.abs(residual).max() < 0.08                    # the 2.3 Hz oscillation is cut ~20-fold
    assert np.abs(lowpass(osc, fc, dt)[late]).max() < 0.06
    closed_loop = np.sin(2 * np.pi * 1.6 * t)               # the limit cycle's frequency in closed loop
    assert np.abs(lowpass(closed_loop, fc, dt)[late]).max() < 0.12
    slow = np.sin(2 * np.pi * 0.05 * t)
    assert np.abs(lowpass(slow, fc, dt)[late]).max() == pytest.approx(1.0, abs=0.02)   # passes 0.05 Hz


def test_lowpassed_valve_logic_ignores_an_oscillating_error_torque():
    """The paper's logic opens its valves on a ±1 N m, 2.3 Hz error torque; the low-passed one does not,
    and it charges on a slow negative imbalance."""
    from balarm_env.envs.observation import OBS_INDEX, OBS_SCALES
    env = gym.make("BalArm-v0")
    obs0, _ = env.reset(seed=0)
    env.close()
    i = OBS_INDEX["error_torque"]
    paper, filt = make_controller("pi-hydraulic", deadband=0.5), make_controller("pi-hydraulic-lp", deadband=0.5)

    def valves(ctrl, signal):
        obs = np.repeat(obs0[None], len(signal), axis=0)
        obs[:, i] = signal / OBS_SCALES[i]
        state, out = None, []
        for o in obs:
            a, state = ctrl.predict(o, state)
            out.append(a[1])
        return np.array(out)

    t = 0.01 * np.arange(400)
    osc = np.sin(2 * np.pi * 2.3 * t)
    assert np.abs(valves(paper, osc)).max() == 1.0
    assert np.abs(valves(filt, osc)).max() == 0.0
    slow = -2.0 * np.minimum(t, 1.0)                        # a slow imbalance down to -2 N m
    assert valves(filt, slow)[-1] == 1.0                    # charge the bellows


def test_fixed_mass_env_is_balarm_with_the_valves_closed():
    """The same-gain comparison's fixed case: BalArmFixedMass-v0 and BalArm-v0 with the valves closed give
    the same episode, step for step."""
    from balarm_env.evaluation import run_episode
    gains = {"kp": 100.0, "kd": 20.0, "kp_t": 0.0, "ki_t": 0.01}
    traces = []
    for env_id in ("BalArmFixedMass-v0", "BalArm-v0"):
        env = gym.make(env_id)
        traces.append(run_episode(env, make_controller("pi-fixed", env, **gains), seed=0))
        env.close()
    a, b = traces
    for k in ("pitch", "bounce", "t_arms", "q3", "tau3", "fluid_mass"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_batched_paper_runs_match_the_harness():
    from balarm_env.evaluation import run_episode
    from baselines.controllers import PIHydraulic
    from baselines.sensitivity import paper_batch
    gains = {"kp": [100.0, 800.0], "kd": [20.0, 160.0], "kp_t": 0.0, "ki_t": 0.01, "deadband": 0.5}
    batch = paper_batch(PIHydraulic, gains)
    np.testing.assert_allclose(batch["settle_s"], [PIN_SOFT_HYDRAULIC_SETTLE_S, PIN_STIFF_HYDRAULIC_SETTLE_S])
    env = gym.make("BalArm-v0")
    trace = run_episode(env, make_controller("pi-hydraulic", env, kp=800.0, kd=160.0, kp_t=0.0, ki_t=0.01,
                                             deadband=0.5), seed=0)
    m = episode_metrics(trace)
    env.close()
    assert batch["settle_s"][1] == pytest.approx(m["error_torque_settle_s"], abs=1e-9)
    assert batch["settle_s"][1] == pytest.approx(_settle_s(trace), abs=1e-9)     # never settles: the last step
    assert abs(trace["t_arms"][-1]) > 0.5
    assert batch["rms_pitch"][1] == pytest.approx(m["rms_pitch"], rel=1e-12)
    assert batch["fluid_moved_kg"][1] == pytest.approx(m["fluid_moved_kg"], rel=1e-9)


def test_verdicts():
    from baselines.sensitivity import verdict
    assert verdict(3.0, 8.5) == "holds"
    assert verdict(10.0, 4.65) == "fails"
    assert verdict(6.08, 6.08) == "equal"


def test_sensitivity_sweep_small_grid(tmp_path):
    """The sweep, its summary and its figures on a 2 x 2 grid (the full one is `reproduce --sensitivity`)."""
    from baselines import sensitivity as S
    grid = {"kp": [100.0, 800.0], "kd": [20.0, 160.0], "kp_t": [0.0], "ki_t": [0.01]}
    res = S.sweep(grid, deadbands=[0.5, 1.0], cutoffs=(0.5,))
    assert len(res["fixed"]["settle_s"]) == 4 and np.shape(res["hydraulic"]["settle_s"]) == (2, 4)
    i = next(k for k in range(4) if (res["pi"]["kp"][k], res["pi"]["kd"][k]) == (800.0, 160.0))
    assert res["fixed"]["settle_s"][i] == pytest.approx(PIN_STIFF_FIXED_SETTLE_S)        # regression pins
    assert res["hydraulic"]["settle_s"][0][i] == pytest.approx(PIN_STIFF_HYDRAULIC_SETTLE_S)
    from balarm_env.evaluation import run_episode  # the fixed case by the plain harness
    env = gym.make("BalArmFixedMass-v0")
    trace = run_episode(env, make_controller("pi-fixed", env, kp=800.0, kd=160.0, kp_t=0.0, ki_t=0.01), seed=0)
    assert res["fixed"]["settle_s"][i] == pytest.approx(_settle_s(trace), abs=1e-9)
    s = S.summarize(res)["hydraulic"]["0.5"]
    for m in S.CLAIM_METRICS:
        assert sum(s[m].values()) == s["both_ran"]
    best = S.choose_same_gain(res["fixed"])
    assert res["fixed"]["failures"][best] == 0
    assert res["fixed"]["settle_s"][best] == min(x for x, f in zip(res["fixed"]["settle_s"], res["fixed"]["failures"])
                                                 if not f)
    anchor = {"kp": 100.0, "kd": 20.0, "kp_t": 0.0, "ki_t": 0.01}
    paths = S.figures(res, {"soft": anchor}, tmp_path)
    assert all(p.stat().st_size > 1000 for p in paths)
    assert "sooner" in S.summary_markdown(S.summarize(res))


def test_harness_applies_the_policys_observation_keywords_and_times_decisions():
    class Wide:
        observation_kwargs: ClassVar[dict] = {"observe_action": True}

        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            assert obs.shape == (26,)          # the env was made with observe_action=True
            return np.array([-obs[25] * 0.0 + 0.1, 0.0], np.float32), None

    res = evaluate(Wide(), "BalArmRandom-v0", 1, 0)
    assert res["us_per_action"] > 0 and res["env_kwargs"] == {}
    with pytest.raises(ValueError, match="observe_action=True"):
        evaluate(Wide(), "BalArmRandom-v0", 1, 0, env_kwargs={"observe_action": False})

"""``limit``, the non-causal optimum of an episode: its return is its optimised cost's negative (its model is
the env's, step for step), never below its warm start (``mpc-oracle``) nor below any controller's on the
same episode, with or without a delay and a road. Short episodes (200 steps)."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import balarm_env  # noqa: F401
from balarm_env.evaluation import episode_metrics, run_episode
from baselines import make_controller

STEPS = 200


def _episode(name, env_id="BalArmRandom-v0", seed=3, **env_kw):
    env = gym.make(env_id, max_episode_steps=STEPS, **env_kw)
    pol = make_controller(name, env)
    tr = run_episode(env, pol, seed)
    env.close()
    return episode_metrics(tr), pol


@pytest.mark.parametrize("env_kw", [{}, {"action_delay": 2}, {"road_class": "B", "speed": 0.5}],
                         ids=["ideal", "delay", "road"])
def test_limit_is_the_floor_of_the_return(env_kw):
    lim, pol = _episode("limit", **env_kw)
    plan = pol.last_plan
    assert lim["failures"] == 0
    assert lim["return"] == pytest.approx(plan["expected_return"], rel=1e-9)   # the model is the env's
    assert lim["return"] >= plan["warm_start_return"] - 1e-9 * abs(plan["warm_start_return"])
    for other in ("mpc-oracle", "pi-hydraulic", "passive"):
        m, _ = _episode(other, **env_kw)
        assert lim["return"] >= m["return"], (other, lim["return"], m["return"])
    # the iterations improved the warm start (it is not the oracle replayed)
    assert plan["expected_return"] > plan["warm_start_return"]


def test_limit_runs_through_the_harness_and_refuses_bad_options():
    from agents.policy import resolve_policy
    assert resolve_policy("limit", "BalArm-v0").name == "limit"
    for kw, word in [({"iterations": 0}, "iterations"), ({"tolerance": -1.0}, "tolerance"),
                     ({"warm_start": {"horizon": -3}}, "horizon"), ({"warm_start": 3}, "warm_start")]:
        with pytest.raises(ValueError, match=word) as err:
            make_controller("limit", "BalArm-v0", **kw)
        assert "\n" not in str(err.value)
    with pytest.raises(TypeError):
        make_controller("limit", "BalArm-v0", horizon=5)
    pol = make_controller("limit", "BalArm-v0")
    with pytest.raises(RuntimeError, match="bind"):
        pol.predict(np.zeros(24, np.float32))
    env = gym.make("BalArm-v0", max_episode_steps=-1)
    pol.bind(env)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="time limit"):
        pol.predict(np.zeros(24, np.float32))


def test_the_benchmark_scores_every_policy_against_limit_on_its_seeds():
    """RMS pitch over limit's and D4RL's normalised score, on limit's seeds only (a policy with more
    episodes is cut to them), computed here by hand from the per-episode numbers."""
    from agents.benchmark import against_limit, limit_table

    def res(name, returns, rms):
        return {"env": "BalArmRandom-v0", "policy": name,
                "per_episode": [{"seed": k, "return": r, "rms_pitch": p} for k, (r, p) in enumerate(zip(returns, rms))]}
    results = [res("passive", [-10.0, -20.0, -99.0], [4.0, 6.0, 9.0]), res("limit", [-2.0, -4.0], [1.0, 2.0]),
               res("pi-hydraulic", [-6.0, -10.0, -50.0], [2.0, 4.0, 9.0])]
    vs = against_limit(results)
    pi = vs[("BalArmRandom-v0", "pi-hydraulic")]
    assert pi["episodes"] == 2
    assert pi["normalised_score"] == pytest.approx(100 * (-8.0 - -15.0) / (-3.0 - -15.0))
    assert pi["rms_pitch_vs_limit"] == pytest.approx(3.0 / 1.5)
    assert vs[("BalArmRandom-v0", "limit")]["normalised_score"] == pytest.approx(100.0)
    assert vs[("BalArmRandom-v0", "passive")]["normalised_score"] == pytest.approx(0.0)
    assert "| pi-hydraulic | 2.00 | 58.3 |" in limit_table(results)


@pytest.mark.slow
def test_the_benchmark_runs_on_rough_with_the_mpcs_and_limit(tmp_path):
    """One held-out Rough task through the benchmark's own run and write (every baseline; limit is not run
    there: pushes and the torque lag are outside its model), and limit on one random task."""
    from agents.benchmark import run, write
    res = run({"BalArmRough-v0": 1, "BalArmRandom-v0": 1}, include_agents=False)
    rough = {r["policy"] for r in res if r["env"] == "BalArmRough-v0"}
    assert rough >= {"passive", "pi-hydraulic", "mpc", "mpc-oracle"} and "limit" not in rough
    md = write(res, tmp_path)
    assert "Against `limit` on BalArmRandom-v0 (1 seeds)" in md and "mpc on BalArmRough-v0" in md
    for f in ("benchmark.md", "benchmark.json", "benchmark.png"):
        assert (tmp_path / f).stat().st_size > 100

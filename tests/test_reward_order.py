"""The v1 reward orders episodes: no failing episode scores above a surviving one of the same task.

A failure in v1 costs ``failure_penalty`` plus ``failure_horizon`` (1000, the time limit) steps at the bound of
a step's cost, its bounce term capped at ``bounce_cap`` (5 mm); v0 keeps ``failure_penalty`` alone and no cap,
bit for bit."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import balarm_env
from balarm_env.evaluation import run_episode
from baselines import make_controller


def _fastest_crash(env, seed):
    """The better return of full torque either way, every step (each fails within tens of steps)."""
    out = []
    for a0 in (1.0, -1.0):
        env.reset(seed=seed)
        ret, steps = 0.0, 0
        while True:
            a = np.array([a0, 0.0][:env.action_space.shape[0]], dtype=np.float32)
            _, r, te, tr, _ = env.step(a)
            ret, steps = ret + r, steps + 1
            if te or tr:
                break
        assert te and steps < 200, (seed, a0, steps)   # it crashed, and fast
        out.append(ret)
    return max(out)


@pytest.mark.slow
@pytest.mark.parametrize("env_id, tasks", [("BalArmRandom-v1", 50), ("BalArmRough-v1", 30), ("BalArm-v1", 1)])
def test_the_fastest_crash_scores_below_every_surviving_episode(env_id, tasks):
    """On many tasks: below the passive arm's and pi-hydraulic's episodes, and below -1000 x the step bound,
    the least that any surviving episode can return; their bounce stays inside the cap (so their returns
    are v0's)."""
    env = gym.make(env_id)
    bound = env.unwrapped.config.step_cost_bound
    assert bound == pytest.approx(625.02 + 6250)
    compared = 0
    for seed in range(tasks):
        crash = _fastest_crash(env, seed)
        assert crash < -1000 * bound, (seed, crash)
        for name in ("passive", "pi-hydraulic"):
            trace = run_episode(env, make_controller(name, env), seed=seed)
            if trace["failed"]:   # (then both fail: nothing to order)
                continue
            assert len(trace["reward"]) == 1000
            survived = float(np.sum(trace["reward"]))
            assert np.max(np.abs(trace["bounce"])) < balarm_env.BOUNCE_CAP
            assert survived > -1000 * bound
            assert crash < survived, (seed, name, crash, survived)
            compared += 1
    assert compared >= tasks   # most episodes survived: the comparison was made, not skipped


def test_v1_is_v0_but_for_the_failure_step():
    """The same actions give the same observations, infos and rewards bit for bit in v0 and v1, except the
    failing step's failure part, which v1 raises by exactly 1000 step bounds, and steps whose bounce is past
    the cap (here only while the base tips over)."""
    v0, v1 = gym.make("BalArmRandom-v0"), gym.make("BalArmRandom-v1")
    assert v0.unwrapped.config.failure_horizon == 0 and v1.unwrapped.config.failure_horizon == 1000
    assert v0.unwrapped.config.bounce_cap is None and v1.unwrapped.config.bounce_cap == 5e-3
    rng = np.random.default_rng(0)
    for seed in (0, 4):
        o0, _ = v0.reset(seed=seed)
        o1, _ = v1.reset(seed=seed)
        assert np.array_equal(o0, o1)
        for k in range(1000):
            a = rng.uniform(-0.3, 0.1, 2).astype(np.float32) if k < 300 else np.array([1.0, 0.0], np.float32)
            o0, r0, te0, tr0, i0 = v0.step(a)
            o1, r1, te1, tr1, i1 = v1.step(a)
            assert np.array_equal(o0, o1) and (te0, tr0) == (te1, tr1)
            same = ("reward_failure", "reward_bounce")
            assert {k: v for k, v in i0.items() if k not in same} == {k: v for k, v in i1.items() if k not in same}
            if abs(i0["bounce"]) < balarm_env.BOUNCE_CAP:
                assert i1["reward_bounce"] == i0["reward_bounce"]
            else:
                assert i1["reward_bounce"] == -0.1 * (balarm_env.BOUNCE_CAP / 2e-5) ** 2 > i0["reward_bounce"]
            if te0:
                extra = 1000 * v1.unwrapped.config.step_cost_bound
                assert i1["reward_failure"] == i0["reward_failure"] - extra
                break
            assert r0 == r1 or abs(i0["bounce"]) >= balarm_env.BOUNCE_CAP
        assert te0, "the episode was meant to end by a failure"


def test_the_vector_env_charges_the_same_failure():
    env = gym.make_vec("BalArm-v1", 2, vectorization_mode="vector_entry_point")
    env.reset(seed=0)
    while True:
        _, r, te, _, _ = env.step(np.ones((2, 2), np.float32))
        if te.any():
            break
    assert r[0] < -1000 * 6875 and r[0] == r[1]


@pytest.mark.parametrize("bad", [-1, 1.5, True, "1000", 10**8])
def test_a_bad_failure_horizon_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="failure_horizon"):
        gym.make("BalArm-v1", failure_horizon=bad)


@pytest.mark.parametrize("bad", [0.0, -1e-3, float("nan"), "5e-3", True])
def test_a_bad_bounce_cap_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="bounce_cap"):
        gym.make("BalArm-v1", bounce_cap=bad)


def test_the_cap_bounds_the_bounce_term():
    """A cap below the episode's bounce: the term is w_b (cap/y_scale)^2 wherever |bounce| > cap, else unchanged."""
    env, ref = gym.make("BalArmRandom-v1", bounce_cap=1e-5), gym.make("BalArmRandom-v0")
    obs, _ = env.reset(seed=4)
    ref.reset(seed=4)
    passive, state = make_controller("passive", env), None
    capped = 0
    for k in range(300):
        a, state = passive.predict(obs, state=state, episode_start=np.array([k == 0]), deterministic=True)
        obs, _, _, _, i = env.step(a)
        _, _, _, _, i0 = ref.step(a)
        want = -0.1 * min((i0["bounce"] / 2e-5) ** 2, 0.25)
        assert i["reward_bounce"] == pytest.approx(want, rel=1e-12)
        capped += abs(i0["bounce"]) > 1e-5
    assert 0 < capped < 300


def test_every_id_has_both_versions():
    names = {i.rsplit("-", 1)[0] for i in balarm_env.ENV_IDS}
    assert set(balarm_env.ENV_IDS) == {f"{n}-{v}" for n in names for v in ("v0", "v1")}
    for i in balarm_env.V1_IDS:
        assert gym.spec(i).kwargs == {"failure_horizon": 1000, "bounce_cap": 5e-3, "random_streams": "per_condition",
                                      "split_bump_edges": True}
        assert gym.spec(i).max_episode_steps == 1000


def test_reward_log_scale_pays_each_step_c_log1p_its_cost():
    """The same actions: identical observations and terminations; each step pays c·ln(1 + k/c) of the plain
    v1 step's cost k, shared by the parts in proportion; the failure charges failure_horizon steps at the
    transformed bound (so the order of episodes holds, at a far smaller scale)."""
    plain, soft = gym.make("BalArmRandom-v1"), gym.make("BalArmRandom-v1", reward_log_scale=2.0)
    cfg = soft.unwrapped.config
    bound = cfg.step_cost_bound
    assert cfg.failure_cost == pytest.approx(100 + 1000 * 2.0 * np.log1p(bound / 2.0), rel=1e-14)
    assert cfg.failure_cost < plain.unwrapped.config.failure_cost / 400
    rng = np.random.default_rng(1)
    parts = ("reward_pitch", "reward_bounce", "reward_torque", "reward_valve")
    o0, _ = plain.reset(seed=2)
    o1, _ = soft.reset(seed=2)
    for k in range(1000):
        a = rng.uniform(-0.3, 0.1, 2).astype(np.float32) if k < 200 else np.array([1.0, 0.0], np.float32)
        o0, _, te0, _, i0 = plain.step(a)
        o1, r1, te1, _, i1 = soft.step(a)
        assert np.array_equal(o0, o1) and te0 == te1
        cost = -sum(i0[p] for p in parts)
        paid = 2.0 * np.log1p(cost / 2.0)
        assert -sum(i1[p] for p in parts) == pytest.approx(paid, rel=1e-12)
        for p in parts:   # each part keeps its share
            assert i1[p] == pytest.approx(i0[p] * paid / cost if cost > 0 else 0.0, rel=1e-12, abs=1e-300)
        if te0:
            assert i1["reward_failure"] == -cfg.failure_cost
            assert r1 == pytest.approx(-paid - cfg.failure_cost, rel=1e-12)
            break
        assert i1["reward_failure"] == 0.0 and r1 == pytest.approx(-paid, rel=1e-12)
    assert te0, "the episode was meant to end by a failure"


def test_reward_log_scale_keeps_the_fastest_crash_below_surviving_episodes():
    env = gym.make("BalArmRandom-v1", reward_log_scale=1.0)
    bound = env.unwrapped.config.paid(env.unwrapped.config.step_cost_bound)
    for seed in range(5):
        crash = _fastest_crash(env, seed)
        trace = run_episode(env, make_controller("pi-hydraulic", env), seed=seed)
        assert not trace["failed"]
        assert crash < -1000 * bound < float(np.sum(trace["reward"])), seed


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), "1", True])
def test_a_bad_reward_log_scale_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="reward_log_scale"):
        gym.make("BalArm-v1", reward_log_scale=bad)

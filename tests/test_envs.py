"""Environment tests over every registered id (Gymnasium's and SB3's checkers, determinism, pickling...)."""
from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import balarm_env
import independent as ind
from balarm_env.envs import FAILURES
from balarm_env.physics import MotionPlan

IDS = balarm_env.V1_IDS


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env_no_warnings(env_id):
    from gymnasium.utils.env_checker import check_env
    env = gym.make(env_id).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)


@pytest.mark.parametrize("env_id", IDS)
def test_sb3_check_env_no_warnings(env_id):
    from stable_baselines3.common.env_checker import check_env
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, warn=True)


def test_random_env_seeds_change_the_task():
    env = gym.make("BalArmRandom-v0")
    o1, _ = env.reset(seed=1)
    o2, _ = env.reset(seed=2)
    assert not np.array_equal(o1, o2)


# determinism and pickling: tests/test_clients.py (Gymnasium's check_environments_match, pickle and deepcopy)


@pytest.mark.slow
@pytest.mark.parametrize("env_id", IDS)
def test_random_steps_stay_finite_and_inside_space(env_id):
    env = gym.make(env_id)
    space = env.observation_space
    for seed in range(50):
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        assert space.contains(obs)
        for _ in range(1000):
            obs, r, te, tr, _ = env.step(env.action_space.sample())
            assert np.isfinite(obs).all() and np.isfinite(r)
            assert space.contains(obs), obs
            if te or tr:
                obs, _ = env.reset()


@pytest.mark.parametrize("env_id", IDS)
def test_reward_is_sum_of_parts(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    parts = balarm_env.envs.REWARD_PARTS
    saw_failure = False
    for k in range(300):
        a = np.full(env.action_space.shape, 0.3 if k < 150 else 1.0, np.float32)
        _, r, te, _tr, info = env.step(a)
        assert r == sum(info[p] for p in parts)
        assert all(info[p] <= 0 for p in parts)
        if te:
            saw_failure = True
            assert info["failure_code"] == 1 and FAILURES[1] == "pitch_limit"
            assert info["reward_failure"] == -env.unwrapped.config.failure_cost
            break
    assert saw_failure


def test_passive_penalty_is_order_one():
    env = gym.make("BalArm-v0")
    _, _info = env.reset(seed=0)
    hold = env.unwrapped._engine.act[0, 0]
    _, r, *_ = env.step(np.array([hold, 0.0], np.float32))
    assert 0.3 < -r < 3.0


def test_non_finite_state_never_reaches_observation_or_reward():
    env = gym.make("BalArm-v0")
    obs0, _ = env.reset(seed=0)
    env.unwrapped._engine.X[0, 1] = np.nan
    obs, r, te, _tr, info = env.step(np.zeros(2, np.float32))
    assert te and FAILURES[info["failure_code"]] == "non_finite"
    assert np.isfinite(obs).all() and np.array_equal(obs, obs0)
    assert r == -env.unwrapped.config.failure_cost


def test_info_carries_physical_quantities():
    env = gym.make("BalArm-v0")
    _, info = env.reset(seed=0)
    for key in ("pitch", "bounce", "t_arms", "t_main", "t_comp", "fluid_mass", "valve_opening", "tau3",
                "tau1", "tau2"):
        assert key in info
    assert info["t_arms"] == pytest.approx(info["t_main"] + info["t_comp"])
    assert info["fluid_mass"] == 5.0 and info["bounce"] == 0.0
    _, _, _, _, info = env.step(np.array([0.5, 1.0], np.float32))
    assert info["tau3"] == pytest.approx(40.0)
    assert info["valve_opening"] > 0


def test_bang_bang_valve_mode():
    env = gym.make("BalArm-v0", valve_mode="bang_bang", params={"valve_tau": 0.0})
    env.reset(seed=0)
    hold = env.unwrapped._engine.act[0, 0]
    _, _, _, _, info = env.step(np.array([hold, 0.2], np.float32))
    assert info["valve_opening"] == 0.0
    _, _, _, _, info = env.step(np.array([hold, 0.5], np.float32))
    assert info["valve_opening"] == 1.0 and info["reward_valve"] == -0.01


def test_fixed_mass_env_keeps_tip_mass():
    env = gym.make("BalArmFixedMass-v0")
    env.reset(seed=0)
    for _ in range(200):
        _, _, te, _, info = env.step(np.array([-0.2], np.float32))
        assert info["fluid_mass"] == 5.0 and info["reward_valve"] == 0.0
        if te:
            break


def test_random_tasks_are_balanceable_and_options_fix_them():
    env = gym.make("BalArmRandom-v0")
    for seed in range(30):
        env.reset(seed=seed)
        task = env.unwrapped.task
        assert 0 <= task.params.payload_mass <= 15
        assert 2 <= task.fluid_start <= 6
        assert 0.8 * 40e3 <= task.params.spring_k1 <= 1.2 * 40e3
        assert 0.8 * 40e3 <= task.params.spring_k2 <= 1.2 * 40e3
        # by the direct static-moment computation, not the sampler's own check (tests/test_tasks.py)
        q = task.plan.sample(np.arange(0.0, max(10.0, task.plan.end_time) + 1e-9, 0.05))
        assert ind.balance_margin_ref(task.params, q[:, 0], q[:, 1]) >= 0
    plan = {"times": [0, 1, 3], "q1": [0.2, 0.2, 0.4], "q2": [-1.0, -1.2, -1.2]}
    env.reset(seed=0, options={"payload_mass": 4.0, "fluid_start": 3.0, "stiffness_scale": 1.1, "plan": plan})
    task = env.unwrapped.task
    assert task.params.payload_mass == 4.0 and task.fluid_start == 3.0
    assert task.params.spring_k1 == pytest.approx(44e3)
    assert task.plan == MotionPlan.from_waypoints(plan["times"], plan["q1"], plan["q2"])


def test_action_clipping():
    e1, e2 = gym.make("BalArm-v0"), gym.make("BalArm-v0")
    e1.reset(seed=0)
    e2.reset(seed=0)
    o1 = e1.step(np.array([5.0, -3.0], np.float32))[0]
    o2 = e2.step(np.array([1.0, -1.0], np.float32))[0]
    assert np.array_equal(o1, o2)


def test_bad_input_errors():
    env = gym.make("BalArm-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0.0], np.float32))
    with pytest.raises(ValueError, match="infinite"):
        env.step(np.array([0.0, np.inf], np.float32))
    with pytest.raises(TypeError):
        gym.make("BalArm-v0", pitch_weigth=1.0)
    with pytest.raises(TypeError):
        gym.make("BalArmRandom-v0", task_ranges={"payload": (0, 1)})
    with pytest.raises(ValueError, match="pitch_limit"):
        gym.make("BalArm-v0", pitch_limit=-1.0)
    with pytest.raises(ValueError, match="link1_mass"):
        gym.make("BalArm-v0", params={"link1_mass": -2.0})
    with pytest.raises(ValueError, match="valve_mode"):
        gym.make("BalArm-v0", valve_mode="open")
    with pytest.raises(ValueError, match="render_mode"):
        balarm_env.envs.BalArmEnv(render_mode="ascii")
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"payload": 3})
    with pytest.raises(ValueError, match="fluid_start"):
        env.reset(options={"fluid_start": 9.0})
    with pytest.raises(ValueError, match="unknown reset option"):
        gym.make("BalArmFixedMass-v0").reset(options={"fluid_start": 3.0})


def test_render_rgb_array_headless(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = gym.make("BalArm-v0", render_mode="rgb_array")
    env.reset(seed=0)
    f0 = env.render()
    for _ in range(30):
        env.step(np.array([-0.5, -1.0], np.float32))
    f1 = env.render()
    assert f0.dtype == np.uint8 and f0.shape == (480, 640, 3)
    assert len(np.unique(f0.reshape(-1, 3), axis=0)) > 10     # a drawing, not a blank frame
    assert not np.array_equal(f0, f1)                         # the compensating arm moved
    env.close()


def test_video_command_writes_a_gif(tmp_path, monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    import imageio.v2 as imageio

    from agents.cli import cmd_video
    out = tmp_path / "episode.gif"
    assert cmd_video(["--policy", "passive", "--env", "BalArm-v0", "--every", "100", "--out", str(out)]) == 0
    frames = imageio.mimread(out)
    assert len(frames) == 11 and frames[0].shape[:2] == (480, 640)


@pytest.mark.parametrize("env_id", ["BalArmRandom-v0", "BalArmFixedMass-v0"])
def test_observe_action_appends_the_applied_action_and_changes_nothing_else(env_id):
    from balarm_env.envs.observation import NOBS, NOBS_ACTION, decode
    plain, wide = gym.make(env_id), gym.make(env_id, observe_action=True)
    assert plain.observation_space.shape == (NOBS,) and wide.observation_space.shape == (NOBS_ACTION,)
    o0, i0 = plain.reset(seed=3)
    o1, i1 = wide.reset(seed=3)
    assert np.array_equal(o0, o1[:NOBS]) and i0 == i1
    # at reset: the holding torque the task starts with, valve 0
    assert o1[NOBS] == pytest.approx(np.clip(i1["tau3"] / wide.unwrapped.task.params.tau_max, -1, 1), abs=1e-6)
    assert o1[NOBS + 1] == 0.0
    rng = np.random.default_rng(0)
    n_act = plain.action_space.shape[0]
    for _ in range(50):
        a = rng.uniform(-1.5, 1.5, n_act).astype(np.float32)     # clipped, and the clipped value is observed
        s0, s1 = plain.step(a), wide.step(a)
        assert np.array_equal(s0[0], s1[0][:NOBS]) and s0[1:4] == s1[1:4]
        applied = np.zeros(2, np.float32)
        applied[:n_act] = np.clip(a, -1, 1)
        assert np.array_equal(s1[0][NOBS:], applied)
        assert wide.observation_space.contains(s1[0])
    r = decode(s1[0], 6.0)
    assert r.prev_torque[0] == pytest.approx(applied[0]) and r.pitch[0] == pytest.approx(s1[4]["pitch"], rel=1e-5)
    with pytest.raises(TypeError, match="observe_action must be True or False"):
        gym.make(env_id, observe_action="yes")


@pytest.mark.parametrize("delay", [0, 2])
def test_observe_commands_show_the_commands_sent_newest_first_and_change_nothing_else(delay):
    """observe_commands=k appends the last k clipped commands sent; under a delay of d the applied action
    (entries 24, 25) is the command sent d + 1 steps ago; the first 26 entries, rewards and info are those
    of the env without it."""
    from balarm_env.envs.observation import NOBS_ACTION, O_CMDS, decode
    k = 3
    kw = {"observe_action": True, "action_delay": delay}
    plain, wide = gym.make("BalArmRandom-v0", **kw), gym.make("BalArmRandom-v0", observe_commands=k, **kw)
    assert wide.observation_space.shape == (NOBS_ACTION + 2 * k,)
    o0, i0 = plain.reset(seed=5)
    o1, i1 = wide.reset(seed=5)
    assert np.array_equal(o0, o1[:NOBS_ACTION]) and i0 == i1
    hold = o1[NOBS_ACTION - 2]
    assert np.array_equal(o1[O_CMDS:], np.tile(np.float32([hold, 0.0]), k))   # at reset: the holding action
    rng = np.random.default_rng(1)
    sent = [np.float32([hold, 0.0])] * k
    for _ in range(40):
        a = rng.uniform(-1.5, 1.5, 2).astype(np.float32)
        s0, s1 = plain.step(a), wide.step(a)
        assert np.array_equal(s0[0], s1[0][:NOBS_ACTION]) and s0[1:4] == s1[1:4] and s0[4] == s1[4]
        sent = [np.clip(a, -1, 1), *sent[:-1]]
        assert np.array_equal(s1[0][O_CMDS:], np.concatenate(sent))
        assert np.array_equal(s1[0][NOBS_ACTION - 2:NOBS_ACTION], sent[delay])   # the applied one: d + 1 old
        assert wide.observation_space.contains(s1[0])
    r = decode(s1[0], 6.0)
    assert r.cmd_torque_1[0] == pytest.approx(sent[0][0]) and r.cmd_valve_3[0] == pytest.approx(sent[2][1])


def test_observe_commands_vector_equals_single_and_bad_values_are_refused():
    from conftest import step_vector_beside_singles
    kw = {"observe_action": True, "observe_commands": 2, "action_delay": 1}
    v = gym.make_vec("BalArmRandom-v0", num_envs=3, vectorization_mode="vector_entry_point", **kw)
    envs = [gym.make("BalArmRandom-v0", **kw) for _ in range(3)]
    obs, _ = v.reset(seed=11)
    for i, e in enumerate(envs):
        assert np.array_equal(obs[i], e.reset(seed=11 + i)[0])
    step_vector_beside_singles(v, envs, 30, np.random.default_rng(0))
    with pytest.raises(ValueError, match="observe_commands=2 needs observe_action=True"):
        gym.make("BalArm-v0", observe_commands=2)
    for bad in (-1, 11, 1.5, True):
        with pytest.raises(ValueError, match="observe_commands must be a whole number"):
            gym.make("BalArm-v0", observe_action=True, observe_commands=bad)


def test_observation_keywords_invert_the_observation_width():
    from balarm_env.envs.observation import MAX_COMMANDS, NOBS, obs_size, observation_keywords
    assert observation_keywords(NOBS) == {}
    for ground in (False, True):
        assert observation_keywords(obs_size(False, 0, ground)) == ({"observe_ground": True} if ground else {})
        for k in range(MAX_COMMANDS + 1):
            kw = observation_keywords(obs_size(True, k, ground))
            assert kw.get("observe_commands", 0) == k and kw.get("observe_ground", False) == ground
            assert gym.make("BalArmFixedMass-v0", **kw).observation_space.shape == (obs_size(True, k, ground),)
    for bad in (NOBS + 1, NOBS + 3, obs_size(True, MAX_COMMANDS + 1), obs_size(True, MAX_COMMANDS + 1, True),
                NOBS + 11):
        with pytest.raises(ValueError, match=f"no BalArm observation has {bad} entries"):
            observation_keywords(bad)


def test_observe_action_vector_env_equals_single_envs():
    v = gym.make_vec("BalArmRandom-v0", num_envs=3, vectorization_mode="vector_entry_point", observe_action=True)
    envs = [gym.make("BalArmRandom-v0", observe_action=True) for _ in range(3)]
    ov, _ = v.reset(seed=7)
    assert ov.shape == (3, 26) and v.single_observation_space.shape == (26,)
    assert np.array_equal(ov, np.stack([e.reset(seed=7 + i)[0] for i, e in enumerate(envs)]))
    a = np.random.default_rng(1).uniform(-1, 1, (3, 2)).astype(np.float32)
    ov = v.step(a)[0]
    assert np.array_equal(ov, np.stack([e.step(a[i])[0] for i, e in enumerate(envs)]))


def test_env_checkers_pass_with_observe_action():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make("BalArm-v1", observe_action=True).unwrapped)
        sb3_check_env(gym.make("BalArm-v1", observe_action=True), warn=True)

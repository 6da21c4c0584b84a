"""The real conditions (sensor noise and bias, action delay, torque lag): off by default and then exactly
today's transitions; their statistics, delays and time constants as set; seeded, and the same in the single
and the vector env; bad values refused in one line naming the keyword.

Every test runs from fixed seeds, so each tolerance below bounds a deterministic number; the statistical
ones are set several standard errors wide (the reasons are given where they are used).
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import balarm_env
from balarm_env.envs import EnvConfig
from balarm_env.envs.config import MAX_ACTION_DELAY, N_SENSORS, SENSOR_NAMES
from balarm_env.physics import DEFAULT_DT
from balarm_env.physics import kernel as K
from conftest import step_vector_beside_singles

IDS = tuple(i for i in balarm_env.V1_IDS if i != "BalArmRough-v1")   # (Rough draws its own: test_ground.py)
OFF = {"sensor_noise": 0.0, "sensor_bias": {}, "action_delay": 0, "torque_lag": 0.0, "road_class": None,
       "speed": 0.0, "bump_height": 0.0, "bump_length": 0.0, "push_torque": 0.0}
ON = {"sensor_noise": 0.05, "sensor_bias": {"pitch": 0.2, "q3": 0.1}, "action_delay": 2, "torque_lag": 0.03,
      "road_class": "A", "speed": 0.5, "bump_height": 0.003, "bump_length": 0.2, "push_torque": 3.0}


def _rollout(env, seed, n_steps=300, action_seed=7):
    """Observations, rewards and infos of n_steps random actions (resetting on an episode's end)."""
    rng = np.random.default_rng(action_seed)
    obs, info = env.reset(seed=seed)
    observations, rewards, infos = [obs], [], [list(info.values())]
    for _ in range(n_steps):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        observations.append(obs)
        rewards.append(r)
        infos.append(list(info.values()))
        if term or trunc:
            obs, info = env.reset()
            observations.append(obs)
            infos.append(list(info.values()))
    return np.array(observations), np.array(rewards), np.array(infos, dtype=np.float64)


@pytest.mark.parametrize("env_id", IDS)
def test_conditions_off_give_todays_transitions_bit_for_bit(env_id):
    """Every condition given explicitly as off equals the defaults, bit for bit (observations with the
    action entries, rewards, infos). (That the defaults equal the code before the conditions existed was
    checked against trajectories recorded from it: see the branch's report.)"""
    for seed in range(3):
        ref = _rollout(gym.make(env_id, observe_action=True), seed)
        off = _rollout(gym.make(env_id, observe_action=True, **OFF), seed)
        for a, b in zip(ref, off):
            assert a.shape == b.shape and np.array_equal(a, b), (env_id, seed)


def test_conditions_draw_from_the_env_generator_only_for_noise():
    """Delay and lag draw nothing; noise and bias draw one seed per reset, after the task (so a seeded
    first episode keeps its task)."""
    def state_after_reset(**kw):
        env = gym.make("BalArmRandom-v0", **kw)
        env.reset(seed=3)
        return env.unwrapped.np_random.bit_generator.state, env.unwrapped.task
    base, task = state_after_reset()
    assert state_after_reset(action_delay=4, torque_lag=0.1)[0] == base
    noisy, noisy_task = state_after_reset(sensor_noise=0.1)
    assert noisy != base and noisy_task == task


def _engine_obs(v):
    return v.unwrapped.engine.obs.copy()


def test_sensor_noise_mean_std_and_whiteness():
    """10^5 samples per sensor entry (100 envs x 1000 steps), against the same envs without noise (the
    noise acts on the observation only, so the physics is identical). Standard errors: 0.22 % for the
    standard deviation, 0.32 % of sigma for the mean, 0.003 for the lag-1 correlation; the bounds (2 %,
    2 % of sigma, 0.02) are six or more of them."""
    n, steps, sigma = 100, 1000, 0.01
    kw = {"vectorization_mode": "vector_entry_point", "observe_action": True, "max_episode_steps": 2000}
    clean = gym.make_vec("BalArm-v0", num_envs=n, **kw)
    noisy = gym.make_vec("BalArm-v0", num_envs=n, sensor_noise=sigma, **kw)
    clean.reset(seed=0)
    noisy.reset(seed=0)
    rng = np.random.default_rng(1)
    hold = clean.unwrapped.engine.act[:, :].copy()
    diffs, info_equal = [], True
    for _ in range(steps):
        a = (hold + 0.01 * rng.standard_normal((n, 2))).astype(np.float32)
        _, _, _, _, ic = clean.step(a)
        _, _, _, _, inn = noisy.step(a)
        oc, on = _engine_obs(clean), _engine_obs(noisy)
        assert np.array_equal(oc[:, N_SENSORS:], on[:, N_SENSORS:])   # plan and action entries stay exact
        info_equal &= all(np.array_equal(ic[k], inn[k]) for k in ic)   # info keeps the true values
        diffs.append(on[:, :N_SENSORS] - oc[:, :N_SENSORS])
    assert info_equal
    d = np.array(diffs)   # (steps, n, N_SENSORS)
    assert d.size == steps * n * N_SENSORS
    flat = d.reshape(-1, N_SENSORS)
    assert np.all(np.abs(flat.mean(axis=0)) < 0.02 * sigma), flat.mean(axis=0) / sigma
    assert np.all(np.abs(flat.std(axis=0) / sigma - 1) < 0.02), flat.std(axis=0) / sigma
    lag1 = (d[1:] * d[:-1]).mean(axis=(0, 1)) / d.var(axis=(0, 1))
    assert np.all(np.abs(lag1) < 0.02), lag1
    # the entries are independent of each other too
    corr = np.corrcoef(flat.T)
    assert np.all(np.abs(corr[~np.eye(N_SENSORS, dtype=bool)]) < 0.02)


def test_sensor_bias_is_constant_in_an_episode_and_drawn_with_its_sigma():
    """7000 episodes x 14 entries ~ 10^5 bias draws: the same bounds and standard errors as the noise."""
    n, resets, b = 1000, 7, 0.02   # (small beside every bound: fluid_mass reads 5/6 of a [0, 1] range)
    kw = {"vectorization_mode": "vector_entry_point"}
    clean = gym.make_vec("BalArm-v0", num_envs=n, **kw)
    biased = gym.make_vec("BalArm-v0", num_envs=n, sensor_bias=b, **kw)
    draws = []
    a = np.zeros((n, 2), np.float32)
    for k in range(resets):
        clean.reset(seed=10 * k * n)
        biased.reset(seed=10 * k * n)
        offset = _engine_obs(biased)[:, :N_SENSORS] - _engine_obs(clean)[:, :N_SENSORS]
        for _ in range(3):   # constant over the episode (to the rounding of value/scale + bias)
            clean.step(a)
            biased.step(a)
            later = _engine_obs(biased)[:, :N_SENSORS] - _engine_obs(clean)[:, :N_SENSORS]
            assert np.allclose(later, offset, rtol=0, atol=1e-12)
        draws.append(offset)
    d = np.concatenate(draws)
    assert abs(d.mean()) < 0.02 * b and abs(d.std() / b - 1) < 0.02, (d.mean() / b, d.std() / b)
    assert np.all(np.abs(d.std(axis=0) / b - 1) < 0.05)   # each entry (7000 draws: standard error 0.85 %)


def test_noise_dict_sets_only_the_named_entries():
    kw = {"vectorization_mode": "vector_entry_point"}
    clean = gym.make_vec("BalArm-v0", num_envs=50, **kw)
    noisy = gym.make_vec("BalArm-v0", num_envs=50, sensor_noise={"pitch": 0.1, "error_torque": 0.2},
                         sensor_bias={"q3_rate": 0.5}, **kw)
    clean.reset(seed=0)
    noisy.reset(seed=0)
    d = _engine_obs(noisy) - _engine_obs(clean)
    moved = {SENSOR_NAMES[j] for j in range(N_SENSORS) if np.any(d[:, j] != 0)}
    assert moved == {"pitch", "error_torque", "q3_rate"}
    assert np.all(d[:, N_SENSORS:] == 0)


def _applied(env):
    return env.unwrapped.oracle_state.action.copy()


@pytest.mark.parametrize("k", [1, 3, MAX_ACTION_DELAY])
def test_action_delay_applies_each_command_k_steps_later(k):
    """A step change of the command shows in the applied action (obs entries 24-25, oracle_state.action,
    info tau3) exactly k steps later; and the episode equals the undelayed one given k holding actions
    first, bit for bit."""
    env = gym.make("BalArm-v0", observe_action=True, action_delay=k)
    obs, info = env.reset(seed=0)
    hold = _applied(env)   # the holding torque, valve 0
    assert hold[1] == 0.0 and np.float32(hold[0]) == obs[24]
    tau_hold = info["tau3"]
    cmd = np.array([0.5, -0.3], np.float32)
    seen = []
    for _ in range(k + 3):
        obs, *_, info = env.step(cmd)
        seen.append((obs[24:26].copy(), _applied(env), info["tau3"]))
    for n, (o, a, tau) in enumerate(seen, 1):
        want = hold if n <= k else cmd.astype(np.float64)
        assert np.array_equal(a, want) and np.array_equal(o, want.astype(np.float32)), (n, a)
        assert tau == (tau_hold if n <= k else 0.5 * 80.0), (n, tau)
    # random commands (some beyond [-1, 1]: clipped): delayed by k == the undelayed env fed the k holding
    # actions (float64, exactly the held ones) first
    rng = np.random.default_rng(2)
    cmds = list(rng.uniform(-1.2, 1.2, (200, 2)).astype(np.float32))
    delayed = gym.make("BalArm-v0", observe_action=True, action_delay=k)
    plain = gym.make("BalArm-v0", observe_action=True)
    delayed.reset(seed=0)
    plain.reset(seed=0)
    for n, (a_plain, a_delayed) in enumerate(zip([hold] * k + cmds, cmds)):
        p, d = plain.step(a_plain), delayed.step(a_delayed)
        assert np.array_equal(p[0], d[0]) and p[1:4] == d[1:4] and p[4] == d[4], n
        if p[2]:
            break


def _step_response(lag, n_steps=40, cmd=0.5, env_id="BalArm-v0"):
    env = gym.make(env_id, torque_lag=lag)
    _, info = env.reset(seed=0)
    tau0 = info["tau3"]
    taus = [env.step(np.array([cmd, 0.0], np.float32)[:env.action_space.shape[0]])[4]["tau3"]
            for _ in range(n_steps)]
    return env, tau0, cmd * 80.0, np.array(taus)


@pytest.mark.parametrize("lag", [0.005, 0.03, 0.1])
def test_torque_lag_step_response_has_its_time_constant(lag):
    """info tau3 after n control steps of a step command is tau_c + (tau_0 - tau_c) exp(-n dt / lag): the
    time constant read back from each step within 1 % (it is exact to rounding)."""
    _, tau0, tc, taus = _step_response(lag)
    t = DEFAULT_DT * np.arange(1, len(taus) + 1)
    remaining = (taus - tc) / (tau0 - tc)
    usable = remaining > 1e-6   # (beyond that the fit would read rounding)
    assert usable.sum() >= 5
    est = -t[usable] / np.log(remaining[usable])
    assert np.all(np.abs(est / lag - 1) < 0.01), est
    assert np.allclose(taus, tc + (tau0 - tc) * np.exp(-t / lag), rtol=0, atol=1e-9 * abs(tau0 - tc))


@pytest.mark.parametrize("lag", [0.0025, 0.02])
def test_torque_lag_drives_the_dynamics_inside_the_substeps(lag):
    """The compensating joint under a lagged step of torque follows scipy's DOP853 (rtol 1e-10) integration
    of the model with the lag's exact torque tau(t), to RK4's accuracy (the shortest lag allowed, one
    substep, included)."""
    cmd, n = 0.05, 30
    env = gym.make("BalArmFixedMass-v0", torque_lag=lag)
    _, info = env.reset(seed=0)
    o = env.unwrapped.oracle_state
    cmd_norm = np.float32((info["tau3"] + cmd * 80.0) / 80.0)   # (the float32 command the env applies)
    tau0, tc = info["tau3"], float(cmd_norm) * 80.0
    x, t = o.state.copy(), o.time
    q3_env, q3_ref = [], []
    dx = np.zeros(K.NX)

    def f(s, y):
        K.derivative(s, np.ascontiguousarray(y), tc + (tau0 - tc) * math.exp(-s / lag), 0.0, o.plan, o.params, dx)
        return dx.copy()
    for k in range(n):
        env.step(np.array([cmd_norm], np.float32))
        q3_env.append(env.unwrapped.oracle_state.state[K.X_Q3])
        sol = solve_ivp(f, (t + k * DEFAULT_DT, t + (k + 1) * DEFAULT_DT), x, method="DOP853", rtol=1e-10,
                        atol=1e-13)
        x = sol.y[:, -1]
        q3_ref.append(x[K.X_Q3])
    q3_env, q3_ref = np.array(q3_env), np.array(q3_ref)
    swing = np.abs(q3_ref - o.state[K.X_Q3]).max()
    assert swing > 1e-4   # the joint moves
    # RK4's error grows as (substep / lag)^4: 6e-6 of the swing at a lag of one substep, 1e-7 at 20 ms; the
    # model's accuracy bound (docs/model.md) is 1e-3 of the motion
    assert np.abs(q3_env - q3_ref).max() < 2e-5 * swing, np.abs(q3_env - q3_ref).max() / swing


@pytest.mark.parametrize("env_id", IDS)
def test_conditions_are_seeded_and_the_vector_env_equals_single_envs(env_id):
    """All conditions on: a seed gives the same episodes; another seed other noise; row i of the vector
    env equals a single env seeded seed + i, bit for bit, across autoresets (episodes of 60 steps)."""
    a = _rollout(gym.make(env_id, observe_action=True, **ON), 5, n_steps=150)
    b = _rollout(gym.make(env_id, observe_action=True, **ON), 5, n_steps=150)
    c = _rollout(gym.make(env_id, observe_action=True, **ON), 6, n_steps=150)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0][:, :N_SENSORS], c[0][:, :N_SENSORS])
    n, limit = 3, 60
    v = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", max_episode_steps=limit,
                     observe_action=True, **ON)
    envs = [gym.make(env_id, max_episode_steps=limit, observe_action=True, **ON) for _ in range(n)]
    obs, _ = v.reset(seed=11)
    for i, e in enumerate(envs):
        assert np.array_equal(obs[i], e.reset(seed=11 + i)[0])
    step_vector_beside_singles(v, envs, 200, np.random.default_rng(3), infos=("tau3", "pitch"))


BAD = [
    ("sensor_noise", -0.1), ("sensor_noise", float("nan")), ("sensor_noise", float("inf")), ("sensor_noise", "0.1"),
    ("sensor_noise", True), ("sensor_noise", [0.1]), ("sensor_noise", {"pitch": -1.0}),
    ("sensor_noise", {"pitch": float("nan")}), ("sensor_noise", {"nope": 0.1}),
    ("sensor_noise", {"q1_plan_0.1s": 0.1}), ("sensor_noise", {"prev_torque": 0.1}),
    ("sensor_bias", -1.0), ("sensor_bias", {"pitch": "x"}),
    ("action_delay", 1.5), ("action_delay", 2.0), ("action_delay", -1), ("action_delay", MAX_ACTION_DELAY + 1),
    ("action_delay", True), ("action_delay", "2"), ("action_delay", None),
    ("torque_lag", -0.01), ("torque_lag", float("inf")), ("torque_lag", float("nan")), ("torque_lag", "0.1"),
    ("torque_lag", 0.001),   # below the substep: not resolved by the integrator
    ("road_class", "F"), ("road_class", "a"), ("road_class", 1), ("speed", -1.0), ("speed", float("nan")),
    ("speed", "1"), ("bump_height", float("inf")), ("bump_length", -0.1), ("push_torque", -1.0),
    ("push_torque", "2"),
]


@pytest.mark.parametrize(("name", "value"), BAD)
def test_bad_values_give_one_line_errors_naming_the_keyword(name, value):
    with pytest.raises(ValueError) as err:
        EnvConfig(**{name: value})
    assert name in str(err.value) and "\n" not in str(err.value), str(err.value)
    with pytest.raises(ValueError, match=name):
        gym.make_vec("BalArm-v0", num_envs=2, vectorization_mode="vector_entry_point", **{name: value})


def test_good_values_are_accepted_by_every_id():
    for env_id in IDS:
        env = gym.make(env_id, sensor_noise={"pitch": 1}, sensor_bias=0, action_delay=np.int64(MAX_ACTION_DELAY),
                       torque_lag=1)
        cfg = env.unwrapped.config
        assert cfg.action_delay == MAX_ACTION_DELAY and type(cfg.action_delay) is int
        assert cfg.sensor_noise == {"pitch": 1.0} and cfg.noisy
        env.reset(seed=0)
        env.step(env.action_space.sample())

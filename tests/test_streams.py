"""Each real condition its own random stream (v1, ``random_streams="per_condition"``): changing one condition's
level leaves the other conditions' draws as they were, with every other condition on; v0's one shared stream
is kept (its draws are today's)."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from balarm_env.envs.condition_step import stream_keys
from balarm_env.envs.observation import OBS_NAMES, OBS_SCALES

ALL_ON = {"sensor_noise": 0.3, "sensor_bias": 0.3, "action_delay": 2, "torque_lag": 0.01, "road_class": "A",
          "speed": 0.5, "bump_height": 0.005, "bump_length": 0.2, "push_torque": 8.0}
PITCH_SCALE = float(OBS_SCALES[OBS_NAMES.index("pitch")])   # the observation's pitch entry is pitch / this


def _actions(steps=400):
    """The passive arm's actions on the task with the sensors exact and no pushes: replayed open loop below,
    so that every run applies the same actions (a closed loop would see each run's own noise)."""
    from baselines import make_controller
    env = gym.make("BalArmRandom-v1", **{**ALL_ON, "sensor_noise": 0.0, "sensor_bias": 0.0, "push_torque": 0.0})
    passive, state = make_controller("passive", env), None
    obs, _ = env.reset(seed=7)
    out = []
    for k in range(steps):
        a, state = passive.predict(obs, state=state, episode_start=np.array([k == 0]), deterministic=True)
        out.append(a)
        obs, _, te, tr, _ = env.step(a)
        if te or tr:
            break
    return out


def _run(env_id, steps=400, **kw):
    """(infos, rewards, observations, the disturbance row at the reset) under the replayed actions."""
    env = gym.make(env_id, **{**ALL_ON, **kw})
    obs, info = env.reset(seed=7)
    road = env.unwrapped.oracle_state.disturbance.copy()
    infos, rewards, observations = [info], [], [obs]
    for a in _actions(steps):
        obs, r, te, tr, info = env.step(a)
        infos.append(info)
        rewards.append(r)
        observations.append(obs)
        if te or tr:
            break
    return infos, np.array(rewards), np.array(observations), road


def _plant(infos):
    return [{k: v for k, v in i.items()} for i in infos]


@pytest.mark.parametrize("change", [{"sensor_noise": 0.0}, {"sensor_bias": 0.0}, {"sensor_noise": 0.05},
                                    {"sensor_noise": 0.0, "sensor_bias": 0.0}])
def test_the_sensors_leave_the_plant_info_and_reward_as_they_are(change):
    """With the pushes, the road, the delay and the lag on: other sensor levels, the same plant bit for bit."""
    infos, rewards, obs, _ = _run("BalArmRandom-v1")
    infos2, rewards2, obs2, _ = _run("BalArmRandom-v1", **change)
    assert len(rewards) == 400 and len(rewards2) == 400
    assert _plant(infos) == _plant(infos2) and np.array_equal(rewards, rewards2)
    assert not np.array_equal(obs, obs2)   # (what the controller sees did change)


def test_under_v0_the_sensors_moved_the_pushes():
    """The shared stream of v0 (kept for its draws): the same change moves the plant when pushes are on."""
    infos, _, _, _ = _run("BalArmRandom-v0")
    infos2, _, _, _ = _run("BalArmRandom-v0", sensor_noise=0.0)   # (no noise draws: the pushes' move up)
    assert [i["pitch"] for i in infos] != [i["pitch"] for i in infos2]


def test_the_pushes_leave_the_road_and_the_sensors_draws_as_they_are():
    """Other push levels: the same road (the disturbance row's road and bump), the same bias and noise draws,
    read off the pitch entry (observed minus true pitch over its scale; the pitch itself differs)."""
    infos, _, obs, road = _run("BalArmRandom-v1")
    infos2, _, obs2, road2 = _run("BalArmRandom-v1", push_torque=16.0)
    from balarm_env.physics import kernel as K
    assert road[K.D_ROAD] == 1.0 and road[K.D_BUMP_H] != 0.0
    assert np.array_equal(np.delete(road, K.D_PUSH_SIG), np.delete(road2, K.D_PUSH_SIG))
    assert [i["pitch"] for i in infos] != [i["pitch"] for i in infos2]   # the pushes moved the base
    n = min(len(obs), len(obs2))
    drawn = obs[:n, 1] - np.array([i["pitch"] for i in infos[:n]]) / PITCH_SCALE
    drawn2 = obs2[:n, 1] - np.array([i["pitch"] for i in infos2[:n]]) / PITCH_SCALE
    assert np.abs(drawn).max() > 0.05                       # there is noise and bias to compare
    np.testing.assert_allclose(drawn, drawn2, rtol=0, atol=1e-5)   # (float32 observations)


def test_the_streams_keys_differ_and_are_exact_in_a_float():
    keys = stream_keys(123456789)
    assert len(set(keys.tolist())) == len(keys) and all(0 <= k < 2**53 and k == int(k) for k in keys)
    assert not np.array_equal(keys, stream_keys(123456790))


def test_a_bad_random_streams_is_refused_by_name():
    with pytest.raises(ValueError, match="random_streams"):
        gym.make("BalArm-v1", random_streams="separate")


def test_the_road_sensors_noise_is_its_own_stream_and_leaves_everything_else():
    """observe_ground with every other condition on: road_sensor_noise changes the ground entries alone (the
    plant, info, the reward and the other sensors' draws bit for bit), by white noise of its level."""
    from balarm_env.envs.observation import NGROUND
    kw = {"observe_ground": True}
    infos, rewards, obs, _ = _run("BalArmRandom-v1", **kw)
    infos2, rewards2, obs2, _ = _run("BalArmRandom-v1", road_sensor_noise=0.3, **kw)
    assert len(rewards) == 400 and _plant(infos) == _plant(infos2) and np.array_equal(rewards, rewards2)
    assert np.array_equal(obs[:, :-NGROUND], obs2[:, :-NGROUND])
    noise = (obs2[1:, -NGROUND:] - obs[1:, -NGROUND:]).astype(np.float64)
    assert noise.std() == pytest.approx(0.3, rel=0.05) and abs(noise.mean()) < 0.02
    assert abs(np.corrcoef(noise[:-1].ravel(), noise[1:].ravel())[0, 1]) < 0.05   # (white: step to step)

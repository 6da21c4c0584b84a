"""The native vector env and the SB3 adapter against single envs, step by step."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, VectorEnv

import balarm_env
from balarm_env.envs.observation import NOBS
from balarm_env.envs.vector import BalArmVectorEnv

IDS = balarm_env.V1_IDS


def _actions(rng, obs, n_act, t):
    """The passive controller plus small noise; env 0 also gets bursts of large random actions."""
    from baselines import make_controller
    hold = make_controller("passive").predict(obs)[0][:, :n_act]
    a = hold + 0.02 * rng.uniform(-1, 1, hold.shape).astype(np.float32)
    if (t // 150) % 3 == 0:
        a[0] = rng.uniform(-1, 1, n_act)
    return a.astype(np.float32)


@pytest.mark.parametrize("env_id", IDS)
def test_make_vec_returns_native_vector_env(env_id):
    v = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point")
    assert isinstance(v, VectorEnv) and isinstance(v.unwrapped, BalArmVectorEnv)
    assert v.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert v.observation_space.shape == (3, NOBS)
    obs, info = v.reset(seed=0)
    assert v.observation_space.contains(obs)
    assert info["pitch"].shape == (3,)


@pytest.mark.parametrize("env_id", IDS)
def test_vector_env_equals_single_envs_across_autoresets(env_id):
    n = 5
    v = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")
    envs = [gym.make(env_id) for _ in range(n)]
    obs, _ = v.reset(seed=42)
    for i, e in enumerate(envs):
        o, _ = e.reset(seed=42 + i)
        assert np.array_equal(obs[i], o)
    rng = np.random.default_rng(0)
    done = np.zeros(n, bool)
    n_term = n_trunc = 0
    for t in range(2100):
        a = _actions(rng, obs, v.action_space.shape[1], t)
        obs, r, te, tr, info = v.step(a)
        for i, e in enumerate(envs):
            if done[i]:
                o, _ = e.reset()
                ri, tei, tri = 0.0, False, False
            else:
                o, ri, tei, tri, inf = e.step(a[i])
                assert info["t_arms"][i] == inf["t_arms"] and info["failure_code"][i] == inf["failure_code"]
            assert np.array_equal(obs[i], o), (t, i)
            assert r[i] == ri and te[i] == tei and tr[i] == tri
        done = te | tr
        n_term += te.sum()
        n_trunc += tr.sum()
    assert n_term > 0 and n_trunc > 0   # both kinds of episode end were exercised


def test_vector_random_env_draws_separate_tasks():
    v = gym.make_vec("BalArmRandom-v0", num_envs=4, vectorization_mode="vector_entry_point")
    v.reset(seed=0)
    payloads = [t.params.payload_mass for t in v.unwrapped.engine.tasks]
    assert len(set(payloads)) == 4


def test_vector_env_bad_actions():
    v = gym.make_vec("BalArm-v0", num_envs=2, vectorization_mode="vector_entry_point")
    v.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        v.step(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        v.step(np.array([[0, 0], [np.nan, 0]]))
    with pytest.raises(TypeError):
        gym.make_vec("BalArm-v0", num_envs=2, vectorization_mode="vector_entry_point", bogus=1)


def _native_and_sync(env_id, n, mode, max_steps):
    """The native vector env and Gymnasium's SyncVectorEnv of the same id, both with ``max_steps``."""
    import copy
    spec = copy.deepcopy(gym.spec(env_id))
    spec.max_episode_steps = max_steps
    native = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode=mode,
                          max_episode_steps=max_steps)
    sync = gym.make_vec(spec, num_envs=n, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode})
    return native, sync


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
@pytest.mark.parametrize("env_id", [i if i == "BalArmRandom-v1" else pytest.param(i, marks=pytest.mark.slow)
                                    for i in IDS])   # the quick loop checks the random-task env, both modes
def test_vector_env_matches_sync_vector_env_by_gymnasiums_check(env_id, mode):
    """Gymnasium's own check (one sub-env: it compares terminated as a truth value), random actions: many
    terminations, and truncations from a 40-step limit."""
    from gymnasium.utils.env_match import check_environments_match
    native, sync = _native_and_sync(env_id, 1, mode, 40)
    check_environments_match(native, sync, num_steps=1500, seed=5, info_comparison="equivalence")


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_vector_env_matches_sync_vector_env_step_by_step(mode):
    """Four sub-envs ending at different steps (failures and a 60-step limit): observations, rewards, flags and
    infos (``_key`` masks, ``final_obs`` / ``final_info`` in SameStep mode) equal SyncVectorEnv's, dtypes included."""
    from gymnasium.utils.env_checker import data_equivalence
    n = 4
    native, sync = _native_and_sync("BalArmRandom-v0", n, mode, 60)
    o1, i1 = native.reset(seed=11)
    o2, i2 = sync.reset(seed=11)
    assert data_equivalence(o1, o2, exact=True) and data_equivalence(i1, i2, exact=True)
    rng = np.random.default_rng(3)
    ends = {"terminated": 0, "truncated": 0, "both in one step": 0}
    for t in range(600):
        a = _actions(rng, o1, 2, t)
        a[1] = rng.uniform(-1, 1, 2)            # sub-env 1 fails often
        out1, out2 = native.step(a), sync.step(a)
        for name, x, y in zip(("obs", "reward", "terminated", "truncated", "info"), out1, out2):
            assert data_equivalence(x, y, exact=True), (t, name, x, y)
        o1, _, te, tr, info = out1
        ends["terminated"] += int(te.sum())
        ends["truncated"] += int(tr.sum())
        ends["both in one step"] += int((te | tr).sum() > 1)
        for k in info:
            if not k.startswith("_") and k not in ("final_obs", "final_info"):
                assert info[f"_{k}"].all()
        if mode == "SameStep" and (te | tr).any():
            assert info["final_obs"].dtype == object and np.array_equal(info["_final_info"], te | tr)
            assert info["final_info"]["_time"].tolist() == (te | tr).tolist()
    assert min(ends.values()) > 0, ends


def test_same_step_reset_sub_env_reports_the_new_episode():
    """The issue's case: in SameStep mode the sub-env that resets reports its new episode's info (time 0,
    failure_code 0); the finished episode's info is in final_info."""
    v = gym.make_vec("BalArm-v0", num_envs=3, vectorization_mode="vector_entry_point", autoreset_mode="SameStep")
    v.reset(seed=0)
    for _ in range(200):
        _, _, te, _, info = v.step(np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]))
        if te[2] or te[0]:
            break
    assert te[0] and not te[1]
    assert info["time"][0] == 0.0 and info["failure_code"][0] == 0
    assert info["final_info"]["failure_code"][0] == 1 and info["final_info"]["time"][0] > 0
    assert info["final_info"]["_time"].tolist() == [True, False, False]


def test_same_step_autoreset_mode():
    v = BalArmVectorEnv(balarm_env.envs.BalArmEnv, 2, autoreset_mode="SameStep")
    v.reset(seed=0)
    for _ in range(40):
        obs, _r, te, _tr, info = v.step(np.array([[1.0, 0.0], [0.0, 0.0]]))
        if te.any():
            break
    assert te[0] and info["_final_obs"][0] and not info["_final_obs"][1]
    fresh = gym.make("BalArm-v0").reset(seed=0)[0]
    assert np.array_equal(obs[0], fresh)             # already reset, in the same step
    assert not np.array_equal(info["final_obs"][0], obs[0])


@pytest.mark.parametrize("env_id", ["BalArm-v0", "BalArmRandom-v0"])
def test_sb3_adapter_matches_dummy_vec_env(env_id):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from balarm_env.integrations.sb3 import BalArmSB3VecEnv
    n = 4
    ours = BalArmSB3VecEnv(env_id, n)
    ref = DummyVecEnv([lambda: gym.make(env_id)] * n)
    ours.seed(7)
    ref.seed(7)
    o1, o2 = ours.reset(), ref.reset()
    assert np.array_equal(o1, o2)
    rng = np.random.default_rng(1)
    ends = 0
    for t in range(1200):
        a = _actions(rng, o1, ours.action_space.shape[0], t)
        o1, r1, d1, i1 = ours.step(a)
        o2, r2, d2, i2 = ref.step(a)
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2) and np.array_equal(d1, d2)
        assert r1.dtype == r2.dtype
        for k in np.nonzero(d1)[0]:
            ends += 1
            assert np.array_equal(i1[k]["terminal_observation"], i2[k]["terminal_observation"])
            assert i1[k]["TimeLimit.truncated"] == i2[k]["TimeLimit.truncated"]
    assert ends > 0


def test_sb3_trains_on_adapter():
    from stable_baselines3 import PPO

    from balarm_env.integrations.sb3 import BalArmSB3VecEnv
    venv = BalArmSB3VecEnv("BalArm-v0", 4)
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps >= 256


@pytest.mark.parametrize("env_id", ["BalArm-v0", "BalArmRandom-v0"])
def test_threaded_vector_env_equals_one_thread(env_id):
    """num_threads splits the rows across threads: the same transitions, bit for bit, autoresets included."""
    n = 64
    one = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")
    two = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", num_threads=2)
    assert two.unwrapped.engine.num_threads == 2
    o1, i1 = one.reset(seed=3)
    o2, i2 = two.reset(seed=3)
    assert np.array_equal(o1, o2)
    rng = np.random.default_rng(2)
    ends = 0
    for t in range(400):
        a = _actions(rng, o1, one.action_space.shape[1], t)
        a[: n // 4] = rng.uniform(-1, 1, (n // 4, a.shape[1]))   # a quarter of the rows fail and reset often
        o1, r1, te1, tr1, i1 = one.step(a)
        o2, r2, te2, tr2, i2 = two.step(a)
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2), t
        assert np.array_equal(te1, te2) and np.array_equal(tr1, tr2), t
        assert i1.keys() == i2.keys()
        for k in i1:
            assert np.array_equal(i1[k], i2[k]), (t, k)
        ends += int(te1.sum() + tr1.sum())
    assert ends > 10   # autoresets were exercised
    two.close()


def test_num_threads_is_validated():
    for bad in (0, -1, 1.5, "2", True):
        with pytest.raises(ValueError, match="num_threads"):
            gym.make_vec("BalArm-v0", num_envs=2, vectorization_mode="vector_entry_point", num_threads=bad)

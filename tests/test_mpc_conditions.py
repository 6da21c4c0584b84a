"""The two MPCs under the env's real conditions: the delay (a prediction through the queued commands), the
moving ground (the oracle's rollouts see the true disturbance row) and the sensor noise (the sensor-only
MPC's filter). Short episodes; the numbers they compare are in the MPC package's docs."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import balarm_env  # noqa: F401
from balarm_env.envs.conditions import ROUGH_SENSOR_NOISE, SENSOR_NAMES, Levels
from balarm_env.evaluation import episode_metrics, run_episode
from balarm_env.physics import DEFAULT_DT
from balarm_env.physics import kernel as K
from baselines import make_controller
from baselines.mpc import MPC, MPCConfig, MPCOracle, OracleMPCConfig, SensorMPCConfig
from baselines.mpc.estimator import ahead, filter_gains

STEPS = 300
ROUGH_NOISE = dict(zip(SENSOR_NAMES, ROUGH_SENSOR_NOISE))   # BalArmRough-v0's top noise on every sensor


def _run(policy, steps=STEPS, seed=0, env_id="BalArm-v0", **env_kw):
    env = gym.make(env_id, max_episode_steps=steps, **env_kw)
    tr = run_episode(env, policy, seed)
    env.close()
    return episode_metrics(tr), tr


class _BlindOracle(MPCOracle):
    """The oracle with its rollouts on an ideal plant (NO_DISTURBANCE): what it did before it saw the road."""

    def _solve(self, x0, t0, plan, P, U, cfg, n_iter, mu, D=K.NO_DISTURBANCE):
        return super()._solve(x0, t0, plan, P, U, cfg, n_iter, mu)


@pytest.mark.parametrize("name", ["mpc-oracle", "mpc"])
def test_delay_compensation_holds_the_pitch(name):
    """With action_delay=2 the MPC that predicts through its queued commands stays within 5 % of its RMS
    pitch without a delay (measured: 0.824 / 0.826 against 0.809 / 0.811 mrad); ignoring the queue it
    oscillates (about 19 mrad)."""
    ideal, _ = _run(make_controller(name, "BalArm-v0"))
    comp, _ = _run(make_controller(name, "BalArm-v0"), action_delay=2)
    blind, _ = _run(make_controller(name, "BalArm-v0", delay_compensation=False), action_delay=2)
    assert comp["failures"] == 0
    assert comp["rms_pitch"] < 1.05 * ideal["rms_pitch"], (comp["rms_pitch"], ideal["rms_pitch"])
    assert blind["rms_pitch"] > 5 * comp["rms_pitch"], (blind["rms_pitch"], comp["rms_pitch"])


def test_oracle_prediction_through_the_queue_is_the_envs_future():
    """The oracle's k-step prediction (true parameters, the true disturbance row, the torque lag, the env's
    substeps) is the state the env reaches k steps later, whatever is commanded meanwhile."""
    k = 3
    env = gym.make("BalArm-v0", action_delay=k, torque_lag=0.01, road_class="B", speed=0.5)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for n in range(40):
        env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        if n % 10 == 9:
            o = env.unwrapped.oracle_state
            x = o.state.copy()
            t, _ = ahead(x, o.time, o.plan.copy(), o.params.copy(), o.disturbance.copy(), o.pending.copy(),
                         o.applied_torque, o.levels.torque_lag, DEFAULT_DT, env.unwrapped.config.n_substeps)
            for _ in range(k):
                env.step(rng.uniform(-1, 1, 2).astype(np.float32))
            truth = env.unwrapped.oracle_state
            assert t == pytest.approx(truth.time, abs=1e-12)
            np.testing.assert_allclose(x, truth.state, rtol=1e-12, atol=1e-15)
    env.close()


def test_oracle_rollouts_see_the_road():
    """On a road the oracle's solver rolls out with the true disturbance row (and measures the bounce from
    the ground, as the reward does): that holds the pitch far better than the same oracle on an ideal plant
    (measured: 2.75 against 7.72 mrad over 3 s)."""
    road = {"road_class": "A", "speed": 0.3}
    seeing, _ = _run(make_controller("mpc-oracle", "BalArm-v0"), **road)
    blind, _ = _run(_BlindOracle(), **road)
    assert seeing["rms_pitch"] < 0.5 * blind["rms_pitch"], (seeing["rms_pitch"], blind["rms_pitch"])


def test_noise_filter_calms_the_sensor_mpc():
    """Under BalArmRough-v0's top sensor noise the filter halves the torque's step-to-step jitter and does
    not lose pitch (measured: 3.5 against 7.8 N m RMS per step; 0.801 against 0.855 mrad)."""
    res = {}
    for filt in (True, False):
        m, tr = _run(make_controller("mpc", "BalArm-v0", noise_filter=filt), sensor_noise=ROUGH_NOISE)
        res[filt] = (m["rms_pitch"], float(np.sqrt(np.mean(np.diff(tr["tau3"]) ** 2))))
    assert res[True][1] < 0.6 * res[False][1], res
    assert res[True][0] <= res[False][0], res


def test_data_sheet_and_filter_gains():
    """The sensor-only MPC knows its bound env's delay, lag and noise levels (none unbound); its gains are 1
    (the measurement as it is) without noise and below 1 on the noisy entries."""
    c = make_controller("mpc", "BalArm-v0")
    assert c.data_sheet() == Levels()
    env = gym.make("BalArm-v0", action_delay=2, sensor_noise={"pitch": 0.02})
    c.bind(env)
    env.reset(seed=0)
    assert c.data_sheet().action_delay == 2
    np.testing.assert_array_equal(filter_gains(Levels().sensor_noise, 6.0), 1.0)
    g = filter_gains(c.data_sheet().sensor_noise, 6.0)
    assert 0 < g[K.X_TH] < 1 and np.all(np.delete(g, K.X_TH) == 1.0)
    state = np.zeros((1, c.state_size))
    obs = env.unwrapped._engine.obs[0].astype(np.float32)
    _, state = c.predict(obs, state, np.ones(1, bool))
    assert isinstance(c, MPC) and c.state_size == state.shape[1]
    env.close()


@pytest.mark.parametrize("cls", [MPCConfig, SensorMPCConfig, OracleMPCConfig])
def test_switches_are_validated(cls):
    assert cls().delay_compensation is True
    with pytest.raises(ValueError, match="delay_compensation"):
        cls(delay_compensation=1)
    if cls is OracleMPCConfig:
        assert cls().push_preview is True
        assert cls().road_preview is True
        with pytest.raises(ValueError, match="push_preview"):
            cls(push_preview=0)
        with pytest.raises(ValueError, match="road_preview"):
            cls(road_preview="no")
    else:
        for k in ("push_preview", "road_preview"):   # only the oracle sees a push or the road coming
            with pytest.raises(TypeError, match=k):
                cls.from_kwargs({k: False})
    if cls is SensorMPCConfig:
        assert cls().noise_filter is True
        with pytest.raises(ValueError, match="noise_filter"):
            cls(noise_filter="yes")


def test_oracle_without_push_preview_acts_as_before_until_the_first_pulse():
    """``push_preview=False``: the oracle's rollouts lose the pulse acting now. Until the episode's first
    pulse its actions are the default oracle's bit for bit; from the step it first sees one, they differ."""
    kw = dict(max_episode_steps=STEPS, push_torque=5.0)
    envs = [gym.make("BalArm-v0", **kw), gym.make("BalArm-v0", **kw)]
    ctrls = [make_controller("mpc-oracle", envs[0], horizon=30, reset_iterations=5),
             make_controller("mpc-oracle", envs[1], horizon=30, reset_iterations=5, push_preview=False)]
    for c, e in zip(ctrls, envs):
        c.bind(e)
    obs = [e.reset(seed=3)[0] for e in envs]
    states: list = [None, None]
    first = None
    for n in range(STEPS):
        pulse = envs[0].unwrapped.oracle_state.disturbance[K.D_PUSH_A] != 0.0
        out = [c.predict(o, st, np.array([n == 0])) for c, o, st in zip(ctrls, obs, states)]
        acts, states = [a for a, _ in out], [st for _, st in out]
        if first is None and pulse:
            first = n
            assert not np.array_equal(acts[0], acts[1]), n
            break
        np.testing.assert_array_equal(acts[0], acts[1])
        obs = [e.step(a)[0] for e, a in zip(envs, acts)]
    assert first is not None and first > 0, "no push pulse in the episode: pick another seed"


def test_oracle_without_road_preview_plans_on_the_ground_held_where_it_is(monkeypatch):
    """``road_preview=False``: each solve's disturbance row is a still ground at the heights the true row
    gives under each support now, with no road; on a flat ground the oracle is the default, bit for bit."""
    seen = []
    solve = MPCOracle._solve

    def spy(self, x0, t0, plan, P, U, cfg, n_iter, mu, D=K.NO_DISTURBANCE):
        seen.append((t0, D.copy(), self._env.unwrapped.oracle_state.disturbance.copy(), P[0].copy()))
        return solve(self, x0, t0, plan, P, U, cfg, n_iter, mu, D)

    monkeypatch.setattr(MPCOracle, "_solve", spy)
    opts = dict(horizon=30, reset_iterations=5)
    m, _ = _run(make_controller("mpc-oracle", "BalArm-v0", road_preview=False, **opts), steps=60,
                road_class="B", speed=0.5)
    assert len(seen) == 60 and m["failures"] == 0
    fronts = []
    for t0, D, true, p in seen[::10]:
        g1, _, g2, _, _ = K.ground_at(true, t0, p)
        assert D.shape == (1, K.D_TABLE) and D[0, K.D_SPEED] == 0.0 and not D[0, K.D_ROAD]
        assert (D[0, K.D_OFF1], D[0, K.D_OFF2]) == (g1, g2)
        fronts.append(g1)
    assert fronts[0] == 0.0 and fronts[-1] != 0.0   # the road fades in from zero: the ground it holds moves
    seen.clear()
    _, tr = _run(make_controller("mpc-oracle", "BalArm-v0", road_preview=False, **opts), steps=60)
    monkeypatch.setattr(MPCOracle, "_solve", solve)
    _, tr_ref = _run(make_controller("mpc-oracle", "BalArm-v0", **opts), steps=60)
    np.testing.assert_array_equal(tr["tau3"], tr_ref["tau3"])

"""The MPC baselines: bounds, sensor-only information, short-episode performance, configuration errors."""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import balarm_env  # noqa: F401
from balarm_env.evaluation import episode_metrics, run_episode
from balarm_env.physics import MotionPlan, Segment
from baselines import CONTROLLERS, make_controller
from baselines.mpc import fit_plan

SHORT = {"horizon": 20, "reset_iterations": 3}


def _episode(env, policy, steps, seed=0, options=None):
    if hasattr(policy, "bind"):
        policy.bind(env)
    obs, info = env.reset(seed=seed, options=options)
    state, start = None, np.ones(1, bool)
    acts, infos, observations = [], [], [obs]
    for _ in range(steps):
        a, state = policy.predict(obs, state, start)
        start = np.zeros(1, bool)
        obs, _, term, trunc, info = env.step(a)
        acts.append(np.asarray(a))
        infos.append(info)
        observations.append(obs)
        if term or trunc:
            break
    return np.array(acts), infos, observations


def test_registered():
    assert {"mpc", "mpc-oracle"} <= set(CONTROLLERS)


@pytest.mark.parametrize("name", ["mpc", "mpc-oracle"])
def test_actions_inside_action_space_and_torque_limit(name):
    env = gym.make("BalArmRandom-v0")
    acts, infos, _ = _episode(env, make_controller(name, "BalArmRandom-v0", **SHORT), 40, seed=4)
    assert acts.shape == (40, 2) and acts.dtype == np.float32
    assert np.all(acts >= -1.0) and np.all(acts <= 1.0)
    tau_max = env.unwrapped.config.params.tau_max
    assert max(abs(i["tau3"]) for i in infos) <= tau_max
    assert all(env.action_space.contains(a) for a in acts)


def test_fixed_mass_env_has_no_valve():
    env = gym.make("BalArmFixedMass-v0")
    acts, infos, _ = _episode(env, make_controller("mpc", "BalArmFixedMass-v0", **SHORT), 10)
    assert acts.shape == (10, 1)
    assert all(i["valve_opening"] == 0.0 for i in infos)


def test_mpc_reads_only_the_observation():
    """The same observations give the same actions, whatever the env the MPC was bound to or run beside."""
    env = gym.make("BalArmRandom-v0")
    _, _, observations = _episode(env, make_controller("pi-fixed", "BalArmRandom-v0"), 25, seed=3)
    other = gym.make("BalArmRandom-v0")
    other.reset(seed=99, options={"payload_mass": 14.0, "stiffness_scale": (0.8, 1.2)})
    runs = []
    for bound in (env, other, None):
        c = make_controller("mpc", "BalArmRandom-v0", **SHORT)
        if bound is not None:
            c.bind(bound)
        state, start, acts = None, np.ones(1, bool), []
        for obs in observations:
            a, state = c.predict(obs, state, start)
            start = np.zeros(1, bool)
            acts.append(a)
        runs.append(np.array(acts))
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0], runs[2])


def test_both_mpcs_beat_pi_fixed_on_a_short_paper_episode():
    steps = 250
    rms = {}
    for name in ("pi-fixed", "mpc", "mpc-oracle"):
        env = gym.make("BalArm-v0")
        _, infos, _ = _episode(env, make_controller(name, "BalArm-v0"), steps)
        assert len(infos) == steps
        rms[name] = math.sqrt(np.mean([i["pitch"] ** 2 for i in infos]))
    assert rms["mpc"] < 0.8 * rms["pi-fixed"], rms
    assert rms["mpc-oracle"] < 0.8 * rms["pi-fixed"], rms


@pytest.mark.parametrize("kw,err,match", [
    ({"horizon": 0}, ValueError, "horizon"),
    ({"horizon": -5}, ValueError, "horizon"),
    ({"horizon": 2.5}, ValueError, "integer"),
    ({"pitch_weight": -1.0}, ValueError, "pitch_weight"),
    ({"terminal_weight": -0.1}, ValueError, "terminal_weight"),
    ({"torque_weight": float("nan")}, ValueError, "finite"),
    ({"pitch_scale": 0.0}, ValueError, "pitch_scale"),
    ({"horizon": "long"}, ValueError, "horizon"),
    ({"horizn": 10}, TypeError, "valid options"),
])
@pytest.mark.parametrize("name", ["mpc", "mpc-oracle"])
def test_bad_configuration(name, kw, err, match):
    with pytest.raises(err, match=match):
        make_controller(name, "BalArm-v0", **kw)


def test_unbound_oracle_fails_loudly():
    env = gym.make("BalArm-v0")
    obs, _ = env.reset(seed=0)
    with pytest.raises(RuntimeError, match="bind"):
        make_controller("mpc-oracle", "BalArm-v0").predict(obs)


def test_oracle_in_the_harness():
    env = gym.make("BalArm-v0", max_episode_steps=20)
    m = episode_metrics(run_episode(env, make_controller("mpc-oracle", "BalArm-v0", **SHORT), seed=0))
    assert m["failures"] == 0 and np.isfinite(m["return"])


@pytest.mark.parametrize("shape,now", [("quintic", 0.3), ("quintic", 1.9), ("cycloidal", 2.5), ("quintic", 3.7)])
def test_fit_plan_recovers_a_move_from_its_preview(shape, now):
    plan = MotionPlan(0.2, -1.0, [Segment(1.0, 3.5, 0.2, 0.9, shape)], [Segment(1.0, 3.5, -1.0, -1.6, shape)])
    pos = np.array([[plan.evaluate(now + h)[0][j] for h in (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)] for j in range(2)])
    vel = plan.evaluate(now)[1]
    out = np.empty((2, 1, 5))
    fit_plan(pos, vel, out)
    fitted = MotionPlan(0.0, 0.0)
    fitted.array = out
    for h in (0.0, 0.25, 0.5, 0.8):
        q_true, qd_true, _ = plan.evaluate(now + h)
        q_fit, qd_fit, _ = fitted.evaluate(h)
        np.testing.assert_allclose(q_fit, q_true, atol=2e-3 if h <= 0.5 else 2e-2)
        np.testing.assert_allclose(qd_fit, qd_true, atol=1e-2 if h <= 0.5 else 5e-2)   # rad/s


def test_rms_pitch_after_1s_metric():
    n = 1000
    t = 0.01 * np.arange(1, n + 1)
    pitch = np.where(t < 1.0 - 1e-9, 0.01, 0.001)
    z = np.zeros(n)
    trace = dict(reward=z, pitch=pitch, bounce=z, t_arms=z, tau3=z, q3_rate=z, fluid_mass=z, time=t, t_arms0=0.0,
                 fluid0=0.0, failed=False)
    m = episode_metrics(trace)
    assert m["rms_pitch_after_1s"] == pytest.approx(0.001)
    assert m["rms_pitch"] > 0.003


# ---- the estimator of `mpc`: its state row's layout, and its estimates against the true task ----

@pytest.mark.parametrize("nx", [None, 5, 13])
@pytest.mark.parametrize("horizon", [1, 20, 100])
def test_state_layout_slots_are_contiguous_and_disjoint(nx, horizon):
    """Every slot of the sensor-only MPC's state row starts where the one before it ends (no gap, no
    overlap), from 0 to the row's size, for the kernel's NX and for other state sizes; the sized slots
    follow NX, MAX_ACTION_DELAY and the horizon."""
    from balarm_env.envs.config import MAX_ACTION_DELAY
    from balarm_env.physics import kernel as K
    from baselines.mpc.estimator import MAIN_STATES, PLAN_NUMBERS, StateLayout, state_layout
    from baselines.mpc.solver import NU
    n = K.NX if nx is None else nx
    L = state_layout(horizon) if nx is None else StateLayout.build(horizon, nx=nx)
    slots = L.slots()
    assert list(slots) == [f for f in StateLayout.__dataclass_fields__ if f != "size"]   # every slot, in order
    end = 0
    for name, s in slots.items():
        assert s.start == end and s.stop >= s.start and s.step is None, (name, s, end)
        end = s.stop
    assert end == L.size
    covered = np.zeros(L.size, int)
    for s in slots.values():
        covered[s] += 1
    assert np.all(covered == 1)   # each number of the row in exactly one slot
    sizes = {k: s.stop - s.start for k, s in slots.items()}
    assert sizes["xprev"] == sizes["gain"] == n
    assert sizes["mgain"] == MAIN_STATES and sizes["plan"] == 2 * PLAN_NUMBERS
    assert sizes["queue"] == 2 * MAX_ACTION_DELAY and sizes["u"] == NU * horizon
    assert all(v == 1 for k, v in sizes.items() if k not in ("xprev", "gain", "mgain", "plan", "queue", "u"))
    if nx is None:   # the controller's row is this layout's
        c = make_controller("mpc", "BalArm-v0", horizon=horizon)
        assert c.layout == L and c.state_size == L.size
    else:            # another NX moves every slot after the first sized by it
        ref = state_layout(horizon)
        shift = nx - K.NX
        assert L.yoff == ref.yoff + shift and L.mgain.start == ref.mgain.start + 2 * shift
        assert L.size == ref.size + 2 * shift



def _estimates_over(env, ctl, steps, seed, options, perturb=None):
    """(true task, static bounce, [(payload, delta, model bounce) after each step's estimate update])."""
    from balarm_env.physics import kernel as K
    L = ctl.layout
    obs, info = env.reset(seed=seed, options=options)
    y_static = env.unwrapped._engine.X[0, K.X_Y] - info["bounce"]    # the true static bounce of the start
    state, out = None, []
    for k in range(steps):
        a, state = ctl.predict(obs, state)
        s = state[0]
        if k == 0 and perturb:
            s[L.delta] += perturb[0]
            s[L.yoff] += perturb[1]
        out.append((s[L.payload], s[L.delta], s[L.y0] + s[L.yoff]))
        obs, _, te, _, _ = env.step(a)
        assert not te
    return env.unwrapped.task, y_static, np.array(out)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_mpc_estimates_approach_the_true_task(seed):
    """On random tasks whose springs keep the nominal total stiffness (the estimator's model class: only the
    asymmetry k1 = k (1 + d), k2 = k (1 - d) is unknown): the payload read off the arm force equals the true
    payload (1e-5 kg); the asymmetry fitted to the start's pitch equals the true d (2e-3) and the model's
    absolute bounce the true static bounce (2 um); they stay so at rest and within 0.02 and 5 um over 3 s of
    the task's moves (the preview-fitted plan's error leaks into the rate residuals there).  Then, on
    the same task with the arm still, estimates knocked off by 0.1 and 300 um are tracked back by the
    Gauss-Newton steps: within 1e-3 and 1 um after 1 s."""
    from balarm_env.physics import MotionPlan
    rng = np.random.default_rng(seed)
    d = float(rng.uniform(-0.15, 0.15))
    env = gym.make("BalArmRandom-v0")
    ctl = make_controller("mpc", "BalArmRandom-v0", **SHORT)
    task, y_static, est = _estimates_over(env, ctl, 300, seed, {"stiffness_scale": (1 + d, 1 - d)})
    p = task.params
    assert (p.spring_k1 - p.spring_k2) / (p.spring_k1 + p.spring_k2) == pytest.approx(d)
    assert np.abs(est[:, 0] - p.payload_mass).max() < 1e-5
    assert abs(est[0, 1] - d) < 2e-3 and abs(est[0, 2] - y_static) < 2e-6
    rest = int(task.plan.segments[0][0].t_start / 0.01)          # steps before the first move
    assert 20 <= rest < 200                                          # the arm moved within the 3 s
    assert np.abs(est[:rest, 1] - d).max() < 2e-3                    # at rest: the fit holds
    assert np.abs(est[:, 1] - d).max() < 2e-2 and np.abs(est[:, 2] - y_static).max() < 5e-6   # moving: close

    still = {"stiffness_scale": (1 + d, 1 - d), "plan": MotionPlan(*task.plan.starts, [], []),
             "payload_mass": p.payload_mass, "fluid_start": task.fluid_start}
    _, y_static, est = _estimates_over(env, ctl, 100, seed, still, perturb=(0.1, 3e-4))
    assert abs(est[0, 1] - d) > 0.09 and abs(est[0, 2] - y_static) > 2.9e-4   # knocked off ...
    assert abs(est[-1, 1] - d) < 1e-3 and abs(est[-1, 2] - y_static) < 1e-6     # ... and tracked back

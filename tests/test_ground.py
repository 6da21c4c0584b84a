"""Moving ground, pushes and BalArmRough-v0 (the second half of the real conditions).

What the model's documentation says about the ground and the pushes, computed: a flat profile changes no
bit; a static offset shifts the equilibrium as the springs say; the rear support sees the front's ground
delayed by (h1 + h2) / speed; the generated profile's PSD is its ISO 8608 class's; the pushes' rate, width
and size; the RK4 step against a tight reference with the ground moving; Rough's draws, determinism,
vector = single and both env checkers."""
from __future__ import annotations

import itertools
import math

import gymnasium as gym
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import balarm_env  # noqa: F401
from balarm_env.envs import EnvConfig, Levels, RoughLevels
from balarm_env.envs.conditions import (
    PUSH_RATE,
    PUSH_WIDTH,
    ROAD_BAND,
    ROAD_CLASSES,
    ROAD_SAMPLES,
    ROAD_SPACING,
    disturbance_row,
    road_profile,
    road_psd,
)
from balarm_env.envs.core import BatchEngine, Task
from balarm_env.envs.rows import R_Y0
from balarm_env.physics import DEFAULT_DT, MotionPlan, Params
from balarm_env.physics import kernel as K
from conftest import step_vector_beside_singles

WIDTH = K.D_TABLE + 2 * ROAD_SAMPLES


def _engine_run(levels: Levels | None, steps: int, d_edit=None, seed: int = 0, tau=None, still: bool = False):
    """Row 0 of an engine on BalArm-v0's task (``still``: its start, the main arm held there), under
    levels, holding the start's torque (or tau); the states and sensor rows after each step."""
    env = gym.make("BalArm-v0").unwrapped
    env.reset(seed=0)
    task = env.task
    if still:
        q1, q2 = task.plan.starts
        task = Task(task.params, MotionPlan(q1, q2), task.q3_start, task.fluid_start)
    e = BatchEngine(1, env.config, with_road=True)
    e.reset_row(0, task, seed, levels)
    if d_edit is not None:
        d_edit(e.D[0])
    X, S = [], []
    hold = float(e.act[0, 0]) if tau is None else tau
    for _ in range(steps):
        e.act[0] = (hold, 0.0)
        assert e.step()
        X.append(e.X[0].copy())
        S.append(e.S[0].copy())
    return np.array(X), np.array(S), e


def test_a_profile_of_zero_amplitude_is_bit_identical_to_no_ground():
    """Road and bump on, their table and height zeroed: the same bits as the flat ground."""
    flat, sflat, _ = _engine_run(None, 300)

    def zero(d):
        d[K.D_TABLE:] = 0.0
        d[K.D_BUMP_H] = 0.0
    lv = Levels(road_class="C", speed=2.0)
    X, S, _ = _engine_run(lv, 300, zero)
    assert np.array_equal(X, flat) and np.array_equal(S, sflat)
    X2, _, _ = _engine_run(lv, 300)   # (and the real road does move it)
    assert np.abs(X2[:, K.X_Y] - flat[:, K.X_Y]).max() > 1e-5


def test_a_uniform_static_ground_offset_shifts_the_equilibrium_by_exactly_the_offset():
    """g1 = g2 = g0: the start's state with y + g0 is the equilibrium, and the whole episode (the arm
    moving on its plan) is the flat ground's shifted up by g0, theta and every rate unchanged (to rounding)."""
    g0 = 0.004
    flat, _, _ = _engine_run(None, 400)
    env = gym.make("BalArm-v0").unwrapped
    env.reset(seed=0)
    e = BatchEngine(1, env.config, with_road=True)
    e.reset_row(0, env.task)
    e.D[0, K.D_OFF1] = e.D[0, K.D_OFF2] = g0
    e.X[0, K.X_Y] += g0
    hold = float(e.act[0, 0])
    f = BatchEngine(1, env.config)
    f.reset_row(0, env.task)
    X, bounce, flat_bounce = [], [], []
    for _ in range(400):
        e.act[0] = f.act[0] = (hold, 0.0)
        e.step()
        f.step()
        X.append(e.X[0].copy())
        bounce.append(e.info_row(0)["bounce"])
        flat_bounce.append(f.info_row(0)["bounce"])
    X = np.array(X)
    assert np.abs(X[:, K.X_Y] - g0 - flat[:, K.X_Y]).max() < 1e-12
    # bounce is measured from the ground under the base: the same as on the flat ground
    assert np.abs(np.array(bounce) - flat_bounce).max() < 1e-12
    others = [i for i in range(K.NX) if i != K.X_Y]
    assert np.abs(X[:, others] - flat[:, others]).max() < 1e-10
    assert np.abs(flat[:, K.X_TH] - flat[0, K.X_TH]).max() > 1e-4   # (the episode does move)


def _settle_locked(d_edit=None, steps: int = 3000) -> np.ndarray:
    """The still task's state after ``steps`` with the compensating joint held at its start by a stiff PD
    loop (so the arms turn rigidly with the base)."""
    env = gym.make("BalArm-v0").unwrapped
    env.reset(seed=0)
    q1, q2 = env.task.plan.starts
    task = Task(env.task.params, MotionPlan(q1, q2), env.task.q3_start, env.task.fluid_start)
    e = BatchEngine(1, env.config, with_road=True)
    e.reset_row(0, task)
    if d_edit is not None:
        d_edit(e.D[0])
    tmax = env.task.params.tau_max
    hold = float(e.act[0, 0]) * tmax
    for _ in range(steps):
        x = e.X[0]
        e.act[0] = ((hold - 2000.0 * (x[K.X_Q3] - task.q3_start) - 60.0 * x[K.X_Q3D]) / tmax, 0.0)
        e.step()
    return e.X[0].copy()


def test_unequal_static_offsets_shift_the_equilibrium_as_the_stiffness_matrix_says():
    """(g1, g2), the arms held rigid: the settled shift is K^-1 [k1 g1 + k2 g2, h1 k1 g1 - h2 k2 g2] up to
    the change of the arms' gravity moments with theta (a few per cent of the pitch stiffness)."""
    p = Params()
    g1, g2 = 0.002, -0.001

    def offset(d):
        d[K.D_OFF1], d[K.D_OFF2] = g1, g2
    flat, x = _settle_locked(), _settle_locked(offset)
    k1, k2, h1, h2 = p.spring_k1, p.spring_k2, p.spring_h1, p.spring_h2
    Km = np.array([[k1 + k2, k1 * h1 - k2 * h2], [k1 * h1 - k2 * h2, k1 * h1 ** 2 + k2 * h2 ** 2]])
    dy, dth = np.linalg.solve(Km, [k1 * g1 + k2 * g2, h1 * k1 * g1 - h2 * k2 * g2])
    got_dy, got_dth = x[K.X_Y] - flat[K.X_Y], x[K.X_TH] - flat[K.X_TH]
    assert abs(got_dth - dth) < 0.10 * abs(dth), (got_dth, dth)
    assert abs(got_dy - dy) < 0.10 * abs(dy) + 0.1 * h1 * abs(dth), (got_dy, dy)
    assert abs(x[K.X_THD]) < 1e-6   # settled


@pytest.mark.parametrize("speed", [0.3, 2.0])
def test_the_rear_support_sees_the_fronts_ground_delayed(speed):
    p = Params().to_array()
    lv = Levels(road_class="B", speed=speed, bump_height=0.004, bump_length=0.25)
    d = disturbance_row(lv, 123, WIDTH)
    lag = (p[K.P_H1] + p[K.P_H2]) / speed
    for t in np.linspace(0.0, 10.0, 2001):
        _g1, _g1d, g2, g2d, _ = K.ground_at(d, float(t), p)
        f1, f1d, _, _, _ = K.ground_at(d, float(t - lag), p)
        assert abs(g2 - f1) < 1e-12 and abs(g2d - f1d) < 1e-10, t
    # the rate is the height's time derivative (central differences, away from the bump's kinks)
    h = 1e-6
    for t in np.linspace(0.05, 10.0, 301):
        up, down = K.ground_at(d, float(t + h), p), K.ground_at(d, float(t - h), p)
        g = K.ground_at(d, float(t), p)
        s = speed * t - d[K.D_BUMP_S]
        if abs(s) < 1e-4 or abs(s - 0.25) < 1e-4:
            continue
        assert abs((up[0] - down[0]) / (2 * h) - g[1]) < 1e-5 * (1 + abs(g[1])), t
    # zero before the road starts under the rear support, at rest at t = 0
    assert K.ground_at(d, 0.0, p)[:4] == (0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("road_class", sorted(ROAD_CLASSES))
def test_the_generated_profile_has_its_iso8608_psd_within_10_percent(road_class):
    """The ground the stepper sees (the interpolated table, read through the kernel at 0.01 m over one
    period of the road), its periodogram averaged in ten log-spaced bands of the standard's band: within
    10 % of G_d(n) = G_d(n0) (n / n0)^-2 in every band."""
    p = Params().to_array()
    d = disturbance_row(Levels(road_class=road_class, speed=1.0), 7, WIDTH)
    L = ROAD_SAMPLES * ROAD_SPACING
    ds = 0.01
    n_pts = round(L / ds)
    s0 = 10.0   # (beyond the fade-in)
    g = np.array([K.ground_at(d, s0 + j * ds, p)[0] for j in range(n_pts)])
    spec = np.fft.rfft(g)
    n = np.arange(len(spec)) / L
    psd = 2.0 * np.abs(spec) ** 2 / (n_pts ** 2) * L   # one-sided, [m^3]
    edges = np.geomspace(ROAD_BAND[0] * 1.2, ROAD_BAND[1] * 0.98, 11)
    for lo, hi in itertools.pairwise(edges):
        band = (n >= lo) & (n < hi)
        assert band.sum() >= 1
        ratio = psd[band].mean() / road_psd(road_class, n[band]).mean()
        assert abs(ratio - 1.0) < 0.10, (road_class, lo, hi, ratio)
    # and nothing outside the band
    out = (n > ROAD_BAND[1] * 1.05)
    assert psd[out].sum() < 1e-6 * psd.sum()


def test_the_road_table_is_the_sum_of_its_harmonics():
    h, slope = road_profile("C", np.random.default_rng(0))
    assert h.shape == slope.shape == (ROAD_SAMPLES,)
    L = ROAD_SAMPLES * ROAD_SPACING
    # slopes: the table's spectral derivative equals a fine central difference of the harmonic sum
    spec = np.fft.rfft(h)
    k = np.arange(len(spec))
    s = 3.3
    val = (spec[0].real + 2 * np.sum((spec[1:] * np.exp(2j * np.pi * k[1:] * s / L)).real)) / ROAD_SAMPLES
    der = 2 * np.sum((spec[1:] * 2j * np.pi * k[1:] / L * np.exp(2j * np.pi * k[1:] * s / L)).real) / ROAD_SAMPLES
    j = round(s / ROAD_SPACING)
    assert abs(val - h[j]) < 1e-12 and abs(der - slope[j]) < 1e-10
    # the class's RMS from the PSD integral over the band
    rms = math.sqrt(ROAD_CLASSES["C"] * 0.1 ** 2 * (1 / ROAD_BAND[0] - 1 / ROAD_BAND[1]))
    assert abs(h.std() / rms - 1) < 0.15


def test_pushes_have_their_rate_width_and_size():
    """1000 s of pushes (100 envs x 10 s): the pulses' arrival rate (while none acts), their width and
    the standard deviation of their peaks."""
    sigma = 4.0
    v = gym.make_vec("BalArm-v0", num_envs=100, vectorization_mode="vector_entry_point", push_torque=sigma)
    v.reset(seed=0)
    e = v.unwrapped.engine
    hold = e.act[:, 0].copy()
    peaks, starts, chances = [], 0, 0
    for _ in range(1000):
        # a step may start a pulse where none acts at its start time (and the row is not being reset)
        free = (e.T < e.D[:, K.D_PUSH_T0] + e.D[:, K.D_PUSH_W]) == 0
        free &= ~v.unwrapped._needs_reset
        before = e.D[:, K.D_PUSH_T0].copy()
        v.step(np.stack([hold, np.zeros(100)], 1).astype(np.float32))
        new = free & (e.D[:, K.D_PUSH_T0] != before)
        peaks += list(e.D[new, K.D_PUSH_A])
        starts += int(new.sum())
        chances += int(free.sum())
    assert np.all(e.D[:, K.D_PUSH_W] == PUSH_WIDTH)
    peaks = np.array(peaks)
    rate = starts / (chances * DEFAULT_DT)
    assert starts > 300 and abs(rate / PUSH_RATE - 1) < 0.15, (starts, rate)
    assert abs(peaks.std() / sigma - 1) < 0.15 and abs(peaks.mean()) < 0.3 * sigma
    v.close()


def test_a_push_acts_on_the_pitch_row_alone():
    """The push's effect on the accelerations is M^-1 (0, P, 0) over the free coordinates (y, theta, q3),
    and the error torque (the arms' moment on the base) does not include it."""
    env = gym.make("BalArm-v0").unwrapped
    env.reset(seed=0)
    o = env.oracle_state
    x, plan, p = o.state.copy(), o.plan.copy(), o.params.copy()
    d0 = np.zeros(K.D_TABLE)
    d1 = d0.copy()
    d1[K.D_PUSH_A], d1[K.D_PUSH_T0], d1[K.D_PUSH_W] = 7.0, 0.0, PUSH_WIDTH
    t = PUSH_WIDTH / 2   # the pulse's peak
    a0, a1 = np.zeros(K.NX), np.zeros(K.NX)
    x[K.X_THD] = 0.01
    K.derivative_disturbed(t, x, 3.0, 0.0, plan, p, d0, a0)
    K.derivative_disturbed(t, x, 3.0, 0.0, plan, p, d1, a1)
    q = np.array([x[K.X_Y], x[K.X_TH], *(K.plan_eval(plan, j, t)[0] for j in (0, 1)), x[K.X_Q3]])
    qd = np.array([x[K.X_YD], x[K.X_THD], *(K.plan_eval(plan, j, t)[1] for j in (0, 1)), x[K.X_Q3D]])
    M, b = np.zeros((5, 5)), np.zeros(5)
    K.mass_bias(q, qd, x[K.X_MF], p, M, b)
    free = [0, 1, 4]
    expect = np.linalg.solve(M[np.ix_(free, free)], [0.0, 7.0, 0.0])
    got = np.array([a1[K.X_YD] - a0[K.X_YD], a1[K.X_THD] - a0[K.X_THD], a1[K.X_Q3D] - a0[K.X_Q3D]])
    assert np.allclose(got, expect, rtol=1e-9, atol=1e-12)


def test_rk4_with_the_ground_moving_tracks_a_tight_reference():
    """The env's RK4 (2.5 ms substeps) on class B at 1 m/s with a bump at 1 m, the main arm still and the
    compensating joint under a PD loop at 100 Hz, against DOP853 (rtol 1e-10) on the same right-hand side
    with the same held torques: the pitch within 1e-3 of its largest excursion over 3 s."""
    lv = Levels(road_class="B", speed=1.0, bump_height=0.003, bump_length=0.3)
    env = gym.make("BalArm-v0").unwrapped
    env.reset(seed=0)
    q1, q2 = env.task.plan.starts
    task = Task(env.task.params, MotionPlan(q1, q2), env.task.q3_start, env.task.fluid_start)
    e = BatchEngine(1, env.config, with_road=True)
    e.reset_row(0, task, 5, lv)
    e.D[0, K.D_BUMP_S] = 1.0
    d, plan, params = e.D[0].copy(), e.plans[0].copy(), e.P[0].copy()
    tmax = task.params.tau_max
    hold = float(e.act[0, 0]) * tmax
    y = e.X[0].copy()

    def torque(x):
        return hold - 400.0 * (x[K.X_Q3] - task.q3_start) - 40.0 * x[K.X_Q3D]

    def f(t, x, tau):
        dx = np.zeros(K.NX)
        K.derivative_disturbed(t, np.ascontiguousarray(x), tau, 0.0, plan, params, d, dx)
        return dx
    rk4, ref = [], []
    for k in range(300):
        e.act[0] = (torque(e.X[0]) / tmax, 0.0)
        e.step()
        rk4.append(e.X[0, K.X_TH])
        tau = torque(y)
        y = solve_ivp(f, (k * DEFAULT_DT, (k + 1) * DEFAULT_DT), y, method="DOP853", rtol=1e-10, atol=1e-13,
                      args=(tau,)).y[:, -1]
        ref.append(y[K.X_TH])
    rk4, ref = np.array(rk4), np.array(ref)
    swing = np.abs(ref - ref[0]).max()
    assert swing > 1e-4   # (the ground moves the base)
    assert np.abs(rk4 - ref).max() < 1e-3 * swing, (np.abs(rk4 - ref).max(), swing)


def test_bad_ground_values_give_one_line_errors_naming_the_keyword():
    for kw, name in [({"road_class": "A"}, "speed"), ({"road_class": "A", "speed": 0.0}, "speed"),
                     ({"bump_height": 0.01, "speed": 1.0}, "bump_length"),
                     ({"bump_height": 0.01, "bump_length": 0.2}, "speed"),
                     ({"road_class": "Z", "speed": 1.0}, "road_class")]:
        with pytest.raises(ValueError) as err:
            EnvConfig(**kw)
        assert name in str(err.value) and "\n" not in str(err.value), str(err.value)


# ---- BalArmRough-v0 ----

def test_rough_refuses_fixed_levels_and_scales_its_own():
    with pytest.raises(ValueError, match="sensor_noise"):
        gym.make("BalArmRough-v0", sensor_noise=0.1)
    with pytest.raises(ValueError, match="condition_scale"):
        gym.make("BalArmRough-v0", condition_scale=-1)
    with pytest.raises(TypeError, match="condition_scale"):
        gym.make("BalArmRandom-v0", condition_scale=1.0)
    off = gym.make("BalArmRough-v0", condition_scale=0.0)
    ref = gym.make("BalArmRandom-v0")
    _o1, _ = off.reset(seed=4)
    _o2, _ = ref.reset(seed=4)
    assert not off.unwrapped.levels.random and off.unwrapped.levels.action_delay == 0
    assert off.unwrapped.task.plan == ref.unwrapped.task.plan


def test_rough_draws_every_condition_within_its_documented_ranges():
    r = RoughLevels()
    rng = np.random.default_rng(0)
    draws = [r.draw(rng) for _ in range(2000)]
    delays = np.array([lv.action_delay for lv in draws])
    assert set(delays) == {0, 1, 2}
    lags = np.array([lv.torque_lag for lv in draws])
    assert lags.min() >= r.lag_range[0] and lags.max() <= r.lag_range[1]
    moving = np.array([lv.road_class is not None for lv in draws])
    assert abs(moving.mean() - r.road_probability) < 0.05
    speeds = np.array([lv.speed for lv in draws if lv.road_class])
    assert speeds.min() >= r.speed_range[0] and speeds.max() <= r.speed_range[1]
    bumps = np.array([lv.bump_height for lv in draws if lv.road_class])
    assert abs((bumps > 0).mean() - r.bump_probability) < 0.06 and bumps.max() <= r.bump_height_top
    noise = np.array([lv.sensor_noise for lv in draws])
    assert np.all(noise <= np.array(r.noise_top) + 1e-15) and noise[:, 1].max() > 0.9 * r.noise_top[1]
    pushes = np.array([lv.push_torque for lv in draws])
    assert pushes.max() <= r.push_top and pushes.mean() == pytest.approx(r.push_top / 2, rel=0.1)


def test_rough_is_deterministic_per_seed_and_the_vector_env_equals_single_envs():
    n, limit = 3, 80
    v = gym.make_vec("BalArmRough-v0", num_envs=n, vectorization_mode="vector_entry_point",
                     max_episode_steps=limit, observe_action=True)
    envs = [gym.make("BalArmRough-v0", max_episode_steps=limit, observe_action=True) for _ in range(n)]
    obs, _ = v.reset(seed=21)
    for i, e in enumerate(envs):
        assert np.array_equal(obs[i], e.reset(seed=21 + i)[0])
        assert v.unwrapped.engine.levels[i] == e.unwrapped.levels
    step_vector_beside_singles(v, envs, 200, np.random.default_rng(1), -0.3, 0.3)
    a, b = gym.make("BalArmRough-v0"), gym.make("BalArmRough-v0")
    assert np.array_equal(a.reset(seed=3)[0], b.reset(seed=3)[0]) and a.unwrapped.levels == b.unwrapped.levels
    v.close()


def test_both_env_checkers_pass_on_rough():
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check
    gym_check(gym.make("BalArmRough-v0").unwrapped, skip_render_check=True)
    sb3_check(gym.make("BalArmRough-v0"), warn=True)


def test_oracle_state_carries_the_levels_the_road_and_the_queue():
    env = gym.make("BalArmRandom-v0", action_delay=3, road_class="A", speed=0.4, torque_lag=0.01)
    env.reset(seed=2)
    o = env.oracle_state if hasattr(env, "oracle_state") else env.unwrapped.oracle_state
    assert o.levels.action_delay == 3 and o.pending.shape == (3, 2)
    assert o.disturbance[K.D_ROAD] == 1.0 and o.disturbance[K.D_SPEED] == 0.4
    cmds = [(0.1, 0.2), (0.3, -0.4), (0.5, 0.6)]
    for c in cmds:
        env.step(np.array(c, np.float32))
    assert np.allclose(env.unwrapped.oracle_state.pending, cmds, atol=1e-7)
    assert env.unwrapped.oracle_state.applied_torque != 0.0


def _ground_entries(obs, width_before: int) -> np.ndarray:
    """The ground's entries of observations, in physical units."""
    from balarm_env.envs.observation import GROUND_FIELDS
    return np.asarray(obs, np.float64)[..., width_before:] * np.array([f.scale for f in GROUND_FIELDS])


def test_observe_ground_reads_the_ground_now_and_ahead_and_changes_nothing_else():
    from balarm_env.envs.observation import NGROUND, NOBS_ACTION, NPREVIEW, PREVIEW_TIMES, decode
    kw = dict(road_class="A", speed=0.4, bump_height=0.004, bump_length=0.2, observe_action=True,
              observe_commands=2)
    env = gym.make("BalArmRandom-v0", observe_ground=True, **kw)
    plain = gym.make("BalArmRandom-v0", **kw)
    before = NOBS_ACTION + 4
    assert env.observation_space.shape == (before + NGROUND,)
    o, _ = env.reset(seed=5)
    q, _ = plain.reset(seed=5)
    u = env.unwrapped
    p = u._engine.P[0]   # (h1 + h2) / v = 0.4 m / 0.4 m/s = 1 s: 100 control steps
    from baselines import make_controller
    c, st = make_controller("pi-hydraulic", plain), None
    front, rear = [], []
    for k in range(300):
        # the entries before the ground's are the plain env's, bit for bit
        assert np.array_equal(o[:before], q), k
        t, d = float(u._engine.T[0]), u._engine.D[0]
        g1, g1d, g2, g2d, _ = K.ground_at(d, t, p)
        got = _ground_entries(o, before)
        assert got[0] == pytest.approx((g1 - g2) / 0.4, rel=1e-6, abs=1e-12)
        assert got[1:3] == pytest.approx([g1d, g2d], rel=1e-6, abs=1e-12)
        ahead = [K.ground_at(d, t + h, p) for h in PREVIEW_TIMES]
        assert got[3:3 + NPREVIEW] == pytest.approx([a[0] - g1 for a in ahead], rel=1e-6, abs=1e-12)
        front.append(got[3:3 + NPREVIEW])
        rear.append(got[3 + NPREVIEW:])
        a, st = c.predict(q, st, np.array([k == 0]))
        o, *_ = env.step(a)
        q, *_ = plain.step(a)
    # the rear's view ahead is the front's, one wheelbase's travel (100 steps) before: a recorded past
    front, rear = np.array(front), np.array(rear)
    assert np.abs(front).max() > 1e-5   # (the road moves)
    np.testing.assert_allclose(rear[100:], front[:-100], rtol=1e-6, atol=1e-12)
    r = decode(o, u.config.params.fluid_max)
    assert r.ground_slope[0] == pytest.approx(_ground_entries(o, before)[0])


def test_observe_ground_on_still_flat_ground_reads_zero_and_is_validated():
    from balarm_env.envs.observation import NGROUND, NOBS
    env = gym.make("BalArm-v0", observe_ground=True)
    o, _ = env.reset(seed=0)
    assert o.shape == (NOBS + NGROUND,) and not o[NOBS:].any()
    with pytest.raises(TypeError, match="observe_ground must be True or False"):
        gym.make("BalArm-v0", observe_ground="yes")


def test_observe_ground_vector_env_equals_single_envs_on_rough():
    n = 3
    v = gym.make_vec("BalArmRough-v0", num_envs=n, vectorization_mode="vector_entry_point",
                     max_episode_steps=60, observe_ground=True)
    envs = [gym.make("BalArmRough-v0", max_episode_steps=60, observe_ground=True) for _ in range(n)]
    obs, _ = v.reset(seed=2)
    for i, e in enumerate(envs):
        assert np.array_equal(obs[i], e.reset(seed=2 + i)[0])
    step_vector_beside_singles(v, envs, 150, np.random.default_rng(3), -0.3, 0.3)
    v.close()


# ---------------- the ground and the pushes in info; the static offsets' keywords ----------------

GROUND_INFO = ("ground_front", "ground_front_rate", "ground_rear", "ground_rear_rate", "push_torque")


def _held(env, steps, seed=0):
    """Step env holding its start's torque (valve shut); yield each step's info with the engine's rows then."""
    env.reset(seed=seed)
    e = env.unwrapped._engine
    hold = np.array([e.act[0, 0], 0.0], np.float32)
    for _ in range(steps):
        _, _, te, tr, info = env.step(hold)
        yield info, e
        if te or tr:
            return


def test_info_reports_the_ground_and_the_push_the_kernel_applies():
    """Road, bump, pushes and offsets on: each step's info holds kernel.ground_at at the step's end time, bit for
    bit, and the bounce is measured from the ground under the base COM that those heights give."""
    from baselines import make_controller
    env = gym.make("BalArm-v1", road_class="B", speed=0.5, bump_height=0.004, bump_length=0.2, push_torque=10.0,
                   ground_offset_front=0.001, ground_offset_rear=-0.001)
    pi, state = make_controller("pi-hydraulic", env), None
    obs, _ = env.reset(seed=2)
    e = env.unwrapped._engine
    pushed, moved = 0, 0
    for k in range(1000):
        a, state = pi.predict(obs, state=state, episode_start=np.array([k == 0]), deterministic=True)
        obs, _, te, _tr, info = env.step(a)
        d, p, x = e.D[0].copy(), e.P[0], e.X[0]
        want = K.ground_at(d, info["time"], p)
        assert tuple(info[k] for k in GROUND_INFO) == want
        g = (p[K.P_H2] * want[0] + p[K.P_H1] * want[2]) / (p[K.P_H1] + p[K.P_H2])
        assert info["bounce"] == x[K.X_Y] - e.B[0, R_Y0] - g
        pushed += info["push_torque"] != 0.0
        moved += abs(info["ground_front"] - 0.001) > 1e-4
        assert not te, k
    assert pushed > 10 and moved > 100   # (the pushes and the road did act)


def test_info_reports_a_flat_still_ground_and_no_push_as_zeros():
    env = gym.make("BalArm-v1")
    _, info = env.reset(seed=0)
    assert all(info[k] == 0.0 for k in GROUND_INFO)
    for info, _ in _held(env, 50):
        assert all(info[k] == 0.0 for k in GROUND_INFO)


def test_the_ground_info_of_the_vector_env_equals_the_single_envs():
    n = 3
    kw = {"max_episode_steps": 60, "observe_ground": True}
    v = gym.make_vec("BalArmRough-v1", num_envs=n, vectorization_mode="vector_entry_point", **kw)
    envs = [gym.make("BalArmRough-v1", **kw) for _ in range(n)]
    obs, _ = v.reset(seed=5)
    for i, e in enumerate(envs):
        assert np.array_equal(obs[i], e.reset(seed=5 + i)[0])
    step_vector_beside_singles(v, envs, 150, np.random.default_rng(4), -0.3, 0.3, infos=GROUND_INFO)
    v.close()


def test_the_offset_keywords_rest_the_base_on_a_uniform_offset_exactly():
    """ground_offset_front = ground_offset_rear = g0: the flat ground's episode, shifted up by g0 (the private
    engine row's way, test above), from the keywords; info reads the offsets, the bounce is unchanged."""
    g0 = 0.004
    flat = [(i, e.X[0].copy()) for i, e in _held(gym.make("BalArm-v1"), 300)]
    up = [(i, e.X[0].copy()) for i, e in _held(gym.make("BalArm-v1", ground_offset_front=g0,
                                                          ground_offset_rear=g0), 300)]
    assert len(flat) == len(up) == 300
    others = [j for j in range(K.NX) if j != K.X_Y]
    for (fi, fx), (ui, ux) in zip(flat, up):
        assert abs(ux[K.X_Y] - g0 - fx[K.X_Y]) < 1e-12 and np.abs(ux[others] - fx[others]).max() < 1e-10
        assert abs(ui["bounce"] - fi["bounce"]) < 1e-12
        assert ui["ground_front"] == ui["ground_rear"] == g0 and ui["ground_front_rate"] == 0.0


def test_unequal_offsets_start_the_base_at_rest_on_them():
    """front 2 mm, rear -1 mm: the start is the static equilibrium on the offsets (a machine parked there). The
    still task, the compensating joint held at its start by a stiff loop around the start's own holding
    torque: nothing moves (to 1e-9 rad), the tilt against the flat ground's start is the stiffness matrix's
    (g1 - g2) / (h1 + h2) up to the arms' gravity moments turned with it, and info reads the offsets."""
    g1, g2 = 0.002, -0.001
    p = Params()
    tilt = (g1 - g2) / (p.spring_h1 + p.spring_h2)

    def run(**kw):
        env = gym.make("BalArm-v1", **kw).unwrapped
        env.reset(seed=0)
        q1, q2 = env.task.plan.starts
        task = Task(env.task.params, MotionPlan(q1, q2), env.task.q3_start, env.task.fluid_start)
        e = BatchEngine(1, env.config, with_road=True)
        e.reset_row(0, task)
        tmax = task.params.tau_max
        hold = float(e.act[0, 0]) * tmax
        x0, infos = e.X[0].copy(), []
        for _ in range(500):
            x = e.X[0]
            e.act[0] = ((hold - 2000.0 * (x[K.X_Q3] - task.q3_start) - 60.0 * x[K.X_Q3D]) / tmax, 0.0)
            assert e.step()
            infos.append(e.info_row(0))
        return x0, np.array([i["pitch"] for i in infos]), infos[-1]
    (f0, _, _), (x0, pitch, last) = run(), run(ground_offset_front=g1, ground_offset_rear=g2)
    assert np.abs(pitch - x0[K.X_TH]).max() < 1e-9
    assert abs(x0[K.X_TH] - f0[K.X_TH] - tilt) < 0.1 * tilt and x0[K.X_TH] - f0[K.X_TH] != tilt
    assert last["ground_front"] == g1 and last["ground_rear"] == g2 and abs(last["bounce"]) < 1e-4


def test_offsets_that_tilt_the_start_past_the_pitch_limit_are_refused_by_name():
    env = gym.make("BalArm-v1", ground_offset_front=0.02, ground_offset_rear=-0.02)   # 0.1 rad: past 0.05
    with pytest.raises(ValueError, match=r"ground_offset_front=0.02 and ground_offset_rear=-0.02 tilt .* pitch_limit"):
        env.reset(seed=0)


def test_the_road_sensor_noise_needs_the_road_sensor():
    with pytest.raises(ValueError, match=r"road_sensor_noise=0.1 .*observe_ground=True"):
        gym.make("BalArm-v1", road_sensor_noise=0.1)


def test_rough_v1_draws_the_road_sensors_noise_and_v0_draws_none():
    for seed in range(5):
        v1 = gym.make("BalArmRough-v1", observe_ground=True)
        v1.reset(seed=seed)
        assert 0.0 < v1.unwrapped.levels.road_sensor_noise <= 0.1
        v0 = gym.make("BalArmRough-v0", observe_ground=True)
        v0.reset(seed=seed)
        assert v0.unwrapped.levels.road_sensor_noise == 0.0

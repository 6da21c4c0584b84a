"""BalArmRandom-v0's task sampler against its documentation (the env docstring's table and acceptance rule).

* ``balance_margin`` against a direct static-moment computation (``independent.balance_margin_ref``: the
  bodies' horizontal positions on a level base, nothing of the kernel), on balanceable and unbalanceable tasks.
* Every drawn task's plan against the documented structure (starts, moves, durations, pauses, turns, end).
* The sampled distribution against an independent sampler written here from the documented table and
  acceptance rule: payload, k1, k2, fill, plan draws and the start pitch, by two-sample Kolmogorov-Smirnov
  tests. Seeds are fixed, so each test gives the same answer every run; under the null each comparison
  fails with probability 1e-4 (the threshold), so the set was not tuned to pass by chance.
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from scipy.stats import ks_2samp, kstest

import independent as ind
from balarm_env.envs.tasks import balance_margin
from balarm_env.physics import MotionPlan, Params, Segment, static_equilibrium

DEG = math.pi / 180
# the env docstring's table
PAYLOAD, K_SCALE, K_NOMINAL, FILL = (0.0, 15.0), (0.8, 1.2), 40e3, (2.0, 6.0)
Q1, Q2, N_MOVES, FIRST, PAUSE, DURATION = ((-30 * DEG, 50 * DEG), (-150 * DEG, 30 * DEG), (1, 3), (0.2, 1.5),
                                           (0.0, 1.0), (1.0, 5.0))
MAX_TURN, HORIZON, START_PITCH_FRACTION = 60 * DEG, 10.0, 0.5
P_MIN = 1e-4          # KS threshold (see the module docstring)
N = 600               # tasks per sampler


def _plan_q(plan, horizon=HORIZON, step=0.05):
    times = np.arange(0.0, max(horizon, plan.end_time) + 1e-9, step)
    q = plan.sample(times)
    return q[:, 0], q[:, 1]


def test_balance_margin_matches_a_direct_static_moment_computation():
    rng = np.random.default_rng(5)
    env = gym.make("BalArmRandom-v0")
    signs = set()
    for k in range(40):
        env.reset(seed=k)
        task = env.unwrapped.task
        # the drawn task, and the same plan with a payload, springs and compensating arm it may not balance
        heavy = task.params.replace(payload_mass=float(rng.uniform(0, 60)), tip_dry_mass=float(rng.uniform(0.5, 8)))
        for p in (task.params, heavy):
            got = balance_margin(p, task.plan)
            want = ind.balance_margin_ref(p, *_plan_q(task.plan))
            assert got == pytest.approx(want, rel=1e-9, abs=1e-9), (k, got, want)
            signs.add(want >= 0)
    assert signs == {True, False}          # both sides of the acceptance threshold were compared


def _draw_reference(rng, params, pitch_limit):
    """One task by the documented rule: draw from the table, accept if balanceable and level enough."""
    while True:
        payload = rng.uniform(*PAYLOAD)
        k1, k2 = rng.uniform(*K_SCALE, size=2) * K_NOMINAL
        fill = rng.uniform(*FILL)
        q = [rng.uniform(*Q1), rng.uniform(*Q2)]
        starts = tuple(q)
        segs = ([], [])
        t = rng.uniform(*FIRST)
        for _ in range(rng.integers(N_MOVES[0], N_MOVES[1] + 1)):
            dur = rng.uniform(*DURATION)
            if t + dur > HORIZON:                   # "moves end by 10 s"
                break
            for j, (lo, hi) in enumerate((Q1, Q2)):
                target = rng.uniform(max(lo, q[j] - MAX_TURN), min(hi, q[j] + MAX_TURN))
                segs[j].append(Segment(t, t + dur, q[j], target, "quintic"))
                q[j] = target
            t += dur + rng.uniform(*PAUSE)
        plan = MotionPlan(starts[0], starts[1], segs[0], segs[1])
        p = params.replace(payload_mass=payload, spring_k1=k1, spring_k2=k2)
        if ind.balance_margin_ref(p, *_plan_q(plan)) < 0:
            continue
        eq = static_equilibrium(*starts, 0.0, fill, p)
        if abs(eq.theta) > START_PITCH_FRACTION * pitch_limit or abs(eq.tau3) > p.tau_max:
            continue
        return p, plan, fill, eq.theta


def _features(params, plan, fill, pitch):
    s1 = plan.segments[0]
    return {"payload": params.payload_mass, "k1": params.spring_k1, "k2": params.spring_k2, "fill": fill,
            "q1_start": plan.starts[0], "q2_start": plan.starts[1], "n_moves": len(s1),
            "first_move": s1[0].t_start if s1 else np.nan,
            "duration": s1[0].t_end - s1[0].t_start if s1 else np.nan,
            "q1_turn": s1[0].q_to - s1[0].q_from if s1 else np.nan,
            "q2_turn": plan.segments[1][0].q_to - plan.segments[1][0].q_from if s1 else np.nan,
            "pause": s1[1].t_start - s1[0].t_end if len(s1) > 1 else np.nan,
            "start_pitch": pitch}


def _check_plan_structure(plan):
    (q1s, q2s), (s1, s2) = plan.starts, plan.segments
    assert Q1[0] <= q1s <= Q1[1] and Q2[0] <= q2s <= Q2[1]
    assert N_MOVES[0] <= len(s1) <= N_MOVES[1]       # (the first move always fits before 10 s; a later one
    assert len(s1) == len(s2)                        # that would end after it is dropped)
    prev_end, q = None, [q1s, q2s]
    for a, b in zip(s1, s2):
        assert (a.t_start, a.t_end) == (b.t_start, b.t_end) and a.shape == b.shape == "quintic"
        if prev_end is None:
            assert FIRST[0] <= a.t_start <= FIRST[1]
        else:
            assert PAUSE[0] <= a.t_start - prev_end <= PAUSE[1] + 1e-12
        assert DURATION[0] <= a.t_end - a.t_start <= DURATION[1] + 1e-12 and a.t_end <= HORIZON
        for j, (seg, (lo, hi)) in enumerate(((a, Q1), (b, Q2))):
            assert seg.q_from == q[j]
            assert abs(seg.q_to - seg.q_from) <= MAX_TURN + 1e-12 and lo <= seg.q_to <= hi
            q[j] = seg.q_to
        prev_end = a.t_end


GENTLE = MotionPlan(0.5, -1.5, [], [])     # arm still at a pose every payload, spring and fill can balance


def _accepted_by_the_documented_rule(params, plan, fill, pitch_limit=0.05):
    if ind.balance_margin_ref(params, *_plan_q(plan)) < 0:
        return False
    eq = static_equilibrium(*plan.starts, 0.0, fill, params)
    return abs(eq.theta) <= START_PITCH_FRACTION * pitch_limit and abs(eq.tau3) <= params.tau_max


@pytest.mark.parametrize("free", ["payload", "springs", "fill", "plan"])
def test_each_drawn_quantity_has_its_documented_uniform_law(free):
    """Reset options fix all but one quantity, at values where the documented acceptance rule accepts every
    value of the free one (checked here on a grid with the direct computation): its draws are then the
    documented law itself, tested exactly by one-sample KS tests (and the two springs' independence by their
    correlation, |r| < 5/sqrt(N))."""
    n = 800
    base = Params()
    fixed = {"payload": {"stiffness_scale": 1.0, "fluid_start": 4.0, "plan": GENTLE},
             "springs": {"payload_mass": 7.5, "fluid_start": 4.0, "plan": GENTLE},
             "fill": {"payload_mass": 7.5, "stiffness_scale": 1.0, "plan": GENTLE},
             "plan": {"payload_mass": 0.0, "stiffness_scale": 1.0, "fluid_start": 4.0}}[free]
    if free != "plan":       # every value of the free quantity is accepted
        for v in np.linspace(0, 1, 7):
            pay = PAYLOAD[0] + v * (PAYLOAD[1] - PAYLOAD[0]) if free == "payload" else 7.5
            k = K_NOMINAL * (K_SCALE[0] + v * (K_SCALE[1] - K_SCALE[0])) if free == "springs" else K_NOMINAL
            ks = [k, k]
            for k2 in ({ks[1], K_NOMINAL * K_SCALE[0], K_NOMINAL * K_SCALE[1]} if free == "springs" else {ks[1]}):
                fill = FILL[0] + v * (FILL[1] - FILL[0]) if free == "fill" else 4.0
                p = base.replace(payload_mass=pay, spring_k1=ks[0], spring_k2=k2)
                assert _accepted_by_the_documented_rule(p, GENTLE, fill)
    env = gym.make("BalArmRandom-v0")
    draws = []
    for seed in range(n):
        env.reset(seed=20_000 + seed, options=dict(fixed))
        draws.append(env.unwrapped.task)

    def uniform(x, lo, hi, name):
        x = np.asarray(x, float)
        assert lo <= x.min() and x.max() <= hi, name
        # both ends reached: n uniform draws all miss the last 15/n of the range with probability e^-15
        w = 15 * (hi - lo) / len(x)
        assert x.min() < lo + w and x.max() > hi - w, (name, x.min(), x.max())
        p = kstest(x, "uniform", args=(lo, hi - lo)).pvalue
        assert p > P_MIN, (name, p)

    if free == "payload":
        uniform([t.params.payload_mass for t in draws], *PAYLOAD, "payload")
    elif free == "springs":
        k1 = np.array([t.params.spring_k1 for t in draws])
        k2 = np.array([t.params.spring_k2 for t in draws])
        uniform(k1, K_SCALE[0] * K_NOMINAL, K_SCALE[1] * K_NOMINAL, "k1")
        uniform(k2, K_SCALE[0] * K_NOMINAL, K_SCALE[1] * K_NOMINAL, "k2")
        assert abs(np.corrcoef(k1, k2)[0, 1]) < 5 / math.sqrt(n)               # drawn independently
    elif free == "fill":
        uniform([t.fluid_start for t in draws], *FILL, "fill")
    else:
        for t in draws:
            _check_plan_structure(t.plan)
        uniform([t.plan.starts[0] for t in draws], *Q1, "q1 start")
        uniform([t.plan.starts[1] for t in draws], *Q2, "q2 start")
        first = [(t.plan.segments[0][0], t.plan.segments[1][0]) for t in draws]
        uniform([a.t_start for a, _ in first], *FIRST, "first move")
        uniform([a.t_end - a.t_start for a, _ in first], *DURATION, "first move's duration")   # always fits
        for j, (lo, hi) in enumerate((Q1, Q2)):    # the target: uniform within +-60 deg and the joint's range
            u = [(s[j].q_to - max(lo, s[j].q_from - MAX_TURN)) / (min(hi, s[j].q_from + MAX_TURN)
                                                                   - max(lo, s[j].q_from - MAX_TURN)) for s in first]
            uniform(u, 0.0, 1.0, f"q{j + 1} target")
        # 1-3 moves, uniform: three moves are drawn a third of the time (some are then dropped at 10 s), so at
        # most n/3 + 5 sigma plans have three, and at least n/3 - 5 sigma have one
        counts = np.bincount([len(t.plan.segments[0]) for t in draws], minlength=4)
        sigma = math.sqrt(n * (1 / 3) * (2 / 3))
        assert counts[0] == 0 and counts[3] <= n / 3 + 5 * sigma and counts[1] >= n / 3 - 5 * sigma, counts
        assert counts[2] > 0 and counts[3] > 0


@pytest.mark.slow
@pytest.mark.parametrize("pitch_limit", [0.05, 0.02])
def test_random_tasks_follow_the_documented_distribution(pitch_limit):
    """The env's draws and an independent sampler of the documented distribution agree, quantity by quantity
    (two-sample KS); every env draw has the documented plan structure, a non-negative margin by the direct
    computation, and a static start pitch within start_pitch_fraction x pitch_limit."""
    env = gym.make("BalArmRandom-v0", pitch_limit=pitch_limit)
    base = env.unwrapped.config.params
    assert base.spring_k1 == base.spring_k2 == K_NOMINAL and base.fluid_max >= FILL[1]
    ours = []
    for seed in range(N):
        env.reset(seed=10_000 + seed)
        t = env.unwrapped.task
        _check_plan_structure(t.plan)
        assert t.q3_start == 0.0
        assert ind.balance_margin_ref(t.params, *_plan_q(t.plan)) >= 0
        eq = static_equilibrium(*t.plan.starts, 0.0, t.fluid_start, t.params)
        assert abs(eq.theta) <= START_PITCH_FRACTION * pitch_limit
        ours.append(_features(t.params, t.plan, t.fluid_start, eq.theta))
    rng = np.random.default_rng(12345)
    ref = [_features(*_draw_reference(rng, base, pitch_limit)) for _ in range(N)]
    for name in ours[0]:
        a = np.array([f[name] for f in ours], float)
        b = np.array([f[name] for f in ref], float)
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        assert len(a) > 50 and len(b) > 50, name
        p = ks_2samp(a, b).pvalue
        assert p > P_MIN, (name, p, a.mean(), b.mean())
    # the support, with a margin of a few 1/N: every range is reached close to both of its ends
    k2 = np.array([f["k2"] for f in ours])
    assert K_SCALE[0] * K_NOMINAL <= k2.min() < (K_SCALE[0] + 0.02) * K_NOMINAL
    assert (K_SCALE[1] - 0.02) * K_NOMINAL < k2.max() <= K_SCALE[1] * K_NOMINAL
    pitch = np.abs([f["start_pitch"] for f in ours])
    assert pitch.max() > 0.8 * START_PITCH_FRACTION * pitch_limit      # the bound is reached: it binds

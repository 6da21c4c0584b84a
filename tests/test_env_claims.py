"""The docs' claims about one step (docs/envs.md), checked from the outside: the reward's formula part by part
(default and changed weights and scales, every id), the observation's scaling and clipping at [Min, Max] (the
observation table the docs show, parsed here), and the "diverged" failure from the bounce and from the rates.

Expected values come from the documented formulas applied to the true state (``info`` and the engine's
state array) and to the action the test sent, never from the code that computes them.
"""
from __future__ import annotations

import re

import gymnasium as gym
import numpy as np
import pytest

import balarm_env
from balarm_env.envs import FAILURES
from balarm_env.envs.observation import markdown_table

IDS = balarm_env.V1_IDS
TAU_MAX = 80.0                    # docs/envs.md "Actions": tau3 = a0 * 80 N m
BANG_THRESHOLD = 1.0 / 3.0        # docs/envs.md "Actions": bang-bang thresholds u at +-1/3
# docs/envs.md's "Reward" paragraph: defaults w = (1, 0.1, 0.01, 0.01), theta_scale 2 mrad, y_scale 20 um, penalty 100
DEFAULT = dict(pitch_weight=1.0, bounce_weight=0.1, torque_weight=0.01, valve_weight=0.01, pitch_scale=2e-3,
               bounce_scale=2e-5, failure_penalty=100.0)
CHANGED = dict(pitch_weight=2.5, bounce_weight=0.7, torque_weight=0.3, valve_weight=0.2, pitch_scale=5e-3,
               bounce_scale=7e-5, failure_penalty=17.0)


def _valve_seen(a1, bang):
    u = min(max(a1, -1.0), 1.0)
    if bang:
        return 1.0 if u > BANG_THRESHOLD else -1.0 if u < -BANG_THRESHOLD else 0.0
    return u


def _expected_parts(info, action, w, hydraulic, bang, failing, version):
    """The parts by the docs' formula; in v1 a failure costs failure_penalty plus 1000 steps (its
    failure_horizon) at the bound w_p (limit/theta_s)^2 + w_b (cap/y_s)^2 + w_t + w_v (limit 0.05 rad, cap
    5 mm), and the bounce term is capped there; in v0 failure_penalty alone, no cap."""
    a0 = min(max(float(action[0]), -1.0), 1.0)
    horizon, cap2 = (1000, (5e-3 / w["bounce_scale"]) ** 2) if version == "v1" else (0, np.inf)
    bound = (w["pitch_weight"] * (0.05 / w["pitch_scale"]) ** 2 + w["torque_weight"] + w["valve_weight"]
             + (w["bounce_weight"] * cap2 if horizon else 0.0))
    u = _valve_seen(float(action[1]), bang) if hydraulic else 0.0
    return {"reward_pitch": -w["pitch_weight"] * (info["pitch"] / w["pitch_scale"]) ** 2,
            "reward_bounce": -w["bounce_weight"] * min((info["bounce"] / w["bounce_scale"]) ** 2, cap2),
            "reward_torque": -w["torque_weight"] * a0 ** 2,
            "reward_valve": -w["valve_weight"] * u ** 2,
            "reward_failure": -(w["failure_penalty"] + horizon * bound) if failing else 0.0}


@pytest.mark.parametrize("weights", ["default", "changed", "bang_bang"])
@pytest.mark.parametrize("env_id", IDS)
def test_reward_parts_follow_the_documented_formula(env_id, weights):
    """Every part of r = -(w_p (theta/theta_s)^2 + w_b (dy/y_s)^2 + w_t (tau3/tau_max)^2 + w_v u^2) - penalty,
    from info's pitch and bounce and the action sent, over an episode that ends at the pitch limit."""
    w = DEFAULT if weights == "default" else CHANGED
    kwargs = {} if weights == "default" else dict(CHANGED)
    bang = weights == "bang_bang"
    if bang:
        kwargs["valve_mode"] = "bang_bang"
    if env_id.startswith("BalArmRough"):   # (its delay applies an older command: the ideal plant of the same tasks)
        kwargs["condition_scale"] = 0.0
    env = gym.make(env_id, **kwargs)
    hydraulic = env.action_space.shape == (2,)
    from balarm_env.physics import kernel as K
    from balarm_env.physics import static_equilibrium
    rng = np.random.default_rng(3)
    env.reset(seed=11)
    assert env.unwrapped.config.params.tau_max == TAU_MAX
    task = env.unwrapped.task
    version = env_id.rsplit("-", 1)[1]   # (the version history: v1's failure_horizon and bounce_cap)
    y_static = static_equilibrium(*task.plan.starts, task.q3_start, task.fluid_start, task.params).y
    X = env.unwrapped._engine.X
    nonzero = {k: 0 for k in balarm_env.envs.REWARD_PARTS}
    failed = False
    for k in range(1000):
        # actions inside and outside [-1, 1] (clipped), then a push that tips the base over the pitch limit
        a = rng.uniform(-1.5, 1.5, env.action_space.shape) if k < 60 else np.full(env.action_space.shape, 1.0)
        a = a.astype(np.float32)
        _, r, te, _tr, info = env.step(a)
        failing = te and FAILURES[info["failure_code"]] == "pitch_limit"
        # info's pitch and bounce are the true state's: theta, and y less the start's static bounce
        assert info["pitch"] == X[0, K.X_TH]
        assert info["bounce"] == pytest.approx(X[0, K.X_Y] - y_static, rel=0, abs=1e-12)
        want = _expected_parts(info, a, w, hydraulic, bang, failing, version)
        assert abs(info["pitch"]) > 0.05 if failing else abs(info["pitch"]) <= 0.05
        assert info["tau3"] == pytest.approx(min(max(float(a[0]), -1.0), 1.0) * TAU_MAX, rel=1e-12, abs=1e-12)
        for part, value in want.items():
            assert info[part] == pytest.approx(value, rel=1e-9, abs=1e-12), (k, part)
            nonzero[part] += value != 0.0
        assert r == pytest.approx(sum(want.values()), rel=1e-9, abs=1e-12)
        if te:
            failed = True
            break
    assert failed and nonzero["reward_failure"] == 1
    for part in ("reward_pitch", "reward_bounce", "reward_torque"):
        assert nonzero[part] > 0, part          # every part was exercised, not checked as 0 = 0
    assert (nonzero["reward_valve"] > 0) == hydraulic


# ---- the observation: reading / scale, kept inside [Min, Max] (the docs' table) ----

def _docs_obs_table():
    """{row: (scale in SI units or None, Min, Max)} for rows 0-13 of the observation table the docs show
    (docs/envs.md includes the generated ``markdown_table()``; tests/test_layout.py checks the include)."""
    section = markdown_table().split("| Num | Observation | Scale | Min | Max |", 1)[1].split("\n\n", 1)[0]
    rows = {}
    for m in re.finditer(r"^\| (\d+) \| [^|]+ \| ([^|]+) \| ([^|]+) \| ([^|]+) \|$", section, re.M):
        num = int(m.group(1))
        if num > 13:
            continue
        scale = m.group(2).strip().split()[0]
        scale = None if scale == "fluid_max" else np.pi if scale == "π" else float(scale)
        lo, hi = (float(v.strip().replace("−", "-")) for v in (m.group(3), m.group(4)))
        rows[num] = (scale, lo, hi)
    return rows


def test_observation_is_scaled_and_clipped_at_the_documented_bounds():
    """A state far outside the observation's range (pitch limit raised so the episode goes on): every entry
    is the true reading over its scale, clipped to the docs' [Min, Max], and several sit on a bound."""
    table = _docs_obs_table()
    assert set(range(14)) <= set(table)
    env = gym.make("BalArm-v0", pitch_limit=1.2)
    env.reset(seed=0)
    e = env.unwrapped._engine
    from balarm_env.physics import kernel as K
    y0 = e.X[0, K.X_Y] - env.unwrapped._engine.info_row(0)["bounce"]
    e.X[0, K.X_Y] = y0 + 0.05          # 500 units of 1e-4 m: clipped at 100
    e.X[0, K.X_TH] = 0.3               # 30 units of 0.01 rad: clipped at 10
    e.X[0, K.X_YD] = -3.0              # -300 units: clipped at -100
    e.X[0, K.X_THD] = 15.0             # 150 units: clipped at 100
    e.X[0, K.X_Q3D] = -150.0           # -30 units of 5 rad/s: clipped at -20
    obs, _, te, _, info = env.step(np.zeros(2, np.float32))
    assert not te, info
    x = e.X[0]
    fluid_max = env.unwrapped.config.params.fluid_max
    raw = {0: info["bounce"], 1: info["pitch"], 2: x[K.X_YD], 3: x[K.X_THD], 8: info["q3"], 9: info["q3_rate"],
           10: info["fluid_mass"] / fluid_max, 11: info["valve_opening"], 12: info["t_arms"],
           13: info["arm_force"]}
    assert raw[8] == x[K.X_Q3] and raw[9] == x[K.X_Q3D]
    on_bound = 0
    for num, value in raw.items():
        scale, lo, hi = table[num]
        want = np.clip(value / (scale or 1.0), lo, hi)
        assert obs[num] == pytest.approx(want, rel=1e-6, abs=1e-6), (num, value, obs[num], want)
        on_bound += want in (lo, hi)
    assert on_bound >= 5
    assert env.observation_space.contains(obs)
    assert np.array_equal(env.observation_space.low[:14], np.float32([table[i][1] for i in range(14)]))
    assert np.array_equal(env.observation_space.high[:14], np.float32([table[i][2] for i in range(14)]))


# ---- "diverged": the bounce and each rate, one at a time ----

@pytest.mark.parametrize("what", ["bounce", "bounce_rate", "pitch_rate", "q3_rate"])
def test_diverged_from_bounce_or_a_rate(what):
    """docs/envs.md: a state that leaves the model's physical range ends the episode as "diverged" with the
    penalty alone.  The engine's documented range: |dy| <= 1 m, every rate <= 1e4.  The test checks after the
    step that only the criterion under test was crossed.  A real 10 ms step cannot raise a rate past 1e4
    without the bounce or a NaN following, so for the rates the engine's step is shortened to 1 ns (one
    substep): the state is then the one the test wrote, and only the rate is out of range."""
    from balarm_env.physics import kernel as K
    env = gym.make("BalArm-v0", pitch_limit=1.5)
    obs0, info0 = env.reset(seed=0)
    e = env.unwrapped._engine
    y0 = e.X[0, K.X_Y] - info0["bounce"]
    index, value = {"bounce": (K.X_Y, y0 + 1.5), "bounce_rate": (K.X_YD, 1.5e4), "pitch_rate": (K.X_THD, -1.5e4),
                    "q3_rate": (K.X_Q3D, 1.5e4)}[what]
    e.X[0, index] = value
    if what != "bounce":
        e.dt, e.n_sub = 1e-9, 1
    obs, r, te, _, info = env.step(np.zeros(2, np.float32))
    assert te and FAILURES[info["failure_code"]] == "diverged", info
    assert r == -100.0 and info["reward_failure"] == -100.0
    assert all(info[p] == 0.0 for p in ("reward_pitch", "reward_bounce", "reward_torque", "reward_valve"))
    assert np.array_equal(obs, obs0)                      # the last valid observation
    x = e.X[0]
    assert np.isfinite(x).all()
    crossed = {"bounce": abs(x[K.X_Y] - y0) > 1.0, "bounce_rate": abs(x[K.X_YD]) > 1e4,
               "pitch_rate": abs(x[K.X_THD]) > 1e4, "q3_rate": abs(x[K.X_Q3D]) > 1e4}
    assert [k for k, v in crossed.items() if v] == [what], (what, x)
    assert abs(x[K.X_TH]) < np.pi / 2

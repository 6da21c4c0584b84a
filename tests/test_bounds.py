"""The real conditions' ranges, and the compiled step inside its buffers.

- Every condition keyword, and ``BalArmRough-v0``'s ``condition_scale``, has a documented physical range
  (``conditions.CONDITION_RANGES``; the scale's end is the largest that keeps every draw inside them): a value
  outside it is refused in one line naming the keyword, the value, the range and its unit; its edges are
  accepted, and the docs' Arguments tables give each range.
- The fuzz: every registered id, the single and the vector env, every condition keyword and
  ``condition_scale`` at their extremes, the compiled code run with numba's bounds checking on, random
  actions with the action space's bounds: every observation finite and inside the observation space, and
  every row's level slots (the delay queue's neighbours) what its reset wrote.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import balarm_env
from balarm_env.envs import FAILURES, EnvConfig, Levels, RoughLevels
from balarm_env.envs.balarm import BalArmEnv, BalArmRoughEnv
from balarm_env.envs.conditions import BUMP_LENGTH_MIN, CONDITION_RANGES, MAX_ACTION_DELAY, SENSOR_NAMES
from balarm_env.envs.core import FAILURE_DIVERGED, FAILURE_NON_FINITE, FAILURE_NONE, FAILURE_PITCH_LIMIT
from balarm_env.envs.observation import MAX_COMMANDS
from balarm_env.physics import DEFAULT_SUBSTEP
from conftest import ROOT

R = CONDITION_RANGES
TOP_SCALE = RoughLevels().max_scale
# what each keyword needs beside it to be valid at all (a bump needs a speed and a length)
CONTEXT = {"bump_height": {"speed": 1.0, "bump_length": 0.2}, "bump_length": {}, "speed": {},
           "road_sensor_noise": {"observe_ground": True}}


def _above(x: float) -> float:
    return math.nextafter(x, math.inf)


def _below(x: float) -> float:
    return math.nextafter(x, -math.inf)


# ---------------- the ranges: refused outside, accepted at the edges ----------------

REFUSED = [(k, v) for k, r in R.items() if k != "action_delay"
           for v in (_above(r.high), 1e300, _below(r.low), -1e300)]
REFUSED += [("action_delay", MAX_ACTION_DELAY + 1), ("action_delay", 10**6), ("action_delay", -1),
            ("bump_height", 10.0)]


def _message_names_all(msg: str, name: str, value: object) -> None:
    r = R[name]
    assert "\n" not in msg, msg
    assert msg.startswith(name), msg
    assert f"got {value!r}" in msg, msg
    assert f"[{r.low:g}, {r.high:g}]" in msg and f"[{r.unit}]" in msg, msg


@pytest.mark.parametrize(("name", "value"), REFUSED)
def test_a_condition_outside_its_range_is_refused_in_one_line(name, value):
    with pytest.raises(ValueError) as err:
        EnvConfig(**{**CONTEXT.get(name, {}), name: value})
    _message_names_all(str(err.value), name, value)
    with pytest.raises(ValueError, match=name):   # (every id validates through EnvConfig: the vector env too)
        gym.make_vec("BalArm-v0", num_envs=2, vectorization_mode="vector_entry_point",
                     **{**CONTEXT.get(name, {}), name: value})


@pytest.mark.parametrize("name", ["sensor_noise", "sensor_bias"])
def test_a_sensor_level_outside_its_range_is_refused_per_entry(name):
    value = _above(R[name].high)
    with pytest.raises(ValueError) as err:
        EnvConfig(**{name: {"pitch": 0.1, "arm_force": value}})
    msg = str(err.value)
    assert msg.startswith(f"{name}['arm_force']") and f"got {value!r}" in msg and "\n" not in msg, msg


@pytest.mark.parametrize("value", [_above(TOP_SCALE), 10, 100, 1e6, 1e300, -1e-300, -1])
def test_rough_refuses_a_condition_scale_whose_draws_would_leave_their_ranges(value):
    with pytest.raises(ValueError) as err:
        gym.make("BalArmRough-v0", condition_scale=value)
    msg = str(err.value)
    assert msg.startswith("condition_scale") and f"got {value!r}" in msg and "\n" not in msg, msg
    assert f"[0, {TOP_SCALE:g}]" in msg, msg
    if value > 0:   # (it names the condition that would leave its range, and that range)
        assert "action_delay" in msg and R["action_delay"].text() in msg, msg
    with pytest.raises(ValueError, match="condition_scale"):
        gym.make_vec("BalArmRough-v0", num_envs=2, vectorization_mode="vector_entry_point", condition_scale=value)


def test_every_range_edge_is_accepted():
    for name, r in R.items():
        for v in (r.low, r.high):
            if name == "action_delay":
                v = int(v)
            if name == "bump_length" and v == 0.0:
                kw = {name: v}   # (0 only without a bump)
            else:
                kw = {**CONTEXT.get(name, {}), name: v}
            cfg = EnvConfig(**kw)
            assert getattr(cfg, name) == v, (name, v)
    EnvConfig(bump_height=R["bump_height"].low, bump_length=BUMP_LENGTH_MIN, speed=R["speed"].high,
              road_class="E")
    EnvConfig(sensor_noise={k: R["sensor_noise"].high for k in SENSOR_NAMES}, torque_lag=DEFAULT_SUBSTEP)
    with pytest.raises(ValueError, match="bump_length"):
        EnvConfig(bump_height=0.1, bump_length=_below(BUMP_LENGTH_MIN), speed=1.0)


def test_rough_at_its_top_scale_draws_the_whole_queue_and_every_draw_inside_its_range():
    """At the largest accepted scale the delay's top is exactly the queue's slots; every draw is a Levels,
    which holds only levels inside their ranges (it validates them)."""
    r = RoughLevels(scale=TOP_SCALE)
    rng = np.random.default_rng(0)
    draws = [r.draw(rng) for _ in range(3000)]
    assert max(lv.action_delay for lv in draws) == MAX_ACTION_DELAY
    assert max(max(lv.sensor_noise) for lv in draws) <= R["sensor_noise"].high
    assert max(lv.torque_lag for lv in draws) <= R["torque_lag"].high
    assert max(lv.push_torque for lv in draws) <= R["push_torque"].high
    env = gym.make("BalArmRough-v0", condition_scale=TOP_SCALE)
    assert env.unwrapped.rough.scale == TOP_SCALE
    # the scales used by the docs and the shipped agents stay accepted
    for s in (0, 0.5, 1, 2, np.float64(2.0)):
        assert RoughLevels(scale=s).scale == float(s)


def test_levels_hold_only_what_the_compiled_step_has_slots_for():
    for kw, name in [({"action_delay": MAX_ACTION_DELAY + 1}, "action_delay"),
                     ({"sensor_noise": (0.0,) * (len(SENSOR_NAMES) - 1)}, "sensor_noise"),
                     ({"sensor_bias": (0.0,) * (len(SENSOR_NAMES) - 1) + (6.0,)}, "sensor_bias"),
                     ({"speed": 1e300, "road_class": "A"}, "speed"), ({"push_torque": -1.0}, "push_torque"),
                     ({"road_class": "Z", "speed": 1.0}, "road_class"), ({"torque_lag": 2.0}, "torque_lag")]:
        with pytest.raises(ValueError, match=name):
            Levels(**kw)
    assert Levels(action_delay=MAX_ACTION_DELAY, speed=R["speed"].high, road_class="E").action_delay == MAX_ACTION_DELAY


def _arguments(doc: str) -> dict[str, str]:
    section = doc[doc.index("## Arguments"):doc.index("## Version History")]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[0].startswith("`"):
            rows[cells[0].strip("`")] = cells[3]
    return rows


def test_the_arguments_tables_give_each_range():
    rows = _arguments(BalArmEnv.__doc__)
    for name, r in R.items():
        assert f"range {r.text()}" in rows[name], (name, rows[name])
    assert f"at least {BUMP_LENGTH_MIN:g} m" in rows["bump_length"]
    rough = _arguments(BalArmRoughEnv.__doc__)
    assert f"range 0–{TOP_SCALE:g}" in rough["condition_scale"], rough["condition_scale"]


def test_failure_codes_have_names():
    assert [FAILURES[c] for c in (FAILURE_NONE, FAILURE_PITCH_LIMIT, FAILURE_NON_FINITE, FAILURE_DIVERGED)] == \
        ["", "pitch_limit", "non_finite", "diverged"]


# ---------------- the fuzz: the compiled step under numba's bounds checking ----------------

def fuzz_cases() -> list[tuple[str, dict]]:
    """(id, keywords) for every registered id: each condition keyword at zero, its smallest nonzero and its
    largest accepted value (and together), ``BalArmRough-v0``'s scale at 0, 1, 2 and its end; each with the
    default observation and with every optional entry (and a pitch limit of 1 rad)."""
    top = {k: r.high for k, r in R.items()}
    tiny = 5e-324   # the smallest positive float
    off = {"sensor_noise": 0.0, "sensor_bias": 0.0, "action_delay": 0, "torque_lag": 0.0, "road_class": None,
           "speed": 0.0, "bump_height": 0.0, "bump_length": 0.0, "push_torque": 0.0}
    everything = {"sensor_noise": top["sensor_noise"], "sensor_bias": top["sensor_bias"],
                  "action_delay": MAX_ACTION_DELAY, "torque_lag": top["torque_lag"], "road_class": "E",
                  "speed": top["speed"], "bump_height": top["bump_height"], "bump_length": BUMP_LENGTH_MIN,
                  "push_torque": top["push_torque"]}
    fixed = [
        {}, off, everything,
        {"sensor_noise": top["sensor_noise"], "sensor_bias": top["sensor_bias"]},
        {"sensor_noise": {"pitch": top["sensor_noise"], "arm_force": tiny},
         "sensor_bias": {"q3_rate": top["sensor_bias"]}},
        {"sensor_noise": tiny, "sensor_bias": tiny},
        {"action_delay": 1}, {"action_delay": MAX_ACTION_DELAY},
        {"torque_lag": DEFAULT_SUBSTEP}, {"torque_lag": top["torque_lag"]},
        {"road_class": "E", "speed": top["speed"]}, {"road_class": "A", "speed": tiny},
        {"bump_height": top["bump_height"], "bump_length": BUMP_LENGTH_MIN, "speed": top["speed"]},
        {"bump_height": R["bump_height"].low, "bump_length": top["bump_length"], "speed": 0.5},
        {"bump_height": R["bump_height"].low, "bump_length": BUMP_LENGTH_MIN, "speed": tiny, "road_class": "C"},
        {"push_torque": top["push_torque"]}, {"push_torque": tiny},
    ]
    rough = [{"condition_scale": s} for s in (0.0, 1.0, 2.0, _below(TOP_SCALE), TOP_SCALE)]
    # (the second also lifts the pitch limit, within the model's range, so that its episodes last until the
    # bump, which comes 1-8 s in: the paper's plan tilts even a held base past 0.05 rad within 2 s)
    shown = [{}, {"observe_action": True, "observe_commands": MAX_COMMANDS, "observe_ground": True, "pitch_limit": 1.0}]
    return [(env_id, {**kw, **obs}) for env_id in balarm_env.V1_IDS
            for kw in (rough if env_id.startswith("BalArmRough") else fixed) for obs in shown]


# The fuzz's own process (a file, run by the test below): it reads its cases from the JSON file it is given,
# so it runs on any version of the package (that is how it was shown to fail before the fix).
FUZZ = r'''
import json, sys, traceback
import numpy as np
import gymnasium as gym
import numba

if not numba.config.BOUNDSCHECK:
    sys.exit("NUMBA_BOUNDSCHECK is not on")
import balarm_env
from balarm_env.envs import rows as C   # (the engine row layout)
from balarm_env.physics import kernel as K

try:   # the package's own compiled code is bounds checked (a fresh cache: compiled in this process)
    K.plan_eval(np.zeros((2, 1, 5)), np.int64(7), 0.0)
    sys.exit("balarm_env's compiled code is not bounds checked")
except IndexError:
    print("bounds checking on:", balarm_env.__file__, flush=True)

N = C.R_BSIG - C.R_SIG   # the sensor entries (each level slot's width)
D_STEPPED = (K.D_PUSH_T0, K.D_PUSH_A)   # the disturbance row's entries the step writes (the pushes')


def actions(rng, shape, hold=None):
    """Uniform in the box, a third of the entries at its bounds; with ``hold`` (the start's holding action),
    close to it and one entry in twenty at a bound (the base then lives long enough to meet the bump)."""
    if hold is None:
        a = rng.uniform(-1.0, 1.0, shape)
        p = (1 / 6, 1 / 5)
    else:
        a = np.clip(hold + 0.05 * rng.standard_normal(shape), -1.0, 1.0)
        p = (1 / 40, 1 / 39)
    a[rng.random(shape) < p[0]] = -1.0
    a[rng.random(shape) < p[1]] = 1.0
    return a.astype(np.float32)


def check_row(b, d, lv, d0, bias0, where):
    """The row's level slots are the episode's levels, its bias and disturbance row what the reset wrote."""
    assert b[C.R_DELAY] == lv.action_delay, (where, "R_DELAY", b[C.R_DELAY], lv.action_delay)
    assert b[C.R_LAG] == lv.torque_lag, (where, "R_LAG", b[C.R_LAG], lv.torque_lag)
    assert b[C.R_RANDOM] == (1.0 if lv.random else 0.0), (where, "R_RANDOM", b[C.R_RANDOM])
    assert np.array_equal(b[C.R_SIG:C.R_SIG + N], lv.sensor_noise), (where, "R_SIG", b[C.R_SIG:C.R_SIG + N])
    assert np.array_equal(b[C.R_BSIG:C.R_BSIG + N], lv.sensor_bias), (where, "R_BSIG", b[C.R_BSIG:C.R_BSIG + N])
    assert 0 <= b[C.R_QHEAD] < max(lv.action_delay, 1), (where, "R_QHEAD", b[C.R_QHEAD])
    if bias0 is not None:
        assert np.array_equal(b[C.R_BIAS:C.R_BIAS + N], bias0), (where, "R_BIAS", b[C.R_BIAS:C.R_BIAS + N], bias0)
    if d0 is not None:
        keep = np.ones(len(d), bool)
        keep[list(D_STEPPED)] = False
        assert np.array_equal(d[keep], d0[keep]), (where, "D", np.nonzero(d[keep] != d0[keep]))


def single(env_id, kw, rng):
    env = gym.make(env_id, **kw)
    u = env.unwrapped
    e = u._engine
    rough = env_id.startswith("BalArmRough")
    episodes = [(0, 850), (1, 30), (2, 30)] + ([(s, 6) for s in range(3, 20)] if rough else [])
    steps = delays = pushes = 0
    ground = 0.0
    for seed, n in episodes:
        obs, _ = env.reset(seed=seed)
        lv = u.levels
        delays = max(delays, lv.action_delay)
        hold = e.act[0, :env.action_space.shape[0]].copy() if seed == 0 else None
        bias0, d0 = e.B[0, C.R_BIAS:C.R_BIAS + N].copy(), e.D[0].copy()
        check_row(e.B[0], e.D[0], lv, d0, bias0, ("reset", seed))
        assert np.all(np.isfinite(obs)) and env.observation_space.contains(obs), ("reset", seed, obs)
        for k in range(n):
            obs, r, te, tr, _ = env.step(actions(rng, env.action_space.shape, hold))
            steps += 1
            assert np.all(np.isfinite(obs)) and env.observation_space.contains(obs), (seed, k, obs)
            assert np.isfinite(r), (seed, k, r)
            check_row(e.B[0], e.D[0], lv, d0, bias0, (seed, k))
            ground = max(ground, abs(e.B[0, C.R_GROUND]))
            pushes += e.D[0, K.D_PUSH_A] != 0.0
            if te or tr:
                break
    env.close()
    return f"steps={steps} top_delay={delays} max_ground={ground:.3g}m push_steps={pushes}"


def vector(env_id, kw, rng):
    v = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point", **kw)
    e = v.unwrapped.engine
    obs, _ = v.reset(seed=100)
    done = 0
    for k in range(300):
        assert np.all(np.isfinite(obs)) and v.observation_space.contains(obs), (k, obs)
        for i in range(v.num_envs):
            check_row(e.B[i], e.D[i], e.levels[i], None, None, (k, i))
        obs, r, te, tr, _ = v.step(actions(rng, v.action_space.shape))
        assert np.all(np.isfinite(r)), (k, r)
        done += int(np.sum(te | tr))
    v.close()
    return f"steps=300x3 ended={done} delays={[lv.action_delay for lv in e.levels]}"


cases = json.load(open(sys.argv[1]))
failed = 0
for n, (env_id, kw) in enumerate(cases):
    for mode in ("single", "vector"):
        print(f"case {n} {mode} {env_id} {kw}", end=" ", flush=True)
        try:
            got = (single if mode == "single" else vector)(env_id, kw, np.random.default_rng(n))
            print("ok", got, flush=True)
        except Exception:
            failed += 1
            print("FAIL", flush=True)
            traceback.print_exc(file=sys.stdout)
print(f"{2 * len(cases) - failed} of {2 * len(cases)} passed", flush=True)
sys.exit(1 if failed else 0)
'''


@pytest.mark.slow
def test_the_compiled_step_stays_in_its_buffers_at_every_extreme(tmp_path):
    """Every case of :func:`fuzz_cases`, single and vector env, in ONE subprocess with numba's bounds checking.

    A subprocess because bounds checking is a compile-time numba setting (``NUMBA_BOUNDSCHECK``), global to the
    process and to its on-disk cache: this process's compiled functions (and the shared cache) were built
    without it, and a bounds-checked build must not be cached where unchecked runs load it, so the child has
    its own ``NUMBA_CACHE_DIR``. One process for all cases: a cold bounds-checked compile takes a minute or
    two. Beside numba's IndexError (a write past an array), it checks each row's level slots, which a write
    past the delay queue (inside the row) would change."""
    script = tmp_path / "fuzz.py"
    script.write_text(FUZZ)
    cases = tmp_path / "cases.json"
    cases.write_text(json.dumps(fuzz_cases()))
    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path / "numba-boundscheck"),
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([sys.executable, str(script), str(cases)], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=1800)
    out = p.stdout + p.stderr
    assert p.returncode == 0, f"the fuzz failed (return code {p.returncode}):\n{out[-20000:]}"
    assert out.count(" ok ") == 2 * len(fuzz_cases()), out[-5000:]

"""Nothing lost or silently wrong when the env or the commands are fed nonsense (one test per failure mode).

Training-side reliability (signals, resume, atomic and pruned checkpoints) is in test_train.py; sweeps
that survive a killed worker on a journal file are in test_tune.py.
"""
from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import balarm_env
from balarm_env.envs import FAILURES
from conftest import ROOT

CLI = [sys.executable, "-m", "agents.cli"]

_STEP = """
import warnings, numpy as np, gymnasium as gym, balarm_env
warnings.simplefilter("always")
e = gym.make("BalArm-v1")
e.reset(seed=0)
print("reward", e.step(np.zeros(2, np.float32))[1])
"""


@pytest.mark.slow
def test_a_corrupt_numba_cache_entry_is_recompiled_not_fatal(cache_copy):
    """Three processes on a private copy of the run's compiled cache (a process each: numba reads its cache
    once per process): a damaged entry is reported and compiled afresh, and the fresh one replaces it."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_copy))

    def run():
        return subprocess.run([sys.executable, "-c", _STEP], env=env, capture_output=True, text=True, timeout=300,
                              cwd=ROOT)
    first = run()
    assert first.returncode == 0, first.stderr[-2000:]
    assert "corrupt" not in first.stderr, first.stderr[-2000:]               # the copy loads as it is
    # the random streams' keys, called from Python at every v1 reset (a small entry: its recompilation is quick)
    entries = sorted(cache_copy.rglob("condition_step.stream_keys-*.nbc"))
    assert entries, sorted(p.name for p in cache_copy.rglob("*"))
    for e in entries:
        e.write_bytes(e.read_bytes()[:10])      # a truncated cache file (a killed writer)
    second = run()
    assert second.returncode == 0, second.stderr[-3000:]
    assert second.stdout == first.stdout                        # the same step
    assert "corrupt" in second.stderr and "compiling it afresh" in second.stderr, second.stderr[-2000:]
    third = run()                                                # the fresh compilation replaced the entry
    assert third.returncode == 0 and "corrupt" not in third.stderr, third.stderr[-2000:]


# ---------------- stiff springs, divergence ----------------

def test_stiff_springs_are_refused_with_the_substep_that_works():
    env = gym.make("BalArm-v0")
    with pytest.raises(ValueError, match=r"unstable.*Use substep=0\.\d+"):
        env.reset(options={"stiffness_scale": 1000})
    with pytest.raises(ValueError, match="spring_k1=1e\\+09"):
        gym.make("BalArm-v0", params={"spring_k1": 1e9}).reset(seed=0)
    # the suggested substep does run them, finitely
    try:
        gym.make("BalArm-v0", params={"spring_k1": 1e9}).reset(seed=0)
    except ValueError as e:
        substep = float(str(e).split("Use substep=")[1].split(" ")[0])
    stiff = gym.make("BalArm-v0", params={"spring_k1": 1e9}, substep=substep)
    stiff.reset(seed=0)
    hold = stiff.unwrapped._engine.act[0].copy()
    for _ in range(100):
        obs, r, te, _tr, _info = stiff.step(hold.astype(np.float32))
        assert np.isfinite(obs).all() and np.isfinite(r) and not te


def test_a_state_that_leaves_the_physical_range_is_a_failure_not_a_huge_reward():
    env = gym.make("BalArm-v0")
    obs0, _ = env.reset(seed=0)
    env.unwrapped._engine.X[0, 1] = 2.0            # the base pitched past 90°: no half car does that
    obs, r, te, _tr, info = env.step(np.zeros(2, np.float32))
    assert te and FAILURES[info["failure_code"]] == "diverged"
    assert r == -env.unwrapped.config.failure_cost and np.array_equal(obs, obs0)


def test_user_spring_settings_are_honoured():
    rnd = gym.make("BalArmRandom-v0", params={"spring_k1": 10_000.0, "spring_k2": 20_000.0})
    for seed in range(5):
        rnd.reset(seed=seed)
        p = rnd.unwrapped.task.params
        assert 8_000 <= p.spring_k1 <= 12_000 and 16_000 <= p.spring_k2 <= 24_000   # the ±20 % around the user's
    env = gym.make("BalArm-v0", params={"spring_k1": 30_000.0})
    env.reset(options={"stiffness_scale": 2.0})
    assert env.unwrapped.task.params.spring_k1 == 60_000.0 and env.unwrapped.task.params.spring_k2 == 80_000.0


# ---------------- clear errors ----------------

@pytest.mark.parametrize("make, reset, match", [
    ({}, {"payload_mass": "abc"}, r"reset option payload_mass \[kg\] must be a real number"),
    ({}, {"stiffness_scale": [1, 2, 3]}, "stiffness_scale must be one positive factor or a pair"),
    ({}, {"stiffness_scale": -1}, "stiffness_scale must be one positive factor"),
    ({"params": {"payload_mass": 1e9}}, None, "springs .* cannot carry"),
    ({"params": {"comp_length": 1e9}}, None, "static pitch is .* beyond pitch_limit"),
])
def test_bad_values_name_the_option(make, reset, match):
    env = gym.make("BalArm-v0", **make)
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options=reset)


def test_task_ranges_errors_name_the_field():
    with pytest.raises(ValueError, match=r"task_ranges.payload_range must be a \(low, high\) pair"):
        gym.make("BalArmRandom-v0", task_ranges={"payload_range": 3})
    with pytest.raises(TypeError, match=r"no field.*payload_rng.*payload_range"):
        gym.make("BalArmRandom-v0", task_ranges={"payload_rng": (0, 1)})


def test_nan_action_is_reported_as_the_user_sent_it():
    fm = gym.make("BalArmFixedMass-v0")
    fm.reset(seed=0)
    with pytest.raises(ValueError) as e:
        fm.step(np.array([np.nan], np.float32))
    assert "[nan]" in str(e.value) and "[[" not in str(e.value) and "env(s)" not in str(e.value)
    v = gym.make_vec("BalArmFixedMass-v0", num_envs=3, vectorization_mode="vector_entry_point")
    v.reset(seed=0)
    with pytest.raises(ValueError, match=r"env\(s\) \[1\]"):
        v.step(np.array([[0.0], [np.inf], [0.0]], np.float32))


def test_stepping_after_termination_is_an_error_until_reset():
    """Before: a warning, then rewards of -2658 to -3317 from a state past the pitch limit."""
    env = gym.make("BalArm-v0")
    env.reset(seed=0)
    te = False
    while not te:
        _, _, te, _, _ = env.step(np.ones(2, np.float32))
    for _ in range(2):
        with pytest.raises(gym.error.ResetNeeded, match="terminated; call reset"):
            env.step(np.ones(2, np.float32))
    env.reset(seed=0)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        env.step(np.zeros(2, np.float32))
    assert not [x for x in w if "terminated" in str(x.message)]


@pytest.mark.parametrize("env_id", balarm_env.V1_IDS)
def test_a_closed_env_refuses_reset_step_and_render(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    env.close()
    a = np.zeros(env.action_space.shape, np.float32)
    for call in (lambda: env.reset(seed=0), lambda: env.step(a), env.render):
        with pytest.raises(gym.error.ClosedEnvironmentError, match="after close"):
            call()
    v = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point")
    v.reset(seed=0)
    v.close()
    for call in (lambda: v.reset(seed=0), lambda: v.step(np.zeros((2, *a.shape), np.float32))):
        with pytest.raises(gym.error.ClosedEnvironmentError, match="after close"):
            call()


def test_numbers_given_as_strings_are_refused_alike():
    env = gym.make("BalArmRandom-v0")
    for name, value in (("stiffness_scale", "2"), ("stiffness_scale", ["1", "2"]), ("payload_mass", "3"),
                        ("q3_start", "0.1"), ("stiffness_scale", True)):
        with pytest.raises(ValueError, match=name):
            env.reset(seed=0, options={name: value})
    env.reset(seed=0, options={"stiffness_scale": 2, "payload_mass": 3.0})     # numbers are fine


def test_max_episode_steps_follows_gymnasiums_rules():
    """A positive limit truncates there; -1 is Gymnasium's "no limit"; 0 is refused naming the value."""
    env = gym.make("BalArm-v0", max_episode_steps=3)
    env.reset(seed=0)
    tr = [env.step(np.zeros(2, np.float32))[3] for _ in range(3)]
    assert tr == [False, False, True]
    from baselines import make_controller
    env = gym.make("BalArm-v0", max_episode_steps=-1)
    pi = make_controller("pi-hydraulic", "BalArm-v0")
    obs, _ = env.reset(seed=0)
    state, start = None, True
    for _ in range(1005):                                      # past the registered 1000: never truncated
        a, state = pi.predict(obs, state=state, episode_start=np.array([start]))
        start = False
        obs, _, te, tr, _ = env.step(a)
        assert not te and not tr
    with pytest.raises(AssertionError, match="positive, actually: 0"):
        gym.make("BalArm-v0", max_episode_steps=0)


@pytest.mark.parametrize("args, match", [
    (["evaluate", "--policy", "passive", "--seed", "-5"], "non-negative integer"),
    (["train", "--seed", "-5"], "non-negative integer"),
    (["evaluate", "--policy", "passive", "--episodes", "0"], "positive integer"),
])
def test_negative_seeds_and_counts_are_refused(args, match):
    r = subprocess.run(CLI + args, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and match in r.stderr, r.stderr


def test_evaluate_checks_its_json_path_before_running(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    r = subprocess.run([*CLI, "evaluate", "--policy", "passive", "--episodes", "50", "--json",
                        str(blocker / "out.json")], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "is not a directory" in r.stderr, r.stderr
    assert "| policy |" not in r.stdout              # refused before any episode ran
    r = subprocess.run([*CLI, "evaluate", "--policy", "passive", "--json", str(tmp_path)], capture_output=True,
                       text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "is a directory" in r.stderr


def test_numba_caches_unused_for_two_weeks_are_pruned(tmp_path):
    import time

    from balarm_env import STALE_CACHE_DAYS, _prune_stale_caches
    now = time.time()
    dirs = {name: tmp_path / f"numba-{name}" for name in ("current", "recent", "old")}
    for d in dirs.values():
        (d / "sub").mkdir(parents=True)
        (d / "sub" / "x.nbi").write_bytes(b"0")
    os.utime(dirs["recent"], (now, now - (STALE_CACHE_DAYS - 1) * 86400))
    os.utime(dirs["old"], (now, now - (STALE_CACHE_DAYS + 1) * 86400))
    os.utime(dirs["current"], (now, now - 100 * 86400))        # the one in use is kept whatever its age
    (tmp_path / "other").mkdir()
    os.utime(tmp_path / "other", (now, now - 100 * 86400))     # not a cache of ours: untouched
    _prune_stale_caches(tmp_path, keep=dirs["current"])
    assert dirs["current"].exists() and dirs["recent"].exists() and not dirs["old"].exists()
    assert (tmp_path / "other").exists()


_CACHE_PROBE = """
import sys
sys.path.insert(0, sys.argv[1])
import numba, numpy as np, gymnasium as gym, balarm_env
assert balarm_env.__file__.startswith(sys.argv[1]), balarm_env.__file__
e = gym.make("BalArm-v0", params={"valve_tau": 0.0})
e.reset(seed=0)
print("opening", e.step(np.array([0.0, 1.0], np.float32))[4]["valve_opening"])
print("cache", numba.config.CACHE_DIR)
"""


@pytest.mark.slow
def test_the_numba_cache_is_keyed_by_a_hash_of_the_sources(tmp_path):
    """A copy of the package: an unchanged copy reuses its cache directory (a warm start), and an edit to the
    kernel, in a module the env's compiled step only calls into (numba's own cache would not see it), gets a
    new cache directory, so the edited physics runs: here a valve that ignores its command."""
    import shutil
    pkg = tmp_path / "src"
    shutil.copytree(ROOT / "balarm_env", pkg / "balarm_env", ignore=shutil.ignore_patterns("__pycache__"))
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")

    def probe():
        r = subprocess.run([sys.executable, "-c", _CACHE_PROBE, str(pkg)], env=env, capture_output=True,
                           text=True, timeout=600, cwd=tmp_path)
        assert r.returncode == 0, r.stderr[-3000:]
        out = dict(line.split(" ", 1) for line in r.stdout.splitlines())
        return float(out["opening"]), Path(out["cache"])

    opening, first = probe()
    assert opening == 1.0                                    # an instantaneous valve opens fully
    assert first.parent == tmp_path / "xdg" / "balarm_env" and first.name.startswith("numba-")
    assert any(first.rglob("*.nbi"))                         # compiled into it
    again, second = probe()
    assert (again, second) == (opening, first)               # unchanged sources: the same cache
    kernel = pkg / "balarm_env" / "physics" / "kernel.py"
    src = kernel.read_text()
    assert src.count("        return 0.0\n    return u\n") == 1
    kernel.write_text(src.replace("        return 0.0\n    return u\n", "        return 0.0\n    return 0.0 * u\n"))
    edited, third = probe()
    assert third != first and third.parent == first.parent   # a new key for the edited sources ...
    assert edited == 0.0                                     # ... so the edited kernel is what runs


def test_an_existing_directory_that_is_not_a_run_is_refused_saying_what_it_is(tmp_path, capsys):
    """In-process: ``balarm train --out`` refuses before it builds anything (no training, no env)."""
    from agents import runguard, train
    d = tmp_path / "notes"
    d.mkdir()
    (d / "notes.txt").write_text("my notes\n")
    assert train.main(["--algo", "ppo", "--timesteps", "64", "--out", str(d), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert f"{d} is an existing directory that is not a balarm run (it holds notes.txt)" in err[0], err
    assert "training run" not in err[0] and "--move-aside" in err[0] and "--resume" not in err[0], err
    assert [p.name for p in d.iterdir()] == ["notes.txt"]           # untouched (not even a lock)
    for i in range(4):
        (d / f"f{i}.csv").touch()
    with pytest.raises(runguard.RunDirError, match=r"it holds f0\.csv, f1\.csv, f2\.csv and 2 more"):
        runguard.open_run_dir(d, resume=False, what="distill run")
    run = tmp_path / "run"                                          # a run (it has its lock): named as one
    runguard.open_run_dir(run, resume=False, what="training run").release()
    (run / "config.yml").write_text("algo: ppo\n")
    with pytest.raises(runguard.RunDirError, match="already holds a training run; continue it with --resume"):
        runguard.open_run_dir(run, resume=False, what="training run")

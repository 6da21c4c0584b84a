"""A stop always stops, and no run directory is ever silently lost (agents/runguard.py).

Each stop test runs a child with ``BALARM_PAUSE_AT=<point>``: the child prints ``balarm: paused at <point>``
and waits there for a signal, so the test sends it at a moment the child reports (never after a sleep).
Every child is killed in a ``finally``; every failure shows the child's output.
"""
from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import ROOT, TINY, Child

pytestmark = pytest.mark.slow

TRAIN = [sys.executable, "-m", "agents.train"]
DISTILL = [sys.executable, "-m", "agents.cli", "distill"]   # = balarm distill
# a PPO run on 1 env of 50-step episodes: episodes finish (monitor.csv) within the first rollout
PPO = ["--algo", "ppo", "--env", "BalArm-v0", "--n-envs", "1", "--env-kwargs", '{"max_episode_steps": 50}',
       "--no-progress", "--eval-episodes", "1"]


def _run(cmd, timeout=600, env=None):
    full_env = dict(os.environ, **(env or {}))
    full_env.pop("BALARM_PAUSE_AT", None)
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=full_env)
    return r


def _ok(r):
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    return r


def _stopped(cmd, point, sig, expect_rc=None):
    """Run ``cmd`` until it reports ``point``, send ``sig`` there, and return (exit code, output)."""
    child = Child(cmd, pause_at=point)
    try:
        child.wait_line(f"balarm: paused at {point.split(':')[0]}")
        child.p.send_signal(sig)
        rc = child.finish()
    finally:
        child.kill()
    out = child.output()
    assert "Traceback" not in out, out[-4000:]
    assert rc == (expect_rc if expect_rc is not None else 128 + sig), out[-4000:]
    return out


def _killed_at(cmd, point) -> None:
    """Run ``cmd`` until it reports ``point``, then SIGKILL it there (a lost machine: no handler runs)."""
    child = Child(cmd, pause_at=point)
    try:
        child.wait_line(f"balarm: paused at {point.split(':')[0]}")
        child.p.kill()
        child.finish()
    finally:
        child.kill()


def _checkpoints(run: Path) -> list[int]:
    return sorted(int(p.name.split("_")[1]) for p in (run / "checkpoints").glob("ckpt_*_steps.zip"))


def _complete_zip(path: Path) -> bool:
    with zipfile.ZipFile(path) as z:
        return z.testzip() is None and "data" in z.namelist()


# ---------------- 1. a stop at any moment exits promptly with one line ----------------

@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_before_training_exits_with_one_line(tmp_path, sig):
    run = tmp_path / "r"
    out = _stopped(TRAIN + PPO + ["--timesteps", "4096", "--out", str(run)], "parsed", sig)
    assert f"{signal.Signals(sig).name}: stopped; nothing was saved" in out, out
    assert not run.exists()


def test_a_stop_in_the_first_steps_saves_a_checkpoint_and_resumes(tmp_path, cache_copy):
    """The first steps of learn(), where the numba cache loads (its recovery once caught the stop and trained
    on to exit 0)."""
    run = tmp_path / "r"
    env = {"NUMBA_CACHE_DIR": str(cache_copy)}        # a private cache, loaded on the way
    child = Child(TRAIN + PPO + ["--timesteps", "100000", "--out", str(run), "--checkpoint-freq", "100000"],
                  pause_at="first-step", env=env)
    try:
        child.wait_line("balarm: paused at first-step")
        child.p.send_signal(signal.SIGTERM)
        rc = child.finish()
    finally:
        child.kill()
    out = child.output()
    assert rc == 143 and "corrupt" not in out and "Traceback" not in out, out[-4000:]
    assert "SIGTERM: saving a checkpoint at 1 timesteps" in out and "checkpoint saved" in out, out[-4000:]
    assert _checkpoints(run) == [1] and _complete_zip(run / "checkpoints" / "ckpt_1_steps.zip")
    _ok(_run([*TRAIN, "--resume", str(run), "--timesteps", "64", "--no-progress"], env=env))
    assert (run / "model.zip").exists()


def test_a_signal_during_a_checkpoint_waits_for_it(tmp_path):
    run = tmp_path / "r"
    out = _stopped(TRAIN + PPO + ["--timesteps", "100000", "--out", str(run), "--checkpoint-freq", "100",
                                  "--eval-freq", "100000"], "checkpoint", signal.SIGTERM)
    assert _checkpoints(run) == [100], out            # written whole, then the stop (at the same timestep)
    ck = run / "checkpoints"
    assert _complete_zip(ck / "ckpt_100_steps.zip") and (ck / "ckpt_vecnormalize_100_steps.pkl").exists()
    assert not list(run.rglob("*.tmp")), list(run.rglob("*.tmp"))
    assert "checkpoint saved" in out and "continue with: balarm train --resume" in out, out


def test_a_signal_during_the_final_save_waits_for_it(tmp_path):
    run = tmp_path / "r"
    out = _stopped(TRAIN + PPO + ["--timesteps", "64", "--out", str(run), "--eval-freq", "100000"], "final-save",
                   signal.SIGINT)
    assert "SIGINT: stopped; the final save was complete" in out, out
    assert _complete_zip(run / "model.zip") and (run / "vecnormalize.pkl").exists()
    from agents.policy import load_policy
    load_policy(run)


def test_sigkill_in_the_final_save_leaves_no_partial_model_and_resume_finishes(tmp_path):
    run = tmp_path / "r"
    _killed_at(TRAIN + PPO + ["--timesteps", "64", "--out", str(run), "--eval-freq", "100000"], "final-save")
    assert not (run / "model.zip").exists() and not list(run.rglob("*.tmp"))
    stale = run / "checkpoints" / "ckpt_replay_buffer_9_steps.pkl.tmp"   # as a killed writer leaves one
    stale.write_bytes(b"x" * 2048)
    r = _ok(_run([*TRAIN, "--resume", str(run), "--no-progress"]))
    assert "removed a stale temporary file" in r.stdout and not stale.exists(), r.stdout
    assert _complete_zip(run / "model.zip")


# ---------------- 2. a run directory is protected ----------------

def test_an_existing_run_directory_is_refused_and_can_be_moved_aside(tmp_path):
    run = tmp_path / "r"
    _ok(_run(TRAIN + PPO + ["--timesteps", "64", "--out", str(run), "--eval-freq", "100000"]))
    before = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != ".lock"}
    r = _run(TRAIN + PPO + ["--timesteps", "64", "--out", str(run), "--seed", "1"])
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "already holds a training run" in r.stderr and "--move-aside" in r.stderr
    after = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != ".lock"}
    assert after == before                                          # not a byte changed
    r = _ok(_run(TRAIN + PPO + ["--timesteps", "64", "--out", str(run), "--seed", "1", "--move-aside",
                                "--eval-freq", "100000"]))
    old = [p for p in tmp_path.iterdir() if p.name.startswith("r.old-")]
    assert len(old) == 1 and "moved the old training run aside" in r.stdout
    assert {p.relative_to(old[0]): p.read_bytes() for p in old[0].rglob("*")
            if p.is_file() and p.name != ".lock"} == before         # the old run, whole
    assert yaml.safe_load((run / "config.yml").read_text())["seed"] == 1


def test_a_second_process_on_a_run_directory_is_refused_naming_the_holder(tmp_path):
    import socket
    run = tmp_path / "r"
    first = Child(TRAIN + PPO + ["--timesteps", "4096", "--out", str(run), "--checkpoint-freq", "100"],
                  pause_at="checkpoint:2")             # it holds the directory, with one checkpoint written
    try:
        first.wait_line("balarm: paused at checkpoint")
        r = _run([*TRAIN, "--resume", str(run), "--no-progress"])
        assert r.returncode == 2, (r.stdout, r.stderr)
        assert f"is in use by pid {first.p.pid} on {socket.gethostname()}, started 20" in r.stderr, r.stderr
    finally:
        first.kill()
    # the holder is gone (SIGKILL: its flock went with it): the next process takes the lock over, saying so
    r = _ok(_run([*TRAIN, "--resume", str(run), "--timesteps", "64", "--no-progress"]))
    assert f"taking over the lock of pid {first.p.pid}" in r.stdout, r.stdout


# ---------------- 3. a distill round is committed as one step ----------------

def _distill_state(run: Path) -> dict:
    d = np.load(run / "data.npz")
    lines = [json.loads(x) for x in (run / "progress.json").read_text().splitlines()]
    cfg = yaml.safe_load((run / "config.yml").read_text())
    return {"obs": d["obs"], "acts": d["acts"], "rounds": [ln["round"] for ln in lines],
            "beta": [ln["beta"] for ln in lines], "labels": [ln["labels"] for ln in lines],
            "eval": [ln["eval"] for ln in lines], "best": [ln["best"] for ln in lines],
            "rounds_done": cfg["distill"]["rounds_done"], "model": (run / "model.zip").read_bytes()}


def _same(a: dict, b: dict) -> None:
    assert np.array_equal(a["obs"], b["obs"]) and np.array_equal(a["acts"], b["acts"])
    for k in ("rounds", "beta", "labels", "eval", "best", "rounds_done"):
        assert a[k] == b[k], (k, a[k], b[k])


ARGS = [*TINY[:TINY.index("--eval-episodes")], "--eval-episodes", "1", "--max-steps", "30",
        *TINY[TINY.index("--eval-episodes") + 2:]]


@pytest.fixture(scope="module")
def unbroken(tmp_path_factory):
    run = tmp_path_factory.mktemp("distill") / "unbroken"
    _ok(_run(DISTILL + ARGS + ["--rounds", "2", "--out", str(run)]))
    return _distill_state(run)


def test_sigterm_mid_round_loses_only_that_round_and_resume_equals_an_unbroken_run(tmp_path, unbroken):
    run = tmp_path / "d"
    out = _stopped(DISTILL + ARGS + ["--rounds", "2", "--out", str(run), "--workers", "2"], "collect-1",
                   signal.SIGTERM)
    assert "SIGTERM: stopped; rounds 0-0 are saved" in out, out[-3000:]
    part = _distill_state(run)
    assert part["rounds"] == [0] and part["rounds_done"] == 1 and len(part["obs"]) == unbroken["labels"][0]
    assert not (run / ".staging").exists() and not list(run.rglob("*.tmp"))
    _ok(_run(DISTILL + ARGS + ["--rounds", "2", "--out", str(run), "--resume"]))
    _same(_distill_state(run), unbroken)


def test_sigkill_after_the_commit_point_finishes_the_round_on_resume(tmp_path, unbroken):
    run = tmp_path / "d"
    _killed_at(DISTILL + ARGS + ["--rounds", "2", "--out", str(run)], "commit round-1")
    assert (run / ".commit.json").exists()            # killed between the commit point and the renames
    r = _ok(_run(DISTILL + ARGS + ["--rounds", "2", "--out", str(run), "--resume"]))
    assert "finished a commit that was interrupted after its commit point" in r.stdout, r.stdout
    assert "resuming" in r.stdout and "after round 1" in r.stdout, r.stdout
    _same(_distill_state(run), unbroken)


def test_sigkill_before_the_commit_point_drops_the_round_whole(tmp_path, unbroken):
    run = tmp_path / "d"
    _killed_at(DISTILL + ARGS + ["--rounds", "2", "--out", str(run)], "collect-2")
    part = _distill_state(run)
    assert part["rounds"] == [0, 1] and part["rounds_done"] == 2 and len(part["obs"]) == unbroken["labels"][1]
    _ok(_run(DISTILL + ARGS + ["--rounds", "2", "--out", str(run), "--resume"]))
    _same(_distill_state(run), unbroken)


def test_commit_and_recover_in_process(tmp_path, monkeypatch):
    from agents import runguard
    (tmp_path / "a.txt").write_text("old a")
    (tmp_path / "b.txt").write_text("old b")
    c = runguard.Commit(tmp_path, "t")
    c.write_text("a.txt", "new a")
    c.write_text("sub/b.txt", "new b")
    c.discard()
    assert runguard.recover(tmp_path, log=lambda m: None) is None and (tmp_path / "a.txt").read_text() == "old a"
    # interrupted before the commit point: discarded
    c = runguard.Commit(tmp_path, "t")
    c.write_text("a.txt", "new a")
    assert "discarded" in runguard.recover(tmp_path, log=lambda m: None)
    assert (tmp_path / "a.txt").read_text() == "old a" and not (tmp_path / runguard.STAGING).exists()
    # interrupted after it, half-way through the renames: finished
    c = runguard.Commit(tmp_path, "t")
    c.write_text("a.txt", "new a")
    c.write_text("b.txt", "new b")
    real = os.replace
    calls = []

    def dies_on_second(src, dst):
        calls.append(dst)
        if len(calls) == 3:           # the journal's rename, then a.txt, then b.txt: dies on b.txt
            raise KeyboardInterrupt
        return real(src, dst)
    monkeypatch.setattr(os, "replace", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        c.apply()
    monkeypatch.setattr(os, "replace", real)
    assert (tmp_path / "a.txt").read_text() == "new a" and (tmp_path / "b.txt").read_text() == "old b"
    assert "finished a commit" in runguard.recover(tmp_path, log=lambda m: None)
    assert (tmp_path / "b.txt").read_text() == "new b" and not (tmp_path / runguard.JOURNAL).exists()


# ---------------- 5. resume after SIGKILL: monitor.csv and evaluations ----------------

def test_resume_after_sigkill_replays_nothing_into_monitor_and_redoes_a_missed_evaluation(tmp_path):
    run = tmp_path / "r"
    cmd = TRAIN + PPO + ["--timesteps", "600", "--out", str(run), "--checkpoint-freq", "200", "--eval-freq", "300"]
    _killed_at(cmd, "checkpoint:2")        # paused before the checkpoint at 400: the last is 200
    assert _checkpoints(run) == [200]
    assert list(np.load(run / "best" / "evaluations.npz")["timesteps"]) == [300]   # due after the checkpoint
    rows_before = (run / "monitor.csv").read_text().splitlines()[2:]
    assert sum(int(float(r.split(",")[1])) for r in rows_before) > 200             # episodes after it
    r = _ok(_run([*TRAIN, "--resume", str(run), "--no-progress"]))
    assert "monitor.csv: dropped" in r.stdout, r.stdout
    rows = [ln.split(",") for ln in (run / "monitor.csv").read_text().splitlines()[2:]]
    steps = [int(float(x[1])) for x in rows]
    from stable_baselines3 import PPO as _PPO
    total = _PPO.load(run / "model.zip", device="cpu").num_timesteps
    # each episode once: the lengths of the recorded episodes add up to at most the timesteps trained
    # (before, a resume after a kill replayed them: 1195 steps of episodes for a 1000-step run)
    assert all(0 < n <= 50 for n in steps) and total - 50 < sum(steps) <= total, (steps, total)
    assert list(np.load(run / "best" / "evaluations.npz")["timesteps"]) == [300, 600, 900, 1200, 1500, 1800][
        :len(np.load(run / "best" / "evaluations.npz")["timesteps"])]
    assert 300 in list(np.load(run / "best" / "evaluations.npz")["timesteps"])   # the missed one, redone


# ---------------- 6. faults are one line, and leave nothing partial ----------------

def _in_process_train(args, monkeypatch, capsys, fail=None):
    from agents import train
    rc = train.main(PPO + args)
    return rc, capsys.readouterr()


def test_a_read_only_run_directory_is_one_line(tmp_path, monkeypatch, capsys):
    from agents import runguard
    real = runguard.RunLock.acquire

    def ro(self, log=print):
        raise OSError(errno.EROFS, "Read-only file system", str(self.path))
    monkeypatch.setattr(runguard.RunLock, "acquire", ro)
    rc, cap = _in_process_train(["--timesteps", "64", "--out", str(tmp_path / "r")], monkeypatch, capsys)
    monkeypatch.setattr(runguard.RunLock, "acquire", real)
    assert rc == 1 and cap.err.strip().count("\n") == 0, cap.err
    assert cap.err.startswith("balarm train: error: cannot write") and "the filesystem is read-only" in cap.err


def test_a_full_disk_at_the_first_checkpoint_is_one_line_and_resume_says_what_to_do(tmp_path, monkeypatch, capsys):
    from agents import checkpoints
    real = checkpoints.atomic_save

    def full(path, save):
        if path.name.startswith("ckpt_"):
            with open(path.with_name(path.name + ".tmp"), "wb") as fh:
                fh.write(b"half")
            os.unlink(path.with_name(path.name + ".tmp"))
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, save)
    monkeypatch.setattr(checkpoints, "atomic_save", full)
    run = tmp_path / "r"
    rc, cap = _in_process_train(["--timesteps", "4096", "--out", str(run), "--checkpoint-freq", "100"],
                                monkeypatch, capsys)
    assert rc == 1 and cap.err.strip().count("\n") == 0, cap.err
    assert "no space left on the device (" in cap.err and "MB free)" in cap.err, cap.err
    assert not list((run / "checkpoints").iterdir())               # no part of the failed checkpoint
    monkeypatch.setattr(checkpoints, "atomic_save", real)
    from agents import train
    rc = train.main(["--resume", str(run), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.strip().count("\n") == 0 and "--move-aside" in err, err


def test_os_error_line_names_path_and_cause(tmp_path):
    from agents.runguard import os_error_line
    assert os_error_line(OSError(errno.EROFS, "x"), tmp_path / "f") == f"cannot write {tmp_path / 'f'}: " \
        "the filesystem is read-only"
    line = os_error_line(OSError(errno.ENOSPC, "x"), tmp_path / "a" / "b")
    assert line.startswith(f"cannot write {tmp_path / 'a' / 'b'}: no space left on the device (") and "MB free" in line
    assert os_error_line(OSError(errno.EACCES, "x"), "/p").endswith("permission denied")


# ---------------- the pieces ----------------

def test_a_stop_is_not_swallowed_by_the_numba_cache_recovery():
    """The cause of the issue's first item: the cache's recovery caught a Stop (then an Exception)."""
    from agents.runguard import Stop
    from balarm_env._jit import _RecoveringCache

    class Inner:
        _name = "f"

        def load_overload(self, sig, ctx):
            raise Stop(signal.SIGINT)
    with pytest.raises(Stop):
        _RecoveringCache(Inner()).load_overload(None, None)
    assert issubclass(Stop, BaseException) and not issubclass(Stop, Exception)


def test_critical_sections_hold_a_signal_back_until_they_end():
    from agents import runguard
    guard = runguard.StopSignals()
    try:
        done = []
        with pytest.raises(runguard.Stop) as e:
            with guard.critical():
                os.kill(os.getpid(), signal.SIGTERM)
                done.append("the write went on")        # not interrupted
        assert done and e.value.signum == signal.SIGTERM
        os.kill(os.getpid(), signal.SIGINT)              # after the first stop: recorded, not raised again
    finally:
        guard.restore()


def test_a_lock_left_by_a_dead_process_is_taken_over(tmp_path):
    from agents.runguard import RunDirError, RunLock
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          timeout=60)
    pid = int(dead.stdout)
    (tmp_path / ".lock").write_text(json.dumps({"pid": pid, "host": "h", "started": "2026-01-01 00:00:00"}))
    said = []
    lock = RunLock(tmp_path).acquire(log=said.append)
    try:
        assert said and f"taking over the lock of pid {pid}" in said[0]
        with pytest.raises(RunDirError, match=f"in use by pid {os.getpid()}"):
            RunLock(tmp_path).acquire()                  # a second holder (another descriptor) is refused
    finally:
        lock.release()


def test_a_password_with_an_at_sign_never_reaches_a_log():
    from agents.tune import _redact, _scrub
    url = "postgresql://u:pa@ss-secret@host/db"
    assert _redact(url) == "postgresql://***@host/db"   # a raw @ in the password: the whole of user:password hidden
    assert _redact("postgresql+psycopg://u:p%40ss@h:5432/db?sslmode=require") == \
        "postgresql+psycopg://u:***@h:5432/db?sslmode=require"
    assert _redact("sqlite:///x.db") == "sqlite:///x.db" and _redact("postgresql://h/db") == "postgresql://h/db"
    # a driver that reads the URL as SQLAlchemy does (password "pa", host "ss-secret@host") and says so
    msg = _scrub('could not translate host name "ss-secret@host" to address; password "pa"', url)
    assert "ss-secret" not in msg and '"pa"' not in msg, msg


def test_storage_errors_show_no_secret(tmp_path):
    pytest.importorskip("optuna")
    from agents.tune import StorageError, make_storage
    with pytest.raises(StorageError) as e:
        make_storage("postgresql://u:pa@ss-secret@127.0.0.1:1/db")
    assert "ss-secret" not in str(e.value) and "pa@" not in str(e.value), str(e.value)

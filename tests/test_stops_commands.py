"""The stop contract of the long commands besides ``balarm train`` (agents/runguard.py, docs/reliability.md):
``robustness``, ``benchmark``, ``reproduce``, ``tune-baselines``, ``ensemble`` and ``compare-figure``; the first
moments of the ``balarm`` entry point; outputs written whole; a full disk named.

Each stop test runs ``balarm`` in a child of its own process group with ``BALARM_PAUSE_AT=<point>`` (a point
after the command's first unit of work), sends the signal when the child reports the point (never after a
sleep) and checks: exit status 128 + the signal, one line after the pause line (no traceback), no process of
the child's left (its pool workers and multiprocessing's resource tracker included), no torn or temporary
file, and the earlier output as it was. A SIGINT goes to the whole group, as a Ctrl-C in a terminal does.
"""
from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, TINY, Child

BALARM = [sys.executable, str(ROOT / "balarm_cli.py")]      # the `balarm` entry point


# ---------------- processes ----------------

def _parents() -> dict[int, int]:
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                out[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    return out


def _descendants(pid: int) -> set[int]:
    parent = _parents()
    found, todo = set(), [pid]
    while todo:
        p = todo.pop()
        for c, pp in parent.items():
            if pp == p and c not in found:
                found.add(c)
                todo.append(c)
    return found


def _alive(pids: set[int]) -> set[int]:
    alive = set()
    for p in pids:
        try:
            state = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if state != "Z":
            alive.add(p)
    return alive


def _own_group(sigint_ignored: bool = False):
    """preexec_fn: a session (and process group) of its own, and SIGINT as a terminal's job would have it."""
    def pre() -> None:
        os.setsid()
        signal.signal(signal.SIGINT, signal.SIG_IGN if sigint_ignored else signal.SIG_DFL)
    return pre


def _stop(cmd, point: str, sig: int, to_group: bool, min_children: int = 0, timeout: float = 15.0) -> str:
    """Run ``cmd`` to ``point``, send ``sig`` (to the group, or to the command alone) and check the stop;
    returns the child's output."""
    child = Child(cmd, pause_at=point, preexec_fn=_own_group())
    try:
        child.wait_line(f"balarm: paused at {point}")
        kids = _descendants(child.p.pid)
        assert len(kids) >= min_children, (kids, child.output()[-3000:])
        t0 = time.monotonic()
        if to_group:
            os.killpg(child.p.pid, sig)
        else:
            child.p.send_signal(sig)
        rc = child.finish(timeout=60)
        took = time.monotonic() - t0
        deadline = time.monotonic() + 10
        while _alive(kids) and time.monotonic() < deadline:
            time.sleep(0.05)
        left = _alive(kids)
    finally:
        try:
            os.killpg(child.p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        child.kill()
    out = child.output()
    assert rc == 128 + sig, out[-4000:]
    assert "Traceback" not in out, out[-4000:]
    after = out.split(f"balarm: paused at {point}", 1)[1].split("\n", 1)[1]
    lines = [ln for ln in after.splitlines() if ln.strip()]
    assert len(lines) == 1 and f"{signal.Signals(sig).name}: stopped" in lines[0], out[-4000:]
    assert not left, f"processes left behind: {left}"
    assert took < timeout, f"the stop took {took:.1f} s"
    return out


def _no_temporary_files(d: Path) -> None:
    left = [p for p in d.rglob("*") if p.name.startswith(".tmp-") or p.name.endswith(".tmp") or p.name == ".staging"]
    assert not left, left


# ---------------- the commands ----------------

EARLIER = b'{"earlier": "a good result"}\n'


@pytest.fixture(scope="module")
def distill_run(tmp_path_factory):
    """A finished distill run of TINY's budget (what ``balarm ensemble`` merges)."""
    from agents.imitation.distill import main
    run = tmp_path_factory.mktemp("stops") / "dagger"
    assert main([*TINY, "--rounds", "1", "--out", str(run)]) == 0
    return run


def _robustness(tmp_path, workers=2):
    out = tmp_path / "rb"
    (out).mkdir()
    (out / "robustness.json").write_bytes(EARLIER)

    def check():
        assert (out / "robustness.json").read_bytes() == EARLIER
        cells = list((out / "cells").glob("*.json"))
        assert cells and all(json.loads(c.read_text())["result"] for c in cells)
    return (["robustness", "--policies", "passive", "--conditions", "sensor_noise", "road_class", "--quick",
             "--episodes", "1", "--max-steps", "20", "--workers", str(workers), "--out", str(out)], "cell", check)


def _benchmark(tmp_path):
    out = tmp_path / "bm"
    out.mkdir()
    (out / "benchmark.json").write_bytes(EARLIER)

    def check():
        assert (out / "benchmark.json").read_bytes() == EARLIER
        assert len(json.loads((out / "benchmark.partial.json").read_text())["rows"]) == 1
    return (["benchmark", "--no-agents", "--envs", "BalArm-v0", "--balarm-episodes", "1", "--baselines", "passive",
             "pi-hydraulic", "--out", str(out)], "row", check)


def _reproduce(tmp_path):
    out = tmp_path / "rp"
    out.mkdir()
    (out / "limit_cycle.png").write_bytes(EARLIER)

    def check():
        assert (out / "limit_cycle.png").read_bytes() == EARLIER          # the figures are written after the tables
        assert json.loads((out / "table2.json").read_text())["same_gain"]["rows"]
    return ["reproduce", "--out", str(out)], "tables", check


def _tune_baselines(tmp_path):
    out = tmp_path / "gains.json"
    out.write_text(json.dumps({"other": {"gains": {"x": 1.0}}}))

    def check():
        data = json.loads(out.read_text())
        assert data["other"] == {"gains": {"x": 1.0}} and "passive" in data and "pi-fixed" not in data
        assert json.loads((tmp_path / "gains.json.partial").read_text())["done"] == ["passive"]
    return (["tune-baselines", "--controllers", "passive", "pi-fixed", "--n-random", "1", "--out", str(out)],
            "controller", check)


def _compare_figure(tmp_path):
    out = tmp_path / "cmp.png"
    out.write_bytes(EARLIER)

    def check():
        assert out.read_bytes() == EARLIER
    return (["compare-figure", "--env", "BalArm-v0", "--policies", "passive", "pi-fixed", "--out", str(out)], "trace",
            check)


def _ensemble(tmp_path, run):
    out = tmp_path / "ens"

    def check():
        assert [json.loads(x)["seed"] for x in (out / "fits.json").read_text().splitlines()] == [1]
        with zipfile.ZipFile(out / "fit_1.zip") as z:
            assert z.testzip() is None
        assert not (out / "model.zip").exists()
    return (["ensemble", str(run), "--fits", "2", "--workers", "1", "--epochs", "1", "--eval-episodes", "0", "--out",
             str(out)], "member", check)


CASES = {   # name: (its arguments, how the signal is sent, the processes it has at the pause)
    "robustness-sigterm-with-its-pool": (_robustness, signal.SIGTERM, False, 2),
    "robustness-ctrl-c-to-its-pool": (_robustness, signal.SIGINT, True, 2),
    "benchmark-ctrl-c": (_benchmark, signal.SIGINT, True, 0),
    "reproduce-sigterm": (_reproduce, signal.SIGTERM, False, 0),
    "tune-baselines-ctrl-c": (_tune_baselines, signal.SIGINT, True, 0),
    "compare-figure-sigterm": (_compare_figure, signal.SIGTERM, False, 0),
    "ensemble-ctrl-c": (_ensemble, signal.SIGINT, True, 0),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_a_stop_after_the_first_unit_of_work_is_one_line_leaves_no_process_and_no_torn_file(case, tmp_path, request):
    make, sig, to_group, kids = CASES[case]
    args, point, check = make(tmp_path, request.getfixturevalue("distill_run")) if make is _ensemble \
        else make(tmp_path)
    _stop([*BALARM, *args], point, sig, to_group, min_children=kids)
    check()
    _no_temporary_files(tmp_path)


# ---------------- the first moments, and SIGINT as one choice for the run ----------------

@pytest.mark.slow
@pytest.mark.parametrize("inherited", ["sigint-handled", "sigint-ignored"])
def test_a_stop_at_the_entry_point_is_one_line(tmp_path, inherited):
    """At the first line of ``balarm`` (before any import of weight): one line, 130. A run started with SIGINT
    ignored (a background job of a script) obeys it too, there as later (one choice for the whole run)."""
    child = Child([*BALARM, "robustness", "--out", str(tmp_path / "never")], pause_at="entry",
                  preexec_fn=_own_group(sigint_ignored=inherited == "sigint-ignored"))
    try:
        child.wait_line("balarm: paused at entry")
        child.p.send_signal(signal.SIGINT)
        rc = child.finish(timeout=60)
    finally:
        child.kill()
    out = child.output()
    assert rc == 130, out
    assert out.splitlines()[1:] == ["balarm: SIGINT: stopped before the work started; nothing was saved"], out
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize("ignored", [True, False], ids=["sigint-ignored", "sigint-handled"])
def test_sigint_is_one_choice_for_the_whole_run(ignored):
    """Whatever SIGINT's inherited disposition, the stop handler holds it for the whole run, the command's own
    work included; the old handler comes back at the end. A command outside the contract (hand_over) gets
    Python's own handler where SIGINT came ignored, never the ignoring."""
    from agents import runguard
    seen = []

    def command(argv, state):
        seen.append(signal.getsignal(signal.SIGINT))
        return 0

    def body():
        seen.append(signal.getsignal(signal.SIGINT))
        return runguard.run_command("balarm x", command, [])

    def outside():
        runguard.hand_over()
        seen.append(signal.getsignal(signal.SIGINT))
        return 0
    old = signal.SIG_IGN if ignored else signal.default_int_handler
    before = signal.signal(signal.SIGINT, old)
    try:
        assert runguard.entry(body) == 0
        assert len(seen) == 2 and seen[0] == seen[1]
        assert isinstance(getattr(seen[0], "__self__", None), runguard.StopSignals)
        assert signal.getsignal(signal.SIGINT) is old and runguard._current is None
        assert runguard.entry(outside) == 0
        assert seen[2] is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)


# ---------------- outputs written whole ----------------

def test_an_output_is_written_whole_or_the_old_one_stays(tmp_path, monkeypatch):
    """A write that fails midway (the disk fills while it flushes), or is stopped, leaves the earlier file whole
    and no temporary file; the error names the file. Through a command's own writer (benchmark.write) too."""
    from agents import runguard
    from agents.benchmark import write
    from balarm_env._paths import atomic_write
    target = tmp_path / "out.json"
    target.write_bytes(EARLIER)

    def half(p):
        with open(p, "w") as fh:
            fh.write('{"new": [1, 2')
        raise OSError(errno.ENOSPC, "No space left on device")     # as a write into an open file: no name
    with pytest.raises(OSError) as e:
        atomic_write(target, half)
    assert e.value.filename == str(target) and target.read_bytes() == EARLIER

    def stopped(p):
        p.write_text('{"new": ')
        raise runguard.Stop(signal.SIGTERM)
    with pytest.raises(runguard.Stop):
        atomic_write(target, stopped)
    assert target.read_bytes() == EARLIER and sorted(tmp_path.iterdir()) == [target]
    atomic_write(target, '{"new": 1}\n')
    assert json.loads(target.read_text()) == {"new": 1} and sorted(tmp_path.iterdir()) == [target]

    out = tmp_path / "bm"
    out.mkdir()
    (out / "benchmark.json").write_bytes(EARLIER)
    real = os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError) as e:
        write([{"policy": "passive", "env": "BalArm-v0"}], out)
    monkeypatch.setattr(os, "fsync", real)
    assert e.value.filename == str(out / "benchmark.json")
    assert sorted(p.name for p in out.iterdir()) == ["benchmark.json"]
    assert (out / "benchmark.json").read_bytes() == EARLIER


@pytest.mark.slow
def test_a_stopped_benchmark_resumes_from_its_finished_rows(tmp_path, monkeypatch, capsys):
    """A benchmark stopped after its first row keeps it (benchmark.partial.json); the same command again
    computes only the rest, writes the outputs and drops the partial file."""
    from agents import benchmark as B
    from agents import runguard
    real = B.evaluate
    calls = []

    def evaluate(*a, **kw):
        calls.append(kw.get("policy_name"))
        if calls == ["passive", "pi-hydraulic"]:
            raise runguard.Stop(signal.SIGINT)               # the stop, in the second row
        return real(*a, **kw)
    monkeypatch.setattr(B, "evaluate", evaluate)
    out = tmp_path / "bm"
    args = ["--no-agents", "--envs", "BalArm-v0", "--balarm-episodes", "1", "--baselines", "passive", "pi-hydraulic",
            "--out", str(out)]
    assert B.main(args) == 130
    said = capsys.readouterr().out
    assert "SIGINT: stopped; 1 finished rows are kept" in said and "rerun the same command" in said, said
    first = json.loads((out / B.PARTIAL).read_text())["rows"][0]["row"]
    assert B.main(args) == 0
    assert calls == ["passive", "pi-hydraulic", "pi-hydraulic"]        # passive was not run again
    assert "resuming: 1 finished rows" in capsys.readouterr().out
    rows = json.loads((out / "benchmark.json").read_text())
    assert [r["policy"] for r in rows] == ["passive", "pi-hydraulic"] and rows[0] == first
    assert not (out / B.PARTIAL).exists() and (out / "benchmark.png").stat().st_size > 1000


# ---------------- a full disk, a file-size limit: named ----------------

def test_a_full_disk_names_the_file_and_the_free_space_of_its_filesystem(tmp_path, monkeypatch):
    from agents.runguard import os_error_line
    from balarm_env import _paths
    asked = []

    def statvfs(p):
        asked.append(Path(p))
        return types.SimpleNamespace(f_bavail=768, f_frsize=4096)        # 3 MB free there
    monkeypatch.setattr(os, "statvfs", statvfs)
    (tmp_path / "a").mkdir()
    f = tmp_path / "a" / "b" / "c.json"                                  # b does not exist
    line = os_error_line(OSError(errno.ENOSPC, "No space left on device", str(f)))
    assert line == f"cannot write {f}: no space left on the device (3.0 MB free)" and asked == [tmp_path / "a"]
    asked.clear()
    line = os_error_line(OSError(errno.ENOSPC, "No space left on device"))   # no name: no other disk's space
    assert line == "cannot write a file (the system did not say which): no space left on the device" and not asked
    monkeypatch.setattr(_paths, "_file_size_limit", lambda: 2**20)
    assert os_error_line(OSError(errno.EFBIG, "File too large", str(f))) == \
        f"cannot write {f}: the file would exceed this process's file-size limit (ulimit -f: 1.0 MB)"
    assert os_error_line(OSError(errno.EFBIG, "File too large")).startswith("cannot write a file (the system did")


@pytest.mark.slow
def test_ulimit_f_is_named_in_one_line(tmp_path):
    """A real file-size limit (``ulimit -f``): the command's line names the file and the limit."""
    code = ("import resource, sys\n"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (2**20, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))\n"
            "from agents import runguard\n"
            "from balarm_env._paths import atomic_write\n"
            "def body(argv, state):\n"
            "    atomic_write(sys.argv[1], b'x' * 2**21)\n"
            "    return 0\n"
            "raise SystemExit(runguard.run_command('balarm x', body, []))\n")
    f = tmp_path / "big.bin"
    r = subprocess.run([sys.executable, "-c", code, str(f)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and r.stdout == "", (r.stdout, r.stderr)
    assert r.stderr == f"balarm x: error: cannot write {f}: the file would exceed this process's file-size limit " \
                       "(ulimit -f: 1.0 MB)\n", r.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_in_a_distill_round_names_the_staged_file_and_leaves_no_staging(tmp_path, monkeypatch, capsys):
    """The round's model.zip fails half-written (a write into an open file: no name in the error): the line names
    <run>/.staging/model.zip, and .staging is gone at once (not at the next resume)."""
    import gymnasium as gym

    from agents.imitation import distill

    def collect(workers, env_id, seeds, *a, **kw):
        env = gym.make(env_id, observe_action=True)
        n = 8 * len(seeds)
        return (np.zeros((n, *env.observation_space.shape), np.float32), np.zeros((n, 2), np.float32),
                [0.0] * len(seeds))

    def stage_round(commit, model, normalize, obs, acts, config):
        with open(commit.path("data.npz"), "wb") as fh:
            np.savez(fh, obs=obs, acts=acts)
        with open(commit.path("model.zip"), "wb") as fh:
            fh.write(b"PK\x03\x04 half a model")
            raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(distill, "collect_parallel", collect)
    monkeypatch.setattr(distill, "stage_round", stage_round)
    run = tmp_path / "d"
    assert distill.main([*TINY, "--rounds", "1", "--out", str(run)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith(f"balarm distill: error: cannot write {run / '.staging' / 'model.zip'}: no space left on "
                          "the device (") and "MB free)" in err, err
    assert not (run / ".staging").exists() and not (run / "model.zip").exists()

"""Teacher labels and ensemble members as Ray tasks (``--ray-address``): the same bits as the worker processes for
the same seeds, a failed task in one line (on a private instance, shut down after it), a stop that cancels the
tasks. The commands join one Ray instance for the module (conftest.RayInstance; the tests stay on one xdist
worker with it) rather than each starting its own."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import HAVE_RAY, PY, ROOT, Child, RayInstance

needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="ray is not installed")
pytestmark = pytest.mark.xdist_group("ray_labels")

DISTILL = [PY, "-m", "agents.cli", "distill"]      # = balarm distill
ENSEMBLE = [PY, "-m", "agents.cli", "ensemble"]    # = balarm ensemble
# a tiny distill run: two BC episodes, one DAgger round of two episodes (so each of two workers gets a seed)
ARGS = ["--env", "BalArmRandom-v1", "--rounds", "1", "--bc-episodes", "2", "--episodes", "2", "--max-steps", "30",
        "--epochs", "1", "--eval-episodes", "1", "--teacher-kwargs", '{"horizon": 20, "reset_iterations": 5}',
        "--env-kwargs", '{"observe_action": true}', "--noise", "0.1", "--label-iterations", "2"]
CLOCKS = ("round_s", "wall_s")


def _run(cmd, timeout=600):
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def _ok(r):
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    return r


def _progress(run: Path) -> list[dict]:
    lines = [json.loads(x) for x in (run / "progress.json").read_text().splitlines() if x.strip()]
    return [{k: v for k, v in ln.items() if k not in CLOCKS} for ln in lines]


def _params(path: Path) -> dict:
    from stable_baselines3 import PPO
    return {k: v.numpy() for k, v in PPO.load(path, device="cpu").policy.state_dict().items()}


def _same_params(a: Path, b: Path) -> None:
    pa, pb = _params(a), _params(b)
    assert pa.keys() == pb.keys()
    for k in pa:
        assert np.array_equal(pa[k], pb[k]), (a, b, k)


@pytest.fixture(scope="module")
def cluster():
    """The module's Ray instance (2 CPUs, loopback only), which the commands join by its address."""
    if not HAVE_RAY:
        pytest.skip("ray is not installed")
    instance = RayInstance(cpus=2)
    yield instance.address
    instance.close()


@pytest.fixture(scope="module")
def runs(tmp_path_factory, cluster):
    base = tmp_path_factory.mktemp("raylabels")
    procs, ray = base / "processes", base / "ray"
    _ok(_run([*DISTILL, *ARGS, "--workers", "2", "--out", str(procs)]))
    r = _ok(_run([*DISTILL, *ARGS, "--workers", "2", "--ray-address", cluster, "--out", str(ray)]))
    assert f"ray: tasks run on the Ray cluster at {cluster} (2 CPUs)" in r.stdout, r.stdout[-2000:]
    return procs, ray


@pytest.mark.slow
@needs_ray
def test_distill_on_ray_labels_exactly_as_the_worker_processes(runs):
    procs, ray = runs
    a, b = np.load(procs / "data.npz"), np.load(ray / "data.npz")
    assert len(a["obs"]) == 2 * 30 + 2 * 30                      # both rounds' episodes, cut at 30 steps
    assert np.array_equal(a["obs"], b["obs"]) and np.array_equal(a["acts"], b["acts"])
    pa, pb = _progress(procs), _progress(ray)
    assert [ln["round"] for ln in pa] == [0, 1]
    assert pa == pb                                              # labels, returns, fit, held-out score, best
    _same_params(procs / "model.zip", ray / "model.zip")         # the students fitted to them are the same too


@pytest.mark.slow
@needs_ray
def test_ensemble_on_ray_fits_the_same_members_as_the_worker_processes(runs, cluster):
    procs, _ = runs
    common = [str(procs), "--fits", "2", "--epochs", "3", "--eval-episodes", "0", "--workers", "2"]
    _ok(_run([*ENSEMBLE, *common, "--out", str(procs.parent / "ens_processes")]))
    _ok(_run([*ENSEMBLE, *common, "--ray-address", cluster, "--out", str(procs.parent / "ens_ray")]))
    outs = [procs.parent / "ens_processes", procs.parent / "ens_ray"]

    def fits(out):
        lines = [json.loads(x) for x in (out / "fits.json").read_text().splitlines() if x.strip()]
        return sorted(({k: v for k, v in ln.items() if k != "fit_s"} for ln in lines), key=lambda ln: ln["seed"])
    assert fits(outs[0]) == fits(outs[1]) and [ln["seed"] for ln in fits(outs[0])] == [1, 2]
    for name in ("fit_1.zip", "fit_2.zip", "model.zip"):
        _same_params(outs[0] / name, outs[1] / name)


def _alive(procs) -> list:
    out = []
    for p in procs:
        try:
            if p.is_running() and p.status() != "zombie":
                out.append(f"{p.pid} {p.name()}")
        except Exception:   # gone meanwhile
            pass
    return out


def _gone(procs, what: str) -> None:
    deadline = time.monotonic() + 30
    while _alive(procs) and time.monotonic() < deadline:       # the raylet reaps its workers as it goes
        time.sleep(0.2)
    assert not _alive(procs), (what, _alive(procs))


@pytest.mark.slow
@needs_ray
def test_a_failed_ray_task_ends_the_command_in_one_line_and_its_private_instance_with_it(tmp_path):
    """On its own private instance (``--ray-address local``, the one test here that starts one): the failure
    is one line, and none of the instance's processes outlives the command."""
    import ray  # noqa: F401
    psutil = pytest.importorskip("psutil")                      # after ray: Ray ships its own copy
    at = ARGS.index("--teacher-kwargs")
    bad = [*ARGS[:at + 1], '{"no_such_option": 1}', *ARGS[at + 2:]]
    errors = tmp_path / "stderr.txt"
    with open(errors, "w") as err_file:
        p = subprocess.Popen([*DISTILL, *bad, "--eval-episodes", "0", "--workers", "2", "--ray-address", "local",
                              "--out", str(tmp_path / "d")], cwd=ROOT, stdout=subprocess.PIPE, stderr=err_file,
                             text=True)
    try:
        out = []
        for ln in p.stdout:                                      # until Ray is up (a line it prints)
            out.append(ln)
            if ln.startswith("ray: tasks run on a private Ray instance on 127.0.0.1 with 2 CPUs"):
                break
        ray_procs = psutil.Process(p.pid).children(recursive=True)    # its GCS, raylet and workers
        out += p.stdout.readlines()
        code = p.wait(timeout=240)                               # it did not hang on the other task
    finally:
        if p.poll() is None:
            p.kill()
    stderr = errors.read_text()
    assert code == 1 and ray_procs, ("".join(out)[-3000:], stderr[-3000:])
    err = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(err) == 1, stderr                                 # no traceback, no Ray log lines
    assert err[0].startswith("balarm distill: error: collecting seeds ") and "failed on a Ray worker: TypeError" in \
        err[0] and "no_such_option" in err[0], err[0]
    _gone(ray_procs, "the private Ray instance outlived the failed command")


@pytest.mark.slow
@needs_ray
def test_a_stop_cancels_the_ray_tasks(tmp_path, cluster):
    """SIGTERM while round 1's tasks run on the module's instance: the command stops with its one line, its
    tasks are cancelled (their worker processes killed), round 1 is not committed. (SIGINT takes the same
    handler: tests/test_stops.py sends both to the commands' stop points.)"""
    import ray  # noqa: F401
    psutil = pytest.importorskip("psutil")                      # after ray: Ray ships its own copy
    run = tmp_path / "d"
    # paused right after round 1's tasks are submitted (the second batch), while they run
    child = Child([*DISTILL, *ARGS, "--eval-episodes", "0", "--workers", "2", "--ray-address", cluster,
                   "--out", str(run)], pause_at="ray-tasks:2")
    try:
        child.wait_line("balarm: paused at ray-tasks")

        def tasks():
            return [p for p in psutil.process_iter() if "_collect_task" in " ".join(_cmd(p))]
        child.wait_for(lambda: len(tasks()) == 2, "two running Ray collection tasks", timeout=120)
        running = tasks()
        child.p.send_signal(signal.SIGTERM)
        code = child.finish(timeout=120)
    finally:
        child.kill()
    out = child.output()
    assert code == 128 + signal.SIGTERM, out[-3000:]
    assert f"SIGTERM: stopped; rounds 0-0 are saved in {run}" in out, out[-3000:]
    assert "Traceback" not in out, out[-3000:]
    _gone(running, "the cancelled tasks' workers outlived the stopped command")
    assert [ln["round"] for ln in _progress(run)] == [0]         # round 1 was not committed


def _cmd(p) -> list[str]:
    try:
        return [*p.cmdline(), p.name()]
    except Exception:
        return []


def test_without_ray_address_no_ray_is_started():
    code = ("import sys, agents.imitation.distill as d, agents.imitation.ensemble as e\n"
            "assert d.build_parser().parse_args(['--out', 'x']).ray_address is None\n"
            "assert e.build_parser().parse_args(['x']).ray_address is None\n"
            "assert 'ray' not in sys.modules, 'importing the commands imports ray'\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]

"""Shared pieces of the test suite: paths, optional-dependency flags, the tiny distillation budget.

``pyproject.toml`` puts the repository root and ``tests/`` on ``sys.path`` (``pythonpath``), so both
``pytest`` and ``python -m pytest`` from the root collect the suite, and test modules import these names
with ``from conftest import ROOT``.  Markers: ``slow`` (subprocess training, PostgreSQL, RLlib, fresh-cache
processes; ``make test-fast`` skips them) and ``expensive`` (training to target; only ``make test-all``).
"""
from __future__ import annotations

import importlib.util
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
PY = sys.executable
HAVE_RAY = importlib.util.find_spec("ray") is not None
HAVE_TORCHRL = importlib.util.find_spec("torchrl") is not None

# balarm distill on a budget of seconds: two BC episodes, one DAgger episode of 40 steps, a short teacher.
TINY = ["--env", "BalArmRandom-v0", "--bc-episodes", "2", "--episodes", "1", "--max-steps", "40", "--epochs", "20",
        "--eval-episodes", "0", "--teacher-kwargs", '{"horizon": 20, "reset_iterations": 5}',
        "--env-kwargs", '{"observe_action": true}', "--noise", "0.1", "--label-iterations", "2"]


class Child:
    """A subprocess whose merged stdout and stderr a thread reads line by line, so that a test waits on what
    the child prints or writes (never on a sleep) and every failure shows the child's output. ``pause_at``
    sets ``BALARM_PAUSE_AT`` (agents/runguard.py's test points); the caller kills the child in a ``finally``."""

    def __init__(self, cmd, pause_at=None, env=None, preexec_fn=None):
        full_env = dict(os.environ, **(env or {}))
        full_env.pop("BALARM_PAUSE_AT", None)
        if pause_at:
            full_env["BALARM_PAUSE_AT"] = pause_at
        self.p = subprocess.Popen(cmd, cwd=ROOT, env=full_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, preexec_fn=preexec_fn)
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for ln in self.p.stdout:
            self.lines.append(ln)
            self._q.put(ln)
        self._q.put(None)

    def output(self) -> str:
        return "".join(self.lines)

    def wait_for(self, predicate, what, timeout: float = 240):
        """Return once ``predicate()`` holds; fail if the child exits first or ``timeout`` passes."""
        deadline = time.monotonic() + timeout
        while not predicate():
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out waiting for {what}:\n{self.output()[-4000:]}")
            try:
                if self._q.get(timeout=min(left, 0.2)) is None and not predicate():
                    raise AssertionError(f"the child exited before {what}:\n{self.output()[-4000:]}")
            except queue.Empty:
                pass

    def wait_line(self, text: str, timeout: float = 240) -> None:
        self.wait_for(lambda: any(text in ln for ln in self.lines), repr(text), timeout)

    def drain(self, timeout: float = 30) -> None:
        """Wait until the reader has read the pipe to its end (the child exited and every line is in)."""
        self._reader.join(timeout)
        assert not self._reader.is_alive(), f"the child's output did not end:\n{self.output()[-4000:]}"

    def finish(self, timeout: float = 240) -> int:
        """The child's exit status, once it has exited and its output is read."""
        try:
            rc = self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"the child did not exit within {timeout} s:\n{self.output()[-4000:]}") from None
        self.drain()
        return rc

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait()


def step_vector_beside_singles(v, envs, steps: int, rng, low: float = -1.0, high: float = 1.0, infos=None) -> None:
    """Step the vector env ``v`` and the single envs ``envs`` (one per row, already reset alike) with the
    same random actions; every row's observation and reward must equal its single env's, bit for bit, across
    autoresets (the vector env's next-step autoreset: a finished row resets on its next step). ``infos``:
    keys of ``info`` to compare too."""
    import numpy as np
    done = np.zeros(len(envs), bool)
    for t in range(steps):
        acts = rng.uniform(low, high, v.action_space.shape).astype(np.float32)
        obs, r, te, tr, info = v.step(acts)
        for i, e in enumerate(envs):
            if done[i]:
                o, ri = e.reset()[0], 0.0
            else:
                o, ri, *_, inf = e.step(acts[i])
                for key in infos or ():
                    assert info[key][i] == inf[key], (t, i, key)
            assert np.array_equal(obs[i], o) and r[i] == ri, (t, i)
        done = te | tr


# ---------------- one compile of the physics for the whole run ----------------

def pytest_collection_modifyitems(config, items):
    """The ``slow`` tests first (each keeps its order): xdist hands tests out in this order to whichever worker
    is free, so the long ones start early and the short ones fill the gaps at the end."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def _warm_up() -> str:
    """Run agents.warmup (on the default cache: no NUMBA_CACHE_DIR); return the cache directory it printed."""
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    r = subprocess.run([PY, "-m", "agents.warmup"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    if r.returncode != 0:
        raise pytest.UsageError(f"agents.warmup failed:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}")
    return r.stdout.strip().splitlines()[-1]


def pytest_configure(config):
    """Before any test (and before xdist starts its workers, which inherit the environment): numba's cache
    for these sources, compiled once by agents.warmup (a no-op where it is warm already). Its directory is
    ``BALARM_TEST_WARM_CACHE`` for the ``warm_cache`` fixture. ``BALARM_TEST_NO_WARMUP=1`` skips it (a quick
    run of tests that compile nothing; the fixture then warms up when a test asks for it)."""
    if hasattr(config, "workerinput") or os.environ.get("BALARM_TEST_NO_WARMUP") or \
            os.environ.get("BALARM_TEST_WARM_CACHE") or config.option.collectonly:
        return
    os.environ["BALARM_TEST_WARM_CACHE"] = _warm_up()


@pytest.fixture(scope="session")
def warm_cache() -> Path:
    """numba's cache of this checkout's sources, as agents.warmup compiled it before the run (the default
    cache, where the in-process tests and their children find it too)."""
    return Path(os.environ.get("BALARM_TEST_WARM_CACHE") or _warm_up())


@pytest.fixture
def cache_copy(warm_cache, tmp_path) -> Path:
    """A private copy of the run's compiled cache (for NUMBA_CACHE_DIR): a test may damage it, or watch the
    cache load, without a cold compile of its own (a minute or more per process)."""
    dest = tmp_path / "numba-cache"
    shutil.copytree(warm_cache, dest, ignore=shutil.ignore_patterns("warmed-*"))
    return dest


# ---------------- the paper scenario's controller runs, shared ----------------

@pytest.fixture(scope="session")
def paper_run():
    """``paper_run(name, env_id="BalArm-v0")``: the controller ``name`` (its tuned gains) on the paper's scenario,
    one episode of seed 0 with its traces, through the harness; each computed once per test process, when a
    test first asks for it, and shared by every test that reads it (read only). Lazy rather than all at
    once: under xdist each worker computes only the runs its own tests read."""
    from balarm_env.evaluation import evaluate
    from baselines import make_controller
    runs: dict = {}

    def run(name: str, env_id: str = "BalArm-v0") -> dict:
        if (name, env_id) not in runs:
            runs[(name, env_id)] = evaluate(make_controller(name, env_id), env_id, 1, 0, keep_traces=True)
        return runs[(name, env_id)]
    return run


# ---------------- one Ray instance for a module ----------------

_RAY_HOLDER = """
import signal, sys
import ray
from balarm_env.integrations.ray import init_ray
ctx = init_ray(num_cpus=int(sys.argv[1]), log_to_driver=False)
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
print("ray-address", ctx.address_info["gcs_address"], flush=True)
try:
    while not stop:       # held until the module's SIGTERM; then the instance shuts down
        signal.pause()
finally:
    ray.shutdown()
print("ray-stopped", flush=True)
"""


class RayInstance:
    """A private Ray instance (the project's own ``init_ray``: loopback only) held by a child process for a
    test module, so that the module's commands join it (``--ray-address``) instead of each starting and
    stopping one (about 10 s apiece, and a new set of worker processes). ``close`` shuts it down."""

    def __init__(self, cpus: int = 2):
        self.child = Child([PY, "-c", _RAY_HOLDER, str(cpus)])
        self.child.wait_line("ray-address ", timeout=180)
        line = next(ln for ln in self.child.lines if ln.startswith("ray-address "))
        self.address = line.split()[1]

    def close(self) -> None:
        try:
            self.child.p.terminate()
            assert self.child.finish(timeout=60) == 0, self.child.output()[-3000:]
            assert "ray-stopped" in self.child.output(), self.child.output()[-3000:]
        finally:
            self.child.kill()

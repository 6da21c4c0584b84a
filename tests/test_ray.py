"""Ray RLlib integration: per-worker seeding from RLlib's EnvContext, a tiny RLlib run on 2 env runners, and
the project's own Ray instance: started by one helper, listening on loopback only."""
from __future__ import annotations

import ast
import ipaddress
import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from balarm_env.integrations.ray import env_seed, init_ray, make_env

ROOT = Path(__file__).resolve().parents[1]

try:
    from ray.rllib.env.env_context import EnvContext
    HAVE_RAY = True
except ImportError:  # the integration is still tested against a stand-in with EnvContext's interface
    HAVE_RAY = False

    class EnvContext(dict):
        def __init__(self, env_config, worker_index, vector_index=0, remote=False, num_workers=None,
                     recreated_worker=False):
            super().__init__(env_config)
            self.worker_index, self.vector_index, self.num_workers = worker_index, vector_index, num_workers


def test_env_context_seeds_each_worker_and_passes_kwargs():
    envs = [make_env("BalArmRandom-v0", EnvContext({"seed": 5, "pitch_limit": 0.04}, worker_index=w,
                                                   vector_index=v)) for w, v in ((1, 0), (1, 1), (2, 0))]
    obs = [e.reset()[0] for e in envs]
    assert [e.get_wrapper_attr("seeds_used")[0] for e in envs] == [env_seed(5, 1, 0), env_seed(5, 1, 1),
                                                                    env_seed(5, 2, 0)]
    assert len({o.tobytes() for o in obs}) == 3                    # different tasks per worker and vector
    assert all(e.unwrapped.config.pitch_limit == 0.04 for e in envs)
    ref = gym.make("BalArmRandom-v0", pitch_limit=0.04).reset(seed=env_seed(5, 1, 0))[0]
    assert np.array_equal(obs[0], ref)                              # the same draw as a plain seeded env
    # a seed given by RLlib wins
    e = make_env("BalArm-v0", EnvContext({}, worker_index=3))
    e.reset(seed=42)
    assert e.get_wrapper_attr("seeds_used") == [42]


def test_unknown_env_id():
    with pytest.raises(ValueError, match="unknown BalArm env"):
        make_env("CartPole-v1", EnvContext({}, worker_index=0))


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_RAY, reason="ray[rllib] is not installed")
def test_rllib_ppo_on_two_env_runners(tmp_path):
    out = tmp_path / "ckpt"
    r = subprocess.run([sys.executable, "-m", "agents.rllib_ppo", "--env", "BalArm-v0", "--env-runners", "2",
                        "--iterations", "1", "--batch", "128", "--out", str(out)], capture_output=True, text=True,
                       timeout=900, cwd=ROOT)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    meta = json.loads((out / "balarm.json").read_text())
    seeds = [s for runner in meta["env_runner_seeds"] for s in runner]
    assert len(seeds) == 2 and len(set(seeds)) == 2                 # per-worker seeds differ
    from agents.policy import resolve_policy
    from balarm_env.evaluation import evaluate
    res = evaluate(resolve_policy(str(out), "BalArm-v0"), "BalArm-v0", 1, 0)    # scored by the common harness
    assert res["per_episode"][0]["rms_pitch"] > 0


# ---------------- the project's own Ray instance: one helper, loopback only ----------------

HELPER = Path("balarm_env/integrations/ray.py")
SKIP_DIRS = {"build", "dist", "runs", "results", "node_modules", "__pycache__"}


def _calls_ray_init(source: str) -> bool:
    """Whether ``source`` calls ``ray.init`` (as ``ray.init(...)``, or ``init`` imported from ray)."""
    try:
        tree = ast.parse(source)
    except SyntaxError:       # a file being edited: fall back to the text
        return re.search(r"\bray\s*\.\s*init\s*\(", source) is not None
    names = {a.asname or a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module == "ray"
             for a in n.names if a.name == "init"}
    for n in ast.walk(tree):
        if isinstance(n, ast.Call):
            f = n.func
            if isinstance(f, ast.Attribute) and f.attr == "init" and isinstance(f.value, ast.Name) \
                    and f.value.id == "ray":
                return True
            if isinstance(f, ast.Name) and f.id in names:
                return True
    return False


def test_only_the_helper_calls_ray_init():
    callers = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT)
        if any(part.startswith(".") or part in SKIP_DIRS or part.endswith(".egg-info") for part in rel.parts[:-1]):
            continue
        if rel != HELPER and _calls_ray_init(path.read_text(errors="replace")):
            callers.append(str(rel))
    assert not callers, f"call balarm_env.integrations.ray.init_ray instead of ray.init in: {callers}"
    assert _calls_ray_init(ROOT.joinpath(HELPER).read_text())       # the scan does see a call


@pytest.mark.skipif(not HAVE_RAY, reason="ray is not installed")
def test_init_ray_local_pins_loopback_and_an_address_joins(monkeypatch):
    import ray
    from ray._private import ray_constants
    calls, node_ip, shutdowns = [], ["127.0.0.1"], []

    def fake_init(**kw):
        calls.append((kw, os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"), ray_constants.ENABLE_RAY_CLUSTER))
        return type("Ctx", (), {"address_info": {"node_ip_address": node_ip[0]}})()

    monkeypatch.setattr(ray, "init", fake_init)
    monkeypatch.setattr(ray, "shutdown", lambda: shutdowns.append(1))
    monkeypatch.delenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", raising=False)
    flag = ray_constants.ENABLE_RAY_CLUSTER
    init_ray(num_cpus=3, log_to_driver=False)
    init_ray("local")
    init_ray("10.1.2.3:6379", num_cpus=3)
    init_ray("auto")
    init_ray("127.0.0.1:40001")
    (local, env, cluster), (local2, _, _), (remote, renv, rcluster), (auto, _, _), (lo, lenv, lcluster) = calls
    assert local["address"] == local2["address"] == "local"       # never an instance found via RAY_ADDRESS
    assert local["_node_ip_address"] == "127.0.0.1" and local["include_dashboard"] is False
    assert local["num_cpus"] == 3 and local["log_to_driver"] is False
    assert env == "0" and cluster is False                          # the node IP stays 127.0.0.1 while it starts
    assert remote == {"address": "10.1.2.3:6379"} and auto == {"address": "auto"}
    assert renv is None and rcluster == flag                        # joining: Ray's own choice of node IP
    # joining a cluster on loopback (another init_ray's private instance): as a node of 127.0.0.1, since
    # under the machine's external address the driver would wait forever for a raylet there
    assert lo == {"address": "127.0.0.1:40001", "_node_ip_address": "127.0.0.1"} and lenv == "0" and lcluster is False
    assert "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER" not in os.environ and ray_constants.ENABLE_RAY_CLUSTER == flag
    with pytest.raises(ValueError, match="include_dashboard"):
        init_ray(include_dashboard=True)
    node_ip[0] = "192.0.2.2"                                        # a node that did not take loopback
    with pytest.raises(RuntimeError, match="beyond loopback"):
        init_ray()
    assert shutdowns == [1]


def _is_loopback(ip: str) -> bool:
    addr = ipaddress.ip_address(ip.split("%")[0])
    if addr.version == 6 and addr.ipv4_mapped is not None:     # ::ffff:127.0.0.1, as gRPC binds it
        addr = addr.ipv4_mapped
    return addr.is_loopback


def _ray_processes(psutil, session_dir: str) -> list:
    """This driver, its descendants (GCS, raylet, agents, workers, ...), and any process naming its session."""
    me = psutil.Process()
    procs = {me.pid: me, **{p.pid: p for p in me.children(recursive=True)}}
    for p in psutil.process_iter(["name", "cmdline"]):
        if p.pid not in procs and session_dir in " ".join(p.info["cmdline"] or []):
            procs[p.pid] = p
    return list(procs.values())


def _listeners(psutil, procs) -> list[tuple[str, int, str, int]]:
    """(name, pid, ip, port) of every listening TCP socket and every unconnected bound UDP socket."""
    out = []
    for p in procs:
        try:
            name = p.name()
            for c in p.net_connections(kind="inet"):
                if c.status == psutil.CONN_LISTEN or (c.type == socket.SOCK_DGRAM and not c.raddr):
                    out.append((name, p.pid, c.laddr.ip, c.laddr.port))
        except (psutil.NoSuchProcess, psutil.ZombieProcess):
            continue                                            # gone since the listing: it listens on nothing
    return out


def test_is_loopback():
    assert all(map(_is_loopback, ["127.0.0.1", "127.0.0.2", "::1", "::ffff:127.0.0.1"]))
    assert not any(map(_is_loopback, ["0.0.0.0", "::", "192.0.2.2", "::ffff:10.0.0.1", "fe80::1%eth0"]))


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_RAY, reason="ray is not installed")
def test_local_ray_listens_on_loopback_only():
    import ray
    psutil = pytest.importorskip("psutil")                      # after ray: Ray ships its own copy
    ctx = init_ray(num_cpus=1, log_to_driver=False)
    try:
        @ray.remote
        def pid():
            return os.getpid()

        assert ray.get(pid.remote()) != os.getpid()             # a worker process is up and serving
        session_dir = ray._private.worker._global_node.get_session_dir_path()
        found = _listeners(psutil, _ray_processes(psutil, session_dir))
        wide = [f"{name} (pid {p}) listens on {ip} port {port}" for name, p, ip, port in found if not _is_loopback(ip)]
        assert not wide, "Ray listens beyond loopback: " + "; ".join(wide)
        # the scan saw the node's servers: each port Ray reports for it (bound before the node registers) is listed
        node = next(n for n in ray.nodes() if n["Alive"])
        assert node["NodeManagerAddress"] == "127.0.0.1"
        reported = {int(ctx.address_info["gcs_address"].rsplit(":", 1)[1])}
        reported |= {node[k] for k in ("NodeManagerPort", "ObjectManagerPort", "RuntimeEnvAgentPort",
                                       "MetricsAgentPort", "MetricsExportPort", "DashboardAgentListenPort")
                     if isinstance(node.get(k), int) and node[k] > 0}
        missing = reported - {port for *_, port in found}
        assert not missing, (f"ports Ray reports but the scan did not find: {sorted(missing)}", found)
    finally:
        ray.shutdown()

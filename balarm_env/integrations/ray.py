"""Ray RLlib integration (extra ``[ray]``): register the BalArm envs with Ray, seeded per worker.

A Gymnasium registry does not reach Ray's worker processes, so RLlib needs ``register_env``::

    from balarm_env.integrations.ray import register_envs
    register_envs()                      # "BalArm-v0", "BalArmFixedMass-v0", "BalArmRandom-v0"
    config = PPOConfig().environment("BalArm-v0", env_config={"seed": 7, "pitch_limit": 0.05})

Each env is built from RLlib's ``EnvContext``: its keys are the env's keyword arguments (``seed`` is
taken out), and its first reset without a seed uses ``seed + 1000 * worker_index + vector_index``, so
every env of every env runner draws its own tasks, reproducibly. (When RLlib itself passes a seed to
``reset``, that seed is used.)

:func:`init_ray` is the one place the project calls ``ray.init``: by default it starts a private Ray
instance on this machine whose every listener is on 127.0.0.1 (no dashboard, no job API) and whose
temporary directory only this user can enter (not Ray's shared ``/tmp/ray``, mode 0777); with an address
it joins an existing cluster::

    from balarm_env.integrations.ray import init_ray
    init_ray(num_cpus=3)                 # private, loopback only
    init_ray("10.0.0.5:6379")            # or "auto": an existing cluster on a private network
"""
from __future__ import annotations

import contextlib
import ipaddress
import os
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym

import balarm_env

if TYPE_CHECKING:
    from ray._private.worker import BaseContext, RayContext

__all__ = ["make_env", "register_envs", "ContextSeeded", "env_seed", "init_ray", "private_temp_dir", "LOOPBACK"]

SEED_STRIDE = 1000


def env_seed(base: int, worker_index: int, vector_index: int) -> int:
    return int(base) + SEED_STRIDE * int(worker_index) + int(vector_index)


class ContextSeeded(gym.Wrapper[Any, Any, Any, Any]):
    """Seeds the first reset from the worker and vector index when the caller gives no seed."""

    def __init__(self, env: gym.Env[Any, Any], seed: int) -> None:
        super().__init__(env)
        self.context_seed = seed
        self.seeds_used: list[int | None] = []
        self._first = True

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if self._first and seed is None:
            seed = self.context_seed
        self._first = False
        self.seeds_used.append(seed)
        return self.env.reset(seed=seed, options=options)


def make_env(env_id: str, env_config: Any) -> gym.Env[Any, Any]:
    """Build ``env_id`` from an RLlib ``EnvContext`` (or any mapping with optional index attributes)."""
    if env_id not in balarm_env.ENV_IDS:
        raise ValueError(f"unknown BalArm env {env_id!r}; ids: {list(balarm_env.ENV_IDS)}")
    kwargs = dict(env_config or {})
    base = kwargs.pop("seed", 0)
    worker = getattr(env_config, "worker_index", 0)
    vector = getattr(env_config, "vector_index", 0)
    env = gym.make(env_id, **kwargs)
    return ContextSeeded(env, env_seed(base, worker, vector))


def register_envs() -> list[str]:
    """Register every BalArm id with Ray under its Gymnasium name; returns the names."""
    from ray.tune.registry import register_env
    for env_id in balarm_env.ENV_IDS:
        register_env(env_id, lambda cfg, _id=env_id: make_env(_id, cfg))
    return list(balarm_env.ENV_IDS)


LOOPBACK = "127.0.0.1"
LOCAL = "local"
# Ray's own switch (ray._private.ray_constants): off, a node takes the loopback address as its IP, as Ray
# does by default on macOS and Windows; on Linux Ray takes the address of the default route instead.
_CLUSTER_SWITCH = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


@contextlib.contextmanager
def _node_ip_is_loopback() -> Iterator[None]:
    """While Ray starts a node: the node's IP is 127.0.0.1, for this process and the ones it spawns.

    ``ray.init(_node_ip_address="127.0.0.1")`` alone is not enough: Ray replaces a loopback address by the
    machine's external one (``services.resolve_ip_for_localhost``), and then the GCS, the raylet, the object
    manager and every worker listen on all interfaces and the runtime-env agent on the external address.
    With the node IP 127.0.0.1 each of them (and the dashboard agent's gRPC, HTTP and metrics-export ports,
    where ``ray[default]`` is installed) binds to loopback. Restored afterwards, so that a later
    ``init_ray(address)`` in this process joins a cluster under the machine's real address.
    """
    from ray._private import ray_constants
    before_env, before_flag = os.environ.get(_CLUSTER_SWITCH), ray_constants.ENABLE_RAY_CLUSTER
    os.environ[_CLUSTER_SWITCH] = "0"            # for the processes Ray spawns (they read it at import)
    ray_constants.ENABLE_RAY_CLUSTER = False     # for this one, which has read it already
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = before_flag
        if before_env is None:
            os.environ.pop(_CLUSTER_SWITCH, None)
        else:
            os.environ[_CLUSTER_SWITCH] = before_env


# Ray's unix sockets live in <temp dir>/session_<date>_<time>_<us>_<pid>/sockets/<name>, and a socket's path has
# at most 107 bytes: about 65 of them go to the part below the temp dir
TEMP_DIR_MAX = 40


def private_temp_dir() -> str:
    """A temporary directory for a private Ray instance that only this user can enter:
    ``<tmp>/balarm-ray-<uid>/r``, its parent made mode 0700 and checked to be this user's own directory (not a
    link, not another user's: as ``balarm_env._jit.usable_cache_dir(private=True)`` checks numba's cache), else a
    fresh ``mkdtemp`` one. (Ray makes its temp dir ``r`` mode 0777, as it makes ``/tmp/ray``; the parent keeps
    every other user out of it: its sockets, logs, spilled objects.) ``<tmp>`` is ``tempfile.gettempdir()``, or
    ``/tmp`` where that is too long for Ray's socket paths."""
    import stat
    import tempfile
    uid = os.getuid()
    base = tempfile.gettempdir()
    if len(os.path.join(base, f"balarm-ray-{uid}", "r").encode()) > TEMP_DIR_MAX and os.path.isdir("/tmp"):
        base = "/tmp"
    parent = os.path.join(base, f"balarm-ray-{uid}")
    try:
        os.makedirs(parent, mode=0o700, exist_ok=True)
        st = os.lstat(parent)
        ours = stat.S_ISDIR(st.st_mode) and st.st_uid == uid
        if ours and st.st_mode & 0o077:
            os.chmod(parent, 0o700)
    except OSError:
        ours = False
    if not ours:     # planted by someone else (or unusable): a new private directory of a random name
        parent = tempfile.mkdtemp(prefix="balarm-ray-", dir=base)
    return os.path.join(parent, "r")


def init_ray(address: str | None = None, *, num_cpus: int | None = None, **kwargs: Any) -> BaseContext:
    """Start or join Ray: the one place the project calls ``ray.init``; returns its ``RayContext``.

    ``address`` None or ``"local"``: a new private instance on this machine (never one found through
    ``RAY_ADDRESS`` or an earlier ``ray start``), with ``num_cpus`` CPUs, whose every listener -- GCS, raylet,
    object manager, workers, runtime-env and dashboard agents, metrics export -- is on 127.0.0.1, with no
    dashboard and so no job API, and whose temporary directory (sockets, logs, spilled objects) is private to
    this user (:func:`private_temp_dir`, unless ``_temp_dir`` is given). ``"auto"``, ``"HOST:PORT"`` or
    ``"ray://HOST:PORT"``: join that existing cluster (``num_cpus`` is ignored: the cluster has its own); it
    should be on a private network (docs/security.md, "Where Ray listens"). Other keywords (``log_to_driver``,
    ...) go to ``ray.init``; the ones that decide where a private instance listens are refused.
    """
    import ray
    fixed = {"_node_ip_address", "include_dashboard", "dashboard_host", "address"} & set(kwargs)
    if fixed:
        raise ValueError(f"init_ray sets {sorted(fixed)} itself")
    if address in (None, "", LOCAL):
        kwargs.setdefault("_temp_dir", private_temp_dir())
        with _node_ip_is_loopback():
            ctx = ray.init(address=LOCAL, num_cpus=num_cpus, _node_ip_address=LOOPBACK, include_dashboard=False,
                           dashboard_host=LOOPBACK, **kwargs)
        # (a local ray.init gives a RayContext: its declared BaseContext has no address_info)
        node_ip = cast("RayContext", ctx).address_info.get("node_ip_address")
        if node_ip != LOOPBACK:    # e.g. a host without IPv4 loopback: Ray's servers would bind every interface
            ray.shutdown()
            raise RuntimeError(f"the local Ray node took the address {node_ip!r}, not {LOOPBACK}; refusing to run "
                               "a Ray instance that listens beyond loopback")
        return ctx
    if not address.startswith("ray://") and _loopback_address(address):   # a cluster on this machine's loopback
        # joined as a node of 127.0.0.1: otherwise the driver looks for its raylet under the machine's
        # external address, which such a cluster has not, and waits for it forever
        with _node_ip_is_loopback():
            return ray.init(address=address, _node_ip_address=LOOPBACK, **kwargs)
    return ray.init(address=address, **kwargs)


def _loopback_address(address: str) -> bool:
    """Whether ``address`` (``HOST:PORT``) names a host on the loopback interface (as another ``init_ray``'s
    private instance does)."""
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False

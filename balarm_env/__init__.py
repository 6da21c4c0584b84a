"""BalArm: a reinforcement-learning environment for base-disturbance control of long-reach manipulators.

Importing the package registers the environments with Gymnasium:

| id | task | action |
|---|---|---|
| ``BalArm-v1`` | the paper's scenario, variable tip mass | ``Box(-1, 1, (2,))``: [τ3/τ_max, valve] |
| ``BalArmFixedMass-v1`` | the same with the hydraulics removed (5 kg tip) | ``Box(-1, 1, (1,))`` |
| ``BalArmRandom-v1`` | randomised tasks and parameters | ``Box(-1, 1, (2,))`` |
| ``BalArmRough-v1`` | the random tasks under real conditions (noise, delay, lag, road, pushes) | ``Box(-1, 1, (2,))`` |

Each id also has its ``-v0`` version (the failure costs only ``failure_penalty``: see the env docstrings'
version history).
"""
import hashlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from gymnasium.envs.registration import register, registry


def _use_source_keyed_numba_cache() -> None:
    """Keep numba's on-disk cache in a directory named by a hash of this package's sources.

    numba invalidates a cached function when its own file changes, but not when a function it calls (in
    another module) does: an edited physics kernel could otherwise run inside a stale compiled env step.
    A new hash for any source change gives a fresh cache. ``NUMBA_CACHE_DIR`` set by the user wins.

    The cache never goes beside the sources (numba's default, which writes into ``site-packages`` for an
    installed package, or fails when that is read-only): the first writable of ``NUMBA_CACHE_DIR``,
    ``$XDG_CACHE_HOME/balarm_env`` (or ``~/.cache/balarm_env``) and a private per-user directory under the
    system's temporary directory; with none writable (no HOME, a read-only disk) the functions are compiled
    uncached, after one warning.
    """
    from . import _jit
    user = os.environ.get("NUMBA_CACHE_DIR")
    if user and _jit.usable_cache_dir(Path(user)):
        return
    h = hashlib.sha1()
    for f in sorted(Path(__file__).parent.rglob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    name = f"numba-{h.hexdigest()[:16]}"
    for root, private in _cache_roots():
        cache = root / name
        if _jit.usable_cache_dir(cache, private=private):
            break
    else:
        _jit.disable_cache("no writable cache directory (tried " + ", ".join(
            str(r) for r in ([user] if user else []) + [root for root, _ in _cache_roots()]) + ")")
        return
    try:
        os.utime(cache)   # "last used": what the pruning below reads
    except OSError:
        pass
    _prune_stale_caches(cache.parent, keep=cache)
    import numba
    numba.config.CACHE_DIR = str(cache)  # type: ignore[attr-defined]  # numba.config sets its names at run time


def _cache_roots() -> Iterator[tuple[Path, bool]]:
    """(directory, private) pairs to try for the cache: the per-user cache, then ``<tmp>/balarm_env-numba-<uid>``
    (private: created 0700 and used only if owned by this user and writable by no one else, since numba's
    cache files are pickles)."""
    xdg = os.environ.get("XDG_CACHE_HOME")
    try:
        home = Path(xdg) if xdg else Path.home() / ".cache"
        yield home / "balarm_env", False
    except (RuntimeError, KeyError):   # no HOME and no passwd entry
        pass
    uid = os.getuid() if hasattr(os, "getuid") else os.environ.get("USERNAME", "user")
    try:
        tmp = tempfile.gettempdir()
    except OSError:   # no usable temporary directory at all
        return
    yield Path(tmp) / f"balarm_env-numba-{uid}", True


STALE_CACHE_DAYS = 14


def _prune_stale_caches(root: Path, keep: Path, days: float = STALE_CACHE_DAYS) -> None:
    """Delete ``numba-*`` cache directories under ``root`` (one per version of the sources) that no import
    has used for ``days`` days. A directory still in use by another checkout is touched at its every import,
    so it is never that old; errors (a concurrent delete, permissions) are ignored."""
    import shutil
    import time
    cutoff = time.time() - days * 86400
    try:
        stale = [d for d in root.glob("numba-*") if d != keep and d.is_dir() and d.stat().st_mtime < cutoff]
    except OSError:
        return
    for d in stale:
        shutil.rmtree(d, ignore_errors=True)


_use_source_keyed_numba_cache()

__version__ = "0.1.0"

# v1 (the current versions): a failure also costs the episode's 1000 steps at the bound of a step's cost
# (EnvConfig.failure_horizon), the bounce term capped so that the bound is one (EnvConfig.bounce_cap): no failing
# episode scores above a surviving one; each real condition draws from its own random stream
# (EnvConfig.random_streams); a substep is split where a support meets or leaves a bump (EnvConfig.split_bump_edges);
# v0 kept bit for bit
V1_IDS = ("BalArm-v1", "BalArmFixedMass-v1", "BalArmRandom-v1", "BalArmRough-v1")
V0_IDS = ("BalArm-v0", "BalArmFixedMass-v0", "BalArmRandom-v0", "BalArmRough-v0")
ENV_IDS = V1_IDS + V0_IDS   # every registered id, the current versions first
EPISODE_STEPS = 1000        # every id's time limit (max_episode_steps)
_ENTRY = {"BalArm": ("BalArmEnv", "make_balarm_vec"),
          "BalArmFixedMass": ("BalArmFixedMassEnv", "make_fixed_mass_vec"),
          "BalArmRandom": ("BalArmRandomEnv", "make_random_vec"),
          "BalArmRough": ("BalArmRoughEnv", "make_rough_vec")}
BOUNCE_CAP = 5e-3           # v1: the bounce term's cap [m] (above every surviving episode measured: about 4 mm)
_VERSION_KWARGS: dict[str, dict[str, float | str | bool]] = {
    "v0": {}, "v1": {"failure_horizon": EPISODE_STEPS, "bounce_cap": BOUNCE_CAP, "random_streams": "per_condition",
           "split_bump_edges": True}}

for _id in ENV_IDS:
    if _id not in registry:
        _name, _version = _id.rsplit("-", 1)
        register(id=_id, entry_point=f"balarm_env.envs.balarm:{_ENTRY[_name][0]}",
                 vector_entry_point=f"balarm_env.envs.vector:{_ENTRY[_name][1]}", max_episode_steps=EPISODE_STEPS,
                 kwargs=dict(_VERSION_KWARGS[_version]))

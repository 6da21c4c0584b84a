"""``balarm bench --against COMMIT``: this checkout's envs against another commit's, in one process.

The other commit's ``balarm_env`` is taken from git (``git archive``) into a temporary directory under another
package name (every ``balarm_env`` in its sources renamed), imported beside this one with its ids registered
under a prefix, and both trees' envs are timed in turn: the vector env (``BalArm-v0``, the ideal plant, N = 1024,
one thread, best of 3 × 200 random steps each) and the single env's step (best of 3 × 3000 random actions)
with ``Pendulum-v1``'s beside it. Each pair times one tree right after the other, the order alternating, so
that a drift of the machine hits both alike; the verdict is the median over the pairs.
"""
from __future__ import annotations

import io
import re
import subprocess
import sys
import tarfile
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

PREFIX = "AB"           # the other tree's ids: "AB" + id
ENV_ID = "BalArm-v0"    # in every tree since the first, and the ideal plant


def materialise(commit: str, dest: Path, repo: Path | None = None) -> str:
    """Write ``commit``'s ``balarm_env`` under ``dest`` as a package of another name (returned): each
    ``balarm_env`` in its ``.py`` files renamed. A ValueError naming the commit if git cannot give it."""
    repo = repo or Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "-C", str(repo), "archive", "--format=tar", commit, "balarm_env"],
                             capture_output=True, timeout=120)
    except (OSError, subprocess.SubprocessError) as e:
        raise ValueError(f"--against needs git and a checkout of the repository ({e})") from None
    if out.returncode != 0:
        raise ValueError(f"git cannot give balarm_env at {commit!r} ({out.stderr.decode().strip()}); give a commit "
                         f"of this checkout (git log --oneline)")
    name = "balarm_ab_" + re.sub(r"\W", "_", commit)[:40]
    with tarfile.open(fileobj=io.BytesIO(out.stdout)) as tar:
        tar.extractall(dest, filter="data")
    pkg = dest / name
    (dest / "balarm_env").rename(pkg)
    for py in pkg.rglob("*.py"):
        py.write_text(re.sub(r"\bbalarm_env\b", name, py.read_text()))
    return name


def load(commit: str, dest: Path, repo: Path | None = None) -> str:
    """Import ``commit``'s package from ``dest`` with its ids registered as ``PREFIX + id``; returns its name."""
    import gymnasium as gym
    import gymnasium.envs.registration as registration
    name = materialise(commit, dest, repo)
    original, real = registration.register, registration.registry
    fresh: dict[str, Any] = {}   # (a tree registers only ids not there yet: it sees none, then they move over)

    def prefixed(id: str, **kwargs: Any) -> None:
        original(id=PREFIX + id, **kwargs)
    sys.path.insert(0, str(dest))
    registration.register = gym.register = prefixed   # type: ignore[assignment]
    registration.registry = fresh
    try:
        __import__(name)
    finally:
        registration.register = gym.register = original
        registration.registry = real
    real.update(fresh)
    return name


def compare(pairs: int = 7, env_id: str = ENV_ID) -> dict[str, Any]:
    """Time this tree's envs (``env_id``) against the loaded tree's (``PREFIX + env_id``) by
    :func:`~balarm_env.bench.interleaved_ratio` over ``pairs`` alternating pairs: the vector env's time per
    env-step, the single env's step, and this tree's single env against ``Pendulum-v1``."""
    import gymnasium as gym

    import balarm_env  # noqa: F401

    from .bench import interleaved_ratio, time_single, time_vector

    def vec(i: str) -> Any:
        return gym.make_vec(i, num_envs=1024, vectorization_mode="vector_entry_point", num_threads=1)

    def per_env_step(v: Any) -> Callable[[], float]:
        return lambda: 1.0 / max(time_vector(v, 200) for _ in range(3))

    def per_step(e: Any) -> Callable[[], float]:
        return lambda: min(time_single(e, 3000) for _ in range(3))
    new_v, old_v = vec(env_id), vec(PREFIX + env_id)
    new_s, old_s, pend = gym.make(env_id), gym.make(PREFIX + env_id), gym.make("Pendulum-v1")
    try:
        return {"pairs": pairs, "env_id": env_id,
                "vector": interleaved_ratio(per_env_step(new_v), per_env_step(old_v), pairs, alternate=True),
                "single": interleaved_ratio(per_step(new_s), per_step(old_s), pairs, alternate=True),
                "single_over_pendulum": interleaved_ratio(per_step(new_s), per_step(pend), pairs, alternate=True)}
    finally:
        for e in (new_v, old_v):
            e.close()


def run(commit: str, pairs: int = 7) -> dict[str, Any]:
    """Load ``commit``'s tree (its numba cache in the temporary directory, gone after) and :func:`compare`."""
    with tempfile.TemporaryDirectory(prefix="balarm_ab_") as d:
        load(commit, Path(d))
        res = compare(pairs)
    res["against"] = commit
    return res


def table(res: dict[str, Any]) -> str:
    def cell(r: dict[str, float]) -> str:
        return f"**{r['ratio']:.3f}×** ({r['low']:.3f}–{r['high']:.3f})"
    return "\n".join([
        f"| `{res['env_id']}`, this tree / {res['against']} ({res['pairs']} pairs, alternating) | median (range) |",
        "|---|---|",
        f"| vector env, N = 1024, one thread: time per env-step | {cell(res['vector'])} |",
        f"| single env: time per step | {cell(res['single'])} |",
        f"| single env / `Pendulum-v1` (this tree) | {cell(res['single_over_pendulum'])} |"])

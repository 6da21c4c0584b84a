"""Teacher-labelled episodes: one process (:func:`collect`), spawned workers that exit with their parent and
stop at once when it stops (:func:`collect_parallel`, on :class:`agents.runguard.process_pool`), or Ray tasks
on a cluster or a private loopback instance (:class:`ray_tasks`: the same :func:`collect` on the same chunks of
seeds, so the same bits)."""
from __future__ import annotations

import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import runguard
from .student import load_student

if TYPE_CHECKING:

    from ray import ObjectRef
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.vec_env import VecNormalize

# (observations, the teacher's actions, each episode's return of the executed mixture)
Episodes = tuple[np.ndarray, np.ndarray, list[float]]
# a runguard.run_command body: (argv, state) -> exit status
Body = Callable[[list[str] | None, dict[str, Any]], int]

__all__ = ["collect", "collect_parallel", "ray_tasks", "RemoteTaskError",
           "task_errors_are_one_line", "student_bytes"]


def collect(env_id: str, seeds: Iterable[int], beta: float, rng_key: Sequence[int],
            student: BaseAlgorithm | None = None, normalize: VecNormalize | None = None,
            teacher_kwargs: dict[str, Any] | None = None, max_steps: int | None = None,
            log: Callable[[str], object] = print, teacher: str = "mpc-oracle", noise: float = 0.0,
            env_kwargs: dict[str, Any] | None = None) -> Episodes:
    """Roll out one episode per seed and label every visited state with the teacher's action.

    The executed action is the teacher's with probability ``beta`` (each step), else the student's
    (deterministic, on normalised observations). A teacher's executed action gets Gaussian noise of a
    standard deviation drawn per episode from [0, ``noise``] (DART: the teacher shows how it recovers
    from the perturbed states a student will reach; the label stays its clean action). Random draws come
    from ``np.random.default_rng([*rng_key, seed])``, so an episode is the same whichever worker runs it.
    Returns (observations, teacher actions, per-episode returns of the executed mixture).
    """
    import gymnasium as gym

    import balarm_env  # noqa: F401
    from baselines import make_controller
    env = gym.make(env_id, **(env_kwargs or {}))
    obs_l: list[np.ndarray] = []
    act_l: list[np.ndarray] = []
    rets: list[float] = []
    for seed in seeds:
        rng = np.random.default_rng([*rng_key, int(seed)])
        sigma = noise * rng.random()
        expert = make_controller(teacher, env_id, **(teacher_kwargs or {}))
        if callable(getattr(expert, "bind", None)):
            expert.bind(env)  # type: ignore[attr-defined]  # the controllers that have one (mpc-oracle)
        obs, _ = env.reset(seed=int(seed))
        state, start, ret, n = None, True, 0.0, 0
        while True:
            a_t, state = expert.predict(obs, state=state, episode_start=np.array([start]))
            start = False
            obs_l.append(obs)
            act_l.append(np.asarray(a_t, np.float32))
            if student is not None and rng.random() >= beta:
                assert normalize is not None, "a student comes with its normalisation"
                a, _ = student.predict(normalize.normalize_obs(obs[None]), deterministic=True)
                a = a[0]
            else:
                a = np.clip(a_t + sigma * rng.standard_normal(a_t.shape), -1.0, 1.0).astype(np.float32)
            obs, r, te, tr, _ = env.step(a)
            ret += float(r)
            n += 1
            if te or tr or (max_steps is not None and n >= max_steps):
                break
        rets.append(ret)
        log(f"  seed {seed}: {n} steps, return {ret:.1f}" + (" (terminated)" if te else ""))
    env.close()
    return np.array(obs_l, np.float32), np.array(act_l, np.float32), rets


def _collect_worker(job: dict[str, Any]) -> tuple[Episodes, list[str]]:
    """One worker process's share of a round (spawned: it loads the student from the run directory, the one
    this command has just saved there, so without a check of its pickles: ``agents.policy.check_pickles``
    decided on the run when the command resumed it)."""
    import torch
    torch.set_num_threads(1)
    student = normalize = None
    if job["run"] is not None:
        student, normalize = load_student(Path(job["run"]), job["env_id"], job["env_kwargs"])
    lines: list[str] = []
    out = collect(job["env_id"], job["seeds"], job["beta"], job["rng_key"], student, normalize,
                  job["teacher_kwargs"], job["max_steps"], lines.append, job["teacher"], job["noise"],
                  job["env_kwargs"])
    return out, lines


def _collect_task(job: dict[str, Any], student: tuple[bytes, bytes] | None) -> tuple[Episodes, list[str]]:
    """A Ray task's share of a round: the student comes by value (``model.zip`` and ``vecnormalize.pkl``, as
    bytes: a remote node does not see the run directory), written to a private directory and loaded as a
    spawned worker loads it from the run, so the task labels exactly what that worker would."""
    if student is None:
        return _collect_worker({**job, "run": None})
    with tempfile.TemporaryDirectory(prefix="balarm-student-") as d:
        Path(d, "model.zip").write_bytes(student[0])
        Path(d, "vecnormalize.pkl").write_bytes(student[1])
        return _collect_worker({**job, "run": d})


def student_bytes(run: Path) -> tuple[bytes, bytes]:
    """The saved student of ``run`` by value: (``model.zip``, ``vecnormalize.pkl``)."""
    return (run / "model.zip").read_bytes(), (run / "vecnormalize.pkl").read_bytes()


def collect_parallel(workers: int, env_id: str, seeds: Iterable[int], beta: float, rng_key: Sequence[int],
                     run: Path | None, model: BaseAlgorithm | None, normalize: VecNormalize | None,
                     teacher_kwargs: dict[str, Any] | None, max_steps: int | None, teacher: str, noise: float,
                     env_kwargs: dict[str, Any] | None = None, ray: ray_tasks | None = None) -> Episodes:
    """:func:`collect` over ``seeds``, split across ``workers`` spawned processes (one: in this process), or
    with ``ray`` across ``workers`` Ray tasks (the same split; one task if ``workers`` is 1). The student (if
    any) is the one saved in ``run``; results come back in the order of ``seeds``."""
    seeds = [int(s) for s in seeds]
    if ray is None and (workers <= 1 or len(seeds) < 2):
        return collect(env_id, seeds, beta, rng_key, model, normalize, teacher_kwargs, max_steps,
                       teacher=teacher, noise=noise, env_kwargs=env_kwargs)
    chunks = [c.tolist() for c in np.array_split(np.array(seeds), max(1, min(workers, len(seeds))))]
    jobs = [dict(env_id=env_id, seeds=c, beta=beta, rng_key=list(rng_key), run=None if model is None else str(run),
                 teacher_kwargs=teacher_kwargs, max_steps=max_steps, teacher=teacher, noise=noise,
                 env_kwargs=dict(env_kwargs or {})) for c in chunks]
    if ray is not None:
        student = None if model is None or run is None else ray.put(student_bytes(run))
        refs = [ray.submit(_collect_task, j, student, what=f"collecting seeds {j['seeds'][0]}-{j['seeds'][-1]}")
                for j in jobs]
        results = ray.get(refs)
    else:
        with runguard.process_pool(len(jobs)) as pool:
            results = list(pool.map(_collect_worker, jobs))
    obs: list[np.ndarray] = []
    acts: list[np.ndarray] = []
    rets: list[float] = []
    for (o, a, r), lines in results:
        obs.append(o)
        acts.append(a)
        rets += r
        for ln in lines:
            print(ln)
    return np.concatenate(obs), np.concatenate(acts), rets


class RemoteTaskError(RuntimeError):
    """A Ray task that failed (its exception, or its worker's or node's death), in one line."""


def _one_line(text: str, limit: int = 400) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[:limit - 3] + "..."


class ray_tasks:
    """Ray for a command's length: ``address`` ``"local"`` starts a private instance on 127.0.0.1 with ``cpus``
    CPUs, anything else (``auto``, ``HOST:PORT``, ``ray://HOST:PORT``) joins that running cluster, both through
    ``balarm_env.integrations.ray.init_ray``. :meth:`submit` runs a function of this package as a task of one
    CPU; :meth:`get` and :meth:`as_completed` wait in short slices, so a SIGINT or SIGTERM stops the command at
    once. Leaving the block by an exception (a stop, a failed task) cancels every unfinished task
    (``ray.cancel(force=True)``: its worker is killed); leaving it at all shuts Ray down (a private instance
    stops, a cluster only loses this driver). ``ray.init`` puts in its own SIGTERM handler; the command's
    SIGINT and SIGTERM handlers are put back after it. A failed task is a :class:`RemoteTaskError` naming the
    task and its exception in one line. Test hook: :func:`runguard.point` ``ray-tasks`` (``ray-tasks:<n>``:
    the n-th batch) once a batch of tasks is submitted."""

    def __init__(self, address: str, cpus: int) -> None:
        self.address, self.cpus = address, cpus
        self.pending: dict[ObjectRef[Any], str] = {}      # object ref -> what the task does

    def __enter__(self) -> ray_tasks:
        import logging
        import signal

        import ray

        from balarm_env.integrations.ray import LOCAL, init_ray
        self._ray = ray
        self.local = self.address in ("", LOCAL)
        kept = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            init_ray(LOCAL if self.local else self.address, num_cpus=self.cpus if self.local else None,
                     log_to_driver=False, logging_level=logging.WARNING)
        except BaseException:
            ray.shutdown()            # a stop while Ray starts: no half-started instance is left behind
            raise
        finally:
            for s, h in kept.items():
                if h is not None:
                    signal.signal(s, h)
        where = f"a private Ray instance on 127.0.0.1 with {self.cpus} CPUs" if self.local else \
            f"the Ray cluster at {self.address}"
        print(f"ray: tasks run on {where} ({ray.cluster_resources().get('CPU', 0):g} CPUs)", flush=True)
        return self

    def put(self, value: object) -> ObjectRef[Any]:
        return self._ray.put(value)

    def submit(self, fn: Callable[..., object], *args: object, what: str) -> ObjectRef[Any]:
        ref = self._ray.remote(num_cpus=1)(fn).remote(*args)
        self.pending[ref] = what
        return ref

    def as_completed(self, refs: Iterable[ObjectRef[Any]]) -> Iterator[tuple[ObjectRef[Any], Any]]:
        """``(ref, value)`` of each task of ``refs`` as it finishes."""
        left = list(refs)
        if left:
            runguard.point("ray-tasks")
        while left:
            done, left = self._ray.wait(left, num_returns=1, timeout=0.5)
            for ref in done:
                yield ref, self._value(ref)

    def get(self, refs: Sequence[ObjectRef[Any]]) -> list[Any]:
        """The values of ``refs``, in their order."""
        values = dict(self.as_completed(refs))
        return [values[r] for r in refs]

    def _value(self, ref: ObjectRef[Any]) -> Any:
        from ray.exceptions import RayError, RayTaskError
        what = self.pending.pop(ref, "a task")
        try:
            return self._ray.get(ref)
        except RayTaskError as e:
            cause = getattr(e, "cause", None)
            msg = f"{type(cause).__name__}: {cause}" if cause is not None else str(e).splitlines()[0]
            raise RemoteTaskError(_one_line(f"{what} failed on a Ray worker: {msg}")) from None
        except RayError as e:
            raise RemoteTaskError(_one_line(f"{what} failed on a Ray worker: {type(e).__name__}: {e}")) from None

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        try:
            if kind is not None:
                for ref in list(self.pending):
                    try:
                        self._ray.cancel(ref, force=True)
                    except Exception:
                        pass
        finally:
            self.pending.clear()
            self._ray.shutdown()


def task_errors_are_one_line(name: str, body: Body) -> Body:
    """``body(argv, state)`` (a :func:`runguard.run_command` body) whose failed Ray task ends the command with
    one line on stderr, ``<name>: error: ...``, and exit status 1."""
    import sys

    def wrapped(argv: list[str] | None, state: dict[str, Any]) -> int:
        try:
            return body(argv, state)
        except RemoteTaskError as e:
            print(f"{name}: error: {e}", file=sys.stderr, flush=True)
            return 1
    return wrapped

"""Teacher-labelled episodes: one process (:func:`collect`) or spawned workers that exit with their parent and
stop at once when it stops (:func:`collect_parallel`, :class:`worker_pool`)."""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from .student import load_student

__all__ = ["collect", "collect_parallel", "worker_pool", "exit_with_parent"]


def collect(env_id: str, seeds, beta: float, rng_key, student=None, normalize=None,
            teacher_kwargs: dict | None = None, max_steps: int | None = None, log=print,
            teacher: str = "mpc-oracle", noise: float = 0.0, env_kwargs: dict | None = None):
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
    obs_l, act_l, rets = [], [], []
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


def exit_with_parent(parent: int) -> None:
    """In a collecting worker: exit as soon as the distill process ``parent`` that spawned it is gone (a
    SIGTERM or a kill of that process alone would otherwise leave the workers labelling a round nobody will
    save). ``parent`` comes from that process, not from ``os.getppid()`` here: the worker may start after it
    has died."""
    import threading

    def watch():
        while os.getppid() == parent:
            time.sleep(0.2)
        os._exit(1)
    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _collect_worker(job: dict):
    """One worker process's share of a round (spawned: it loads the student from the run directory)."""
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


class worker_pool:
    """A spawned ``ProcessPoolExecutor`` of ``n`` workers that exit with this process; leaving the block by
    an exception (a stop, a failed job) terminates the workers at once instead of waiting for their jobs."""

    def __init__(self, n: int) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        self.pool = ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"), initializer=exit_with_parent,
                                        initargs=(os.getpid(),))

    def __enter__(self):
        return self.pool

    def __exit__(self, kind, exc, tb) -> None:
        if kind is None:
            self.pool.shutdown(wait=True)
            return
        procs = list(getattr(self.pool, "_processes", {}).values())
        for proc in procs:
            if proc.is_alive():
                proc.terminate()
        self.pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.join(5)


def collect_parallel(workers: int, env_id: str, seeds, beta: float, rng_key, run: Path | None, model, normalize,
                     teacher_kwargs: dict, max_steps, teacher: str, noise: float, env_kwargs: dict | None = None):
    """:func:`collect` over ``seeds``, split across ``workers`` spawned processes (one: in this process).
    The student (if any) is the one saved in ``run``; results come back in the order of ``seeds``."""
    seeds = [int(s) for s in seeds]
    if workers <= 1 or len(seeds) < 2:
        return collect(env_id, seeds, beta, rng_key, model, normalize, teacher_kwargs, max_steps,
                       teacher=teacher, noise=noise, env_kwargs=env_kwargs)
    chunks = [c.tolist() for c in np.array_split(np.array(seeds), min(workers, len(seeds)))]
    jobs = [dict(env_id=env_id, seeds=c, beta=beta, rng_key=list(rng_key), run=None if model is None else str(run),
                 teacher_kwargs=teacher_kwargs, max_steps=max_steps, teacher=teacher, noise=noise,
                 env_kwargs=dict(env_kwargs or {})) for c in chunks]
    with worker_pool(len(jobs)) as pool:
        results = list(pool.map(_collect_worker, jobs))
    obs, acts, rets = [], [], []
    for (o, a, r), lines in results:
        obs.append(o)
        acts.append(a)
        rets += r
        for ln in lines:
            print(ln)
    return np.concatenate(obs), np.concatenate(acts), rets


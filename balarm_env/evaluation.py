"""One evaluation harness for classical and learned policies (``balarm evaluate``).

The harness takes policy *objects* (anything with SB3's ``predict``); turning a controller name or a
saved agent's path into one is the job of the layers above (``agents.policy.resolve_policy``).

Episode k of an evaluation uses seed ``seed + k``. Every policy is driven through the same loop: the
observation goes to ``policy.predict(obs, state, episode_start, deterministic=True)``, the action to
``env.step``, and the metrics below are computed from the env's ``info``.
"""
from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import balarm_env
from balarm_env.envs.core import failure_name
from balarm_env.physics import DEFAULT_DT as DT

__all__ = ["METRICS", "episode_metrics", "run_episode", "evaluate", "check_env_id", "format_table", "save_json",
           "with_observation_kwargs"]

METRICS = ("return", "rms_pitch", "rms_pitch_after_1s", "max_abs_pitch", "rms_bounce", "max_abs_bounce",
           "initial_error_torque", "error_torque_settle_s", "comp_energy_j", "fluid_moved_kg", "failures")
SETTLE_THRESHOLD = 0.5  # N m
AFTER_S = 1.0           # rms_pitch_after_1s starts here [s]


def episode_metrics(trace: dict[str, Any]) -> dict[str, Any]:
    """Metrics of one episode from its trace.

    ``trace`` holds arrays over the steps (one sample after each step): ``reward``, ``pitch``, ``bounce``,
    ``t_arms``, ``tau3``, ``q3_rate``, ``fluid_mass``, ``time``; the reset values ``t_arms0`` and
    ``fluid0``; and ``failed`` (bool). ``rms_pitch_after_1s`` is the RMS pitch of the samples from
    t = 1 s on (recovering from the start's imbalance and cancelling the main arm's motion are different
    skills); an episode that ends before 1 s gives its whole-episode RMS.
    """
    pitch = np.asarray(trace["pitch"], float)
    bounce = np.asarray(trace["bounce"], float)
    t_arms = np.concatenate([[trace["t_arms0"]], np.asarray(trace["t_arms"], float)])
    times = np.concatenate([[0.0], np.asarray(trace["time"], float)])
    over = np.nonzero(np.abs(t_arms) > SETTLE_THRESHOLD)[0]
    fluid = np.concatenate([[trace["fluid0"]], np.asarray(trace["fluid_mass"], float)])
    late = pitch[times[1:] >= AFTER_S - 1e-9]
    power = np.abs(np.asarray(trace["tau3"], float) * np.asarray(trace["q3_rate"], float))
    return {
        "return": float(np.sum(trace["reward"])),
        "rms_pitch": float(np.sqrt(np.mean(pitch ** 2))),
        "rms_pitch_after_1s": float(np.sqrt(np.mean((late if len(late) else pitch) ** 2))),
        "max_abs_pitch": float(np.max(np.abs(pitch))),
        "rms_bounce": float(np.sqrt(np.mean(bounce ** 2))),
        "max_abs_bounce": float(np.max(np.abs(bounce))),
        "initial_error_torque": float(trace["t_arms0"]),
        "error_torque_settle_s": float(times[over[-1]]) if len(over) else 0.0,
        "comp_energy_j": float(np.sum(power) * DT),
        "fluid_moved_kg": float(np.sum(np.abs(np.diff(fluid)))),
        "failures": int(bool(trace["failed"])),
    }


_TRACE_KEYS = ("pitch", "bounce", "t_arms", "tau3", "q3_rate", "fluid_mass", "time", "t_main", "t_comp",
               "valve_opening", "tau1", "tau2", "q3")


def run_episode(env: gym.Env[Any, Any], policy: Any, seed: int, options: dict[str, Any] | None = None,
                on_step: Callable[[gym.Env[Any, Any], int], object] | None = None) -> dict[str, Any]:
    """Run one episode; return its trace (see :func:`episode_metrics`) with extra plotting series.

    A policy with a ``bind(env)`` method (``mpc-oracle`` reads the true task; ``mpc`` the reward weights)
    is bound to the env before the reset. ``on_step(env, k)``, if given, is called after the reset (k = 0)
    and after the k-th step (a video grabs its frames there).
    """
    if callable(getattr(policy, "bind", None)):
        policy.bind(env)
    obs, info = env.reset(seed=seed, options=options)
    if on_step is not None:
        on_step(env, 0)
    trace: dict[str, Any] = {k: [] for k in _TRACE_KEYS}
    trace.update(reward=[], t_arms0=float(info["t_arms"]), fluid0=float(info["fluid_mass"]), failed=False,
                 info0=info)
    state, start = None, np.ones((1,), dtype=bool)
    predict_s = trace["predict_s"] = []
    while True:
        t0 = time.perf_counter()
        action, state = policy.predict(obs, state=state, episode_start=start, deterministic=True)
        predict_s.append(time.perf_counter() - t0)
        start = np.zeros((1,), dtype=bool)
        obs, reward, terminated, truncated, info = env.step(action)
        trace["reward"].append(reward)
        if on_step is not None:
            on_step(env, len(trace["reward"]))
        for k in _TRACE_KEYS:
            trace[k].append(float(info[k]))
        if terminated or truncated:
            trace["failed"] = bool(terminated and info.get("failure_code"))
            trace["failure"] = failure_name(info.get("failure_code", 0))
            break
    return trace


def check_env_id(env_id: str) -> str:
    """``env_id`` if it is a BalArm env (the harness reads BalArm's info), else a ValueError listing the ids."""
    if env_id not in gym.registry:
        raise ValueError(f"unknown env id {env_id!r}; BalArm ids: {list(balarm_env.ENV_IDS)}")
    entry = gym.spec(env_id).entry_point
    if not (isinstance(entry, str) and entry.startswith("balarm_env.")):
        raise ValueError(f"{env_id} is not a BalArm env; the harness scores BalArm ids only "
                         f"({', '.join(balarm_env.ENV_IDS)}), whose info carries the physical quantities it measures")
    return env_id


def with_observation_kwargs(policy: Any, env_kwargs: dict[str, Any] | None) -> dict[str, Any]:
    """``env_kwargs`` plus the env keywords that ``policy``'s observations need (its ``observation_kwargs``,
    e.g. ``observe_action=True`` for an agent trained on the 26-entry observation); a contradiction is a
    ValueError."""
    out = dict(env_kwargs or {})
    for k, v in (getattr(policy, "observation_kwargs", None) or {}).items():
        if k in out and out[k] != v:
            raise ValueError(f"the policy needs the env keyword {k}={v!r} (its observation), but {k}={out[k]!r} "
                             "was given; drop it from env_kwargs")
        out[k] = v
    return out


def _make_env(env_id: str, env_kwargs: dict[str, Any] | None) -> gym.Env[Any, Any]:
    return gym.make(check_env_id(env_id), **(env_kwargs or {}))


def evaluate(policy: Any, env_id: str, episodes: int, seed: int, env_kwargs: dict[str, Any] | None = None,
             policy_name: str | None = None, keep_traces: bool = False,
             on_episode: Callable[[dict[str, Any]], object] | None = None) -> dict[str, Any]:
    """Score ``policy`` on ``episodes`` episodes with seeds seed, seed+1, ...; the harness's JSON layout.
    ``on_episode(metrics)`` after each episode (a progress bar), with that episode's metrics and seed."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not callable(getattr(policy, "predict", None)):
        raise TypeError(f"policy must have a predict(obs, state, episode_start, deterministic) method, got "
                        f"{type(policy).__name__}; resolve names and paths with agents.policy.resolve_policy")
    env = _make_env(env_id, with_observation_kwargs(policy, env_kwargs))
    per, traces, times = [], [], []
    for k in range(episodes):
        tr = run_episode(env, policy, seed + k)
        times.append(tr["predict_s"])
        m = episode_metrics(tr)
        m["seed"] = seed + k
        per.append(m)
        if keep_traces:
            traces.append(tr)
        if on_episode is not None:
            on_episode(m)
    env.close()
    agg = {key: {"mean": float(np.mean([m[key] for m in per])), "std": float(np.std([m[key] for m in per]))}
           for key in METRICS}
    out = {"policy": policy_name or getattr(policy, "name", type(policy).__name__), "env": env_id,
           "episodes": episodes, "seed": seed,
           "env_kwargs": env_kwargs or {}, "aggregate": agg, "per_episode": per,
           # the policy's decision time (wall clock, median over every step: a benchmark figure, not a metric)
           "us_per_action": 1e6 * float(np.median(np.concatenate(times)))}
    if keep_traces:
        out["traces"] = traces
    return out


_UNITS = {"return": "", "rms_pitch": "rad", "rms_pitch_after_1s": "rad", "max_abs_pitch": "rad", "rms_bounce": "m",
          "max_abs_bounce": "m",
          "initial_error_torque": "N m", "error_torque_settle_s": "s", "comp_energy_j": "J",
          "fluid_moved_kg": "kg", "failures": ""}


def _fmt(v: float) -> str:
    if v == 0 or (1e-2 <= abs(v) < 1e4):
        return f"{v:.3f}"
    return f"{v:.3e}"


def format_table(results: list[dict[str, Any]]) -> str:
    """A Markdown table: one row per result, mean ± std of every metric (and the median decision time)."""
    timed = all("us_per_action" in r for r in results)
    head = "| policy | env | " + " | ".join(f"{k} [{_UNITS[k]}]" if _UNITS[k] else k for k in METRICS) + \
        (" | µs per action |" if timed else " |")
    sep = "|" + "---|" * (len(METRICS) + 2 + timed)
    rows = [head, sep]
    for r in results:
        cells = []
        for k in METRICS:
            mean, std = r["aggregate"][k]["mean"], r["aggregate"][k]["std"]
            std = 0.0 if std <= 1e-9 * max(abs(mean), 1e-300) else std   # rounding noise of identical episodes
            cells.append(f"{_fmt(mean)} ± {_fmt(std)}")
        if timed:
            cells.append(f"{r['us_per_action']:.0f}")
        rows.append(f"| {r['policy']} | {r['env']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def save_json(result: dict[str, Any], path: str | Path) -> None:
    clean = {k: v for k, v in result.items() if k != "traces"}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(clean, indent=2))



"""stable-baselines3 callbacks of ``balarm train``, ``balarm tune`` and ``balarm curves`` (with the latter's
stopwatch on the training env, :class:`TimedVecEnv`)."""
from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

if TYPE_CHECKING:
    import gymnasium as gym
    import optuna

__all__ = ["SaveVecNormalize", "SeededEvalCallback", "AtomicCheckpointCallback", "TrialEvalCallback", "TimedVecEnv",
           "SnapshotCallback"]


class SaveVecNormalize(BaseCallback):
    """Runs after EvalCallback saved a new best model: saves the VecNormalize statistics beside it, so the
    two always match, and, for a residual agent (``residual`` = (controller, scale, env id)), embeds the
    prior in ``best_model.zip`` (``agents.residual.embed_prior``), so that plain SB3 loads the whole policy."""

    def __init__(self, path: Path, residual: tuple[str, float, str] | None = None):
        super().__init__()
        self.path = path
        self.residual = residual

    def _on_step(self) -> bool:
        vn = self.model.get_vec_normalize_env()
        if vn is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            vn.save(str(self.path))
        if self.residual:
            from .residual import embed_prior, prior_settings
            embed_prior(self.path.parent / "best_model.zip", prior_settings(*self.residual, vn))
        return True


class SeededEvalCallback(EvalCallback):
    """EvalCallback that reseeds its env before every evaluation, so each one scores the same tasks.

    With ``resume=True`` it carries on the run's history: the evaluations in ``evaluations.npz`` up to the
    resumed timestep are kept (so the learning curve continues), and the best mean score so far (the one
    whose model is ``best_model.zip``) stays the bar a new best must clear. Evaluations fall due at the same
    timesteps as in an unbroken run (its call count starts from the resumed timestep), so one that was due
    after the checkpoint and lost with a kill is done again.
    """

    def __init__(self, eval_env: gym.Env[Any, Any] | VecEnv, seed: int, resume: bool = False, **kw: Any):
        super().__init__(eval_env, **kw)
        self._eval_seed = seed
        self._resume = resume

    def _init_callback(self) -> None:
        super()._init_callback()
        self.n_calls = _calls_done(self)
        path = Path(self.log_path + ".npz") if self.log_path else None
        if self._resume and path is not None and path.exists():
            d = np.load(path)
            results = [list(r) for r in d["results"]]
            if results:
                self.best_mean_reward = float(max(np.mean(r) for r in results))
            keep = [i for i, t in enumerate(d["timesteps"]) if t <= self.model.num_timesteps]
            self.evaluations_timesteps = [int(d["timesteps"][i]) for i in keep]
            self.evaluations_results = [results[i] for i in keep]
            self.evaluations_length = [list(d["ep_lengths"][i]) for i in keep]

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.eval_env.seed(self._eval_seed)
        return super()._on_step()


def _calls_done(cb: BaseCallback) -> int:
    """The calls a callback of this model had before (a resumed model's timesteps over its envs), so that a
    schedule of every k calls falls on the same timesteps as in an unbroken run."""
    return int(cb.model.num_timesteps) // max(1, cb.training_env.num_envs)


class AtomicCheckpointCallback(BaseCallback):
    """Every ``save_freq`` calls, a complete checkpoint written atomically, pruned to the newest ``keep``
    (on the timesteps of an unbroken run, when resumed)."""

    def __init__(self, save_freq: int, run: Path, off_policy: bool, keep: int):
        super().__init__()
        self.save_freq, self.run, self.off_policy, self.keep = save_freq, run, off_policy, keep

    def _init_callback(self) -> None:
        self.n_calls = _calls_done(self)
        self._first = self.n_calls + 1

    def _on_step(self) -> bool:
        from . import runguard
        if self.n_calls == self._first:
            runguard.point("first-step")
        if self.n_calls % self.save_freq == 0:
            from .checkpoints import save_checkpoint
            save_checkpoint(self.model, self.run, self.off_policy, self.keep)
        return True


class TrialEvalCallback(BaseCallback):
    """Evaluates every ``every`` calls on the seeded evaluation env, reports to an Optuna trial, prunes.

    The evaluation env shares the training env's normalisation statistics at each evaluation.
    """

    def __init__(self, trial: optuna.Trial, eval_env: VecEnv, every: int, seed: int, n_episodes: int):
        super().__init__()
        self.trial, self.eval_env, self.every = trial, eval_env, every
        self.seed, self.n_episodes = seed, n_episodes
        self.last = -np.inf
        self.n_reports = 0

    def _on_step(self) -> bool:
        if self.n_calls % self.every:
            return True
        self.evaluate_and_report()
        return True

    def evaluate_and_report(self) -> None:
        import optuna
        from stable_baselines3.common.evaluation import evaluate_policy
        from stable_baselines3.common.vec_env import VecNormalize
        if isinstance(self.eval_env, VecNormalize):
            # (the training env is normalised whenever the evaluation env is)
            self.eval_env.obs_rms = self.model.get_vec_normalize_env().obs_rms  # type: ignore[union-attr]
        self.eval_env.seed(self.seed)
        mean, _ = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.n_episodes, deterministic=True)
        self.last = float(mean)  # type: ignore[arg-type]  # a float: return_episode_rewards is False
        self.n_reports += 1
        self.trial.report(self.last, self.n_reports)
        if self.trial.should_prune():
            raise optuna.TrialPruned()


class TimedVecEnv(VecEnvWrapper):
    """A VecEnv with a stopwatch on its steps: ``env_s`` is the wall time spent in ``step_async`` and
    ``step_wait`` (the envs' physics and whatever wrappers lie inside: monitor, normalisation), ``steps`` the
    number of those steps (each of ``num_envs`` env steps)."""

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self.env_s = 0.0
        self.steps = 0

    def step_async(self, actions: np.ndarray) -> None:
        t0 = time.perf_counter()
        self.venv.step_async(actions)
        self.env_s += time.perf_counter() - t0

    def step_wait(self) -> VecEnvStepReturn:
        t0 = time.perf_counter()
        out = self.venv.step_wait()
        self.env_s += time.perf_counter() - t0
        self.steps += 1
        return out

    def reset(self) -> VecEnvObs:
        return self.venv.reset()


class SnapshotCallback(BaseCallback):
    """Snapshots of a run at fixed timesteps, the run's training clock, and two stops (``balarm curves``).

    * The first time the timesteps reach each of ``targets`` (ascending; those in ``taken`` are skipped), the
      model and its VecNormalize statistics are written into ``<snapshots>/<N>_steps/`` (``vecnormalize.pkl``
      and the files ``also`` first, ``model.zip`` last, each whole; signals held back meanwhile), then
      ``record(event)`` is called with ``kind="snapshot"``, ``target``, ``steps``, ``wall_s``, ``env_s`` and
      ``path``.
    * The clock: ``wall_s`` is ``wall0`` (the run's earlier sessions) plus this session's wall time since its
      training started, less the time the snapshots took to write; ``env_s`` is ``env0`` plus the seconds
      ``timer`` (the :class:`TimedVecEnv` on the model's env) spent stepping. :meth:`mark` records both at the
      current timesteps (``kind="mark"``); it runs every ``mark_every`` calls (the calls on which the run's
      checkpoints are written, so that a resume finds the clock at its checkpoint) and at the training's end.
      After a stop (SIGINT, SIGTERM: the caller marks it with ``at_last_step=True``) the clock is the one of
      the last step, so that the checkpoint written for the stop does not count as training.
    * Learning stops (the callback returns False) once the timesteps reach ``stop_at``, or after ``limit_s``
      seconds of this session's clock; ``stopped_by`` then says which (``"budget"``, ``"time limit"``).
    """

    def __init__(self, targets: list[int], snapshots: Path, record: Callable[[dict[str, Any]], object],
                 timer: TimedVecEnv | None = None, taken: set[int] | None = None, wall0: float = 0.0,
                 env0: float = 0.0, mark_every: int = 0, stop_at: int | None = None, limit_s: float | None = None,
                 also: tuple[Path, ...] = ()) -> None:
        super().__init__()
        self.targets, self.snapshots, self.record, self.timer = list(targets), snapshots, record, timer
        self.taken = set(taken or ())
        self.wall0, self.env0, self.mark_every = wall0, env0, mark_every
        self.stop_at, self.limit_s, self.also = stop_at, limit_s, also
        self.stopped_by: str | None = None
        self._t0: float | None = None
        self._saving_s = 0.0
        self._last = (wall0, env0)

    def session_s(self) -> float:
        """This session's training wall time so far (0 before its training started)."""
        return 0.0 if self._t0 is None else time.perf_counter() - self._t0 - self._saving_s

    def clock(self) -> tuple[float, float]:
        """(``wall_s``, ``env_s``) now."""
        return self.wall0 + self.session_s(), self.env0 + (self.timer.env_s if self.timer is not None else 0.0)

    def mark(self, at_last_step: bool = False) -> None:
        wall, env = self._last if at_last_step else self.clock()
        self.record({"kind": "mark", "steps": int(self.model.num_timesteps), "wall_s": wall, "env_s": env})

    def _on_training_start(self) -> None:
        self._t0 = time.perf_counter()

    def _snapshot(self, target: int) -> None:
        from balarm_env._paths import atomic_write

        from . import runguard
        t0 = time.perf_counter()
        steps = int(self.model.num_timesteps)
        wall, env = self.clock()
        d = self.snapshots / f"{steps}_steps"
        with runguard.critical():
            d.mkdir(parents=True, exist_ok=True)
            vn = self.model.get_vec_normalize_env()
            if vn is not None:
                atomic_write(d / "vecnormalize.pkl", lambda p: vn.save(str(p)))
            for f in self.also:
                atomic_write(d / f.name, f.read_bytes())
            atomic_write(d / "model.zip", lambda p: self.model.save(p))
            self.taken.add(target)
            self.record({"kind": "snapshot", "target": target, "steps": steps, "wall_s": wall, "env_s": env,
                         "path": d})
        self._saving_s += time.perf_counter() - t0

    def _on_step(self) -> bool:
        self._last = self.clock()
        steps = int(self.model.num_timesteps)
        for target in self.targets:
            if target not in self.taken and steps >= target:
                self._snapshot(target)
        if self.mark_every and (steps // max(1, self.model.n_envs)) % self.mark_every == 0:
            self.mark()
        if self.stop_at is not None and steps >= self.stop_at:
            self.stopped_by = "budget"
            return False
        if self.limit_s is not None and self.session_s() >= self.limit_s:
            self.stopped_by = "time limit"
            return False
        return True

    def _on_training_end(self) -> None:
        self.mark()

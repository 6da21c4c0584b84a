"""stable-baselines3 callbacks of ``balarm train`` and ``balarm tune``."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.vec_env import VecEnv

if TYPE_CHECKING:
    import gymnasium as gym
    import optuna

__all__ = ["SaveVecNormalize", "SeededEvalCallback", "AtomicCheckpointCallback", "TrialEvalCallback"]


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

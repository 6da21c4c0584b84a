"""stable-baselines3 callbacks of ``balarm train`` and ``balarm tune``."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

__all__ = ["SaveVecNormalize", "SeededEvalCallback", "TrialEvalCallback"]


class SaveVecNormalize(BaseCallback):
    """Saves the VecNormalize statistics next to a new best model, so the two always match."""

    def __init__(self, path: Path):
        super().__init__()
        self.path = path

    def _on_step(self) -> bool:
        vn = self.model.get_vec_normalize_env()
        if vn is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            vn.save(str(self.path))
        return True


class SeededEvalCallback(EvalCallback):
    """EvalCallback that reseeds its env before every evaluation, so each one scores the same tasks."""

    def __init__(self, eval_env, seed: int, **kw):
        super().__init__(eval_env, **kw)
        self._eval_seed = seed

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.eval_env.seed(self._eval_seed)
        return super()._on_step()


class TrialEvalCallback(BaseCallback):
    """Evaluates every ``every`` calls on the seeded evaluation env, reports to an Optuna trial, prunes.

    The evaluation env shares the training env's normalisation statistics at each evaluation.
    """

    def __init__(self, trial, eval_env, every: int, seed: int, n_episodes: int):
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
            self.eval_env.obs_rms = self.model.get_vec_normalize_env().obs_rms
        self.eval_env.seed(self.seed)
        mean, _ = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.n_episodes, deterministic=True)
        self.last = float(mean)
        self.n_reports += 1
        self.trial.report(self.last, self.n_reports)
        if self.trial.should_prune():
            raise optuna.TrialPruned()

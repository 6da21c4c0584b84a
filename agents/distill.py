"""``python -m agents.distill``: DAgger from the ``mpc-oracle`` teacher into a plain stable-baselines3 policy.

The student is an SB3 ``PPO`` ``MlpPolicy`` that acts from the observation only (normalised by fixed
VecNormalize statistics); the teacher is the MPC that knows the true task (``baselines.mpc.MPCOracle``):
training may use what testing may not. Round 0 rolls out the teacher and records its actions (behaviour
cloning); every later round rolls out a mixture (the teacher's action with probability ``beta``, else the
student's, ``beta`` halving each round) and labels *every visited state* with the teacher's action, so the
student learns to recover from its own mistakes (DAgger). After each round the student is fitted to all
labels so far (mean squared error of its Gaussian's mean to the teacher's action).

A run directory (outside the work tree, e.g. ``~/runs/dagger_random``) holds ``data.npz`` (every label),
``model.zip`` + ``vecnormalize.pkl`` + ``config.yml`` (loadable by ``PPO.load`` / ``VecNormalize.load``,
the harness, and ``balarm train --resume``-free fine-tuning), ``progress.json`` (one line per round:
labels, the student's fit, its held-out evaluation score) and ``command.txt``. Every file is written
atomically after each round; ``--resume`` continues after the last complete round.

    python -m agents.distill --env BalArmRandom-v0 --rounds 8 --episodes 10 --out ~/runs/dagger_random
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from ._args import nonneg_int, pos_int
from .checkpoints import _atomic_write
from .experiment import EVAL_SEED0, TRAIN_SEED0

__all__ = ["collect", "fit", "make_student", "main"]


def make_student(env, net_width: int = 128, seed: int = 0, log_std_init: float = -2.0):
    """A fresh PPO with a tanh MLP policy (what PPO fine-tuning starts from), on ``env``."""
    import torch.nn as nn
    from stable_baselines3 import PPO
    return PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0, n_steps=1024, batch_size=256,
               policy_kwargs=dict(net_arch=dict(pi=[net_width, net_width], vf=[net_width, net_width]),
                                  activation_fn=nn.Tanh, log_std_init=log_std_init, ortho_init=False))


def _normalizer(env_id: str, obs: np.ndarray, clip_obs: float = 10.0):
    """VecNormalize with statistics fixed from ``obs`` (observations only; rewards are not normalised)."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    vn = VecNormalize(DummyVecEnv([lambda: gym.make(env_id)]), norm_obs=True, norm_reward=False,
                      clip_obs=clip_obs)
    vn.obs_rms.mean = obs.mean(axis=0).astype(np.float64)
    vn.obs_rms.var = obs.var(axis=0).astype(np.float64) + 1e-8
    vn.obs_rms.count = float(len(obs))
    vn.training = False
    return vn


def collect(env_id: str, seeds, beta: float, rng: np.random.Generator, student=None, normalize=None,
            teacher_kwargs: dict | None = None, max_steps: int | None = None, log=print,
            teacher: str = "mpc-oracle"):
    """Roll out one episode per seed and label every visited state with the teacher's action.

    The executed action is the teacher's with probability ``beta`` (each step), else the student's
    (deterministic, on normalised observations). Returns (observations, teacher actions, per-episode
    returns of the executed mixture).
    """
    import gymnasium as gym

    import balarm_env  # noqa: F401
    from baselines import make_controller
    env = gym.make(env_id)
    obs_l, act_l, rets = [], [], []
    for seed in seeds:
        expert = make_controller(teacher, env_id, **(teacher_kwargs or {}))
        if callable(getattr(expert, "bind", None)):
            expert.bind(env)
        obs, _ = env.reset(seed=int(seed))
        state, start, ret, n = None, True, 0.0, 0
        while True:
            a_t, state = expert.predict(obs, state=state, episode_start=np.array([start]))
            start = False
            obs_l.append(obs)
            act_l.append(np.asarray(a_t, np.float32))
            a = a_t
            if student is not None and rng.random() >= beta:
                a, _ = student.predict(normalize.normalize_obs(obs[None]), deterministic=True)
                a = a[0]
            obs, r, te, tr, _ = env.step(a)
            ret += r
            n += 1
            if te or tr or (max_steps is not None and n >= max_steps):
                break
        rets.append(ret)
        log(f"  seed {seed}: {n} steps, return {ret:.1f}" + (" (terminated)" if te else ""))
    env.close()
    return np.array(obs_l, np.float32), np.array(act_l, np.float32), rets


def fit(model, normalize, obs: np.ndarray, acts: np.ndarray, epochs: int = 30, batch: int = 256,
        lr: float = 1e-3, seed: int = 0) -> float:
    """Fit the policy's action mean to the teacher's actions (MSE, Adam); returns the final mean loss."""
    import torch as th
    policy = model.policy
    x = th.as_tensor(normalize.normalize_obs(obs), dtype=th.float32)
    y = th.as_tensor(acts, dtype=th.float32)
    params = (list(policy.mlp_extractor.policy_net.parameters()) + list(policy.action_net.parameters())
              + list(policy.features_extractor.parameters()))
    opt = th.optim.Adam(params, lr=lr)
    gen = th.Generator().manual_seed(seed)
    loss_mean = float("nan")
    policy.set_training_mode(True)
    for _ in range(epochs):
        perm = th.randperm(len(x), generator=gen)
        total = 0.0
        for k in range(0, len(x), batch):
            idx = perm[k:k + batch]
            features = policy.extract_features(x[idx])
            latent_pi = policy.mlp_extractor.forward_actor(features)
            mean = policy.action_net(latent_pi)
            loss = th.mean((mean - y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        loss_mean = total / len(x)
    policy.set_training_mode(False)
    return loss_mean


def _save(run: Path, model, normalize, obs, acts, config: dict) -> None:
    """Data, model, statistics and config, each written atomically (the model last but one, config last)."""
    def npz(p):
        with open(p, "wb") as fh:
            np.savez(fh, obs=obs, acts=acts)
    _atomic_write(run / "data.npz", npz)
    _atomic_write(run / "vecnormalize.pkl", lambda p: normalize.save(str(p)))

    def save_model(p):
        with open(p, "wb") as fh:
            model.save(fh)
    _atomic_write(run / "model.zip", save_model)
    _atomic_write(run / "config.yml", lambda p: Path(p).write_text(yaml.safe_dump(config, sort_keys=False)))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m agents.distill", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="BalArmRandom-v0")
    ap.add_argument("--out", required=True, help="run directory (keep it outside the work tree)")
    ap.add_argument("--rounds", type=pos_int, default=8, help="DAgger rounds after the behaviour-cloning round 0")
    ap.add_argument("--episodes", type=pos_int, default=10, help="teacher-labelled episodes per round")
    ap.add_argument("--bc-episodes", type=pos_int, default=20, help="teacher episodes of round 0")
    ap.add_argument("--beta0", type=float, default=0.5, help="teacher share of the actions in round 1 (halves each round)")
    ap.add_argument("--max-steps", type=pos_int, default=None, help="cut episodes (smoke tests)")
    ap.add_argument("--epochs", type=pos_int, default=30)
    ap.add_argument("--net-width", type=pos_int, default=128)
    ap.add_argument("--eval-episodes", type=nonneg_int, default=5, help="held-out evaluation episodes per round")
    ap.add_argument("--teacher", default="mpc-oracle", choices=("mpc-oracle", "mpc"),
                    help="the expert: the MPC that knows the task (default) or the sensor-only one")
    ap.add_argument("--teacher-kwargs", default="{}", help="JSON object of the teacher's options (e.g. horizon)")
    ap.add_argument("--seed", type=nonneg_int, default=0)
    ap.add_argument("--threads", type=pos_int, default=1)
    ap.add_argument("--resume", action="store_true", help="continue the run in --out after its last round")
    return ap


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    import gymnasium as gym
    import torch
    torch.set_num_threads(args.threads)
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import balarm_env  # noqa: F401
    from balarm_env.evaluation import evaluate

    from .policy import load_policy
    teacher_kwargs = json.loads(args.teacher_kwargs)
    run = Path(args.out).expanduser()
    run.mkdir(parents=True, exist_ok=True)
    with (run / "command.txt").open("a") as fh:
        fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')}  python -m agents.distill {shlex.join(argv)}\n")
    rng = np.random.default_rng(args.seed)
    env = gym.make(args.env)
    seed0 = TRAIN_SEED0 + 1000 * args.seed
    progress = run / "progress.json"
    if args.resume and (run / "config.yml").exists():
        cfg = yaml.safe_load((run / "config.yml").read_text())
        d = np.load(run / "data.npz")
        obs, acts = d["obs"], d["acts"]
        normalize = VecNormalize.load(str(run / "vecnormalize.pkl"), DummyVecEnv([lambda: gym.make(args.env)]))
        normalize.training = False
        model = PPO.load(run / "model.zip", env=env, device="cpu")
        first = int(cfg["distill"]["rounds_done"])
        rng = np.random.default_rng([args.seed, first])
        print(f"resuming {run} after round {first - 1} ({len(obs)} labels)")
    else:
        first = 0
        obs = acts = normalize = None
        model = None
    wall0 = time.perf_counter()
    for k in range(first, args.rounds + 1):
        t0 = time.perf_counter()
        n_ep = args.bc_episodes if k == 0 else args.episodes
        beta = 1.0 if k == 0 else args.beta0 * 0.5 ** (k - 1)
        seeds = seed0 + 100 * k + np.arange(n_ep)
        print(f"round {k}: {n_ep} episodes, teacher share beta = {beta:.3g}", flush=True)
        o, a, rets = collect(args.env, seeds, beta, rng, model, normalize, teacher_kwargs, args.max_steps,
                             teacher=args.teacher)
        obs = o if obs is None else np.concatenate([obs, o])
        acts = a if acts is None else np.concatenate([acts, a])
        if k == 0:
            normalize = _normalizer(args.env, obs)
            model = make_student(env, args.net_width, args.seed)
        loss = fit(model, normalize, obs, acts, epochs=args.epochs, seed=args.seed + k)
        config = {"algo": "ppo", "env_id": args.env, "env_kwargs": {}, "seed": args.seed, "normalize": True,
                  "residual": None, "distill": {"teacher": args.teacher, "teacher_kwargs": teacher_kwargs,
                                                "rounds_done": k + 1, "labels": int(len(obs)),
                                                "train_seed0": seed0, "net_width": args.net_width}}
        _save(run, model, normalize, obs, acts, config)
        score = None
        if args.eval_episodes:
            res = evaluate(load_policy(run), args.env, args.eval_episodes, EVAL_SEED0)
            score = {m: res["aggregate"][m]["mean"] for m in ("return", "rms_pitch", "max_abs_bounce", "failures")}
        line = {"round": k, "beta": beta, "labels": int(len(obs)), "fit_mse": loss,
                "rollout_return_mean": float(np.mean(rets)), "eval": score, "round_s": round(time.perf_counter() - t0, 1),
                "wall_s": round(time.perf_counter() - wall0, 1)}
        with progress.open("a") as fh:
            fh.write(json.dumps(line) + "\n")
        print(json.dumps(line), flush=True)
    env.close()
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    raise SystemExit(main())

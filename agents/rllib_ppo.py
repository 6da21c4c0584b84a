"""Train PPO in Ray RLlib on several env runners against a BalArm env, and save a checkpoint.

    python -m agents.rllib_ppo --env BalArm-v0 --env-runners 2 --iterations 20 --out runs/rllib_ppo
    balarm evaluate --policy runs/rllib_ppo --env BalArm-v0 --episodes 5

``balarm evaluate`` scores the checkpoint through :class:`agents.policy.RLlibPolicy` (the RLModule's
deterministic action), with the same harness and metrics as every other policy.

By default Ray runs as a private instance on this machine, listening on 127.0.0.1 only, with no dashboard
(``balarm_env.integrations.ray.init_ray``). ``--ray-address HOST:PORT`` (or ``auto``) joins an existing
cluster instead, which should sit on a private network (docs/security.md, "Where Ray listens").
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ray.rllib.algorithms.ppo import PPOConfig


def build_config(env_id: str, env_runners: int, seed: int, batch: int) -> PPOConfig:
    from ray.rllib.algorithms.ppo import PPOConfig
    return (PPOConfig()
            .environment(env_id, env_config={"seed": seed})
            .env_runners(num_env_runners=env_runners, num_envs_per_env_runner=1,
                         rollout_fragment_length="auto", sample_timeout_s=600)
            .training(train_batch_size_per_learner=batch, minibatch_size=min(128, batch), num_epochs=2,
                      lr=3e-4, gamma=0.99)
            .debugging(seed=seed))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m agents.rllib_ppo", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="BalArm-v1")
    ap.add_argument("--env-runners", type=int, default=2)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--batch", type=int, default=2000, help="train batch size per iteration")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/rllib_ppo")
    ap.add_argument("--ray-address", default="local", metavar="local|auto|HOST:PORT",
                    help="local (default): a private Ray instance on 127.0.0.1 only, no dashboard; auto or "
                         "HOST:PORT: join that existing cluster (on a private network)")
    a = ap.parse_args(argv)
    import ray

    from balarm_env.integrations.ray import init_ray, register_envs
    init_ray(a.ray_address, num_cpus=max(2, a.env_runners + 1), log_to_driver=False)
    try:
        register_envs()
        algo = build_config(a.env, a.env_runners, a.seed, a.batch).build_algo()
        for i in range(a.iterations):
            res = algo.train()
            ret = res.get("env_runners", {}).get("episode_return_mean")
            print(f"iteration {i + 1}: episode_return_mean {ret}")
        group = algo.env_runner_group
        assert group is not None, "build_algo() made no env runners"
        # (ray declares EnvRunner.env as None; a SingleAgentEnvRunner's is its gymnasium vector env)
        seeds = group.foreach_env_runner(
            lambda r: [e.get_wrapper_attr("context_seed") for e in r.env.unwrapped.envs],  # type: ignore[attr-defined]
            local_env_runner=False)
        out = Path(a.out).resolve()
        algo.save_to_path(str(out))
        (out / "balarm.json").write_text(json.dumps({"framework": "rllib", "algo": "ppo", "env_id": a.env,
                                                     "env_runner_seeds": seeds}, indent=2))
        print(f"env runner seeds: {seeds}; saved {out}")
        algo.stop()
    finally:
        ray.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

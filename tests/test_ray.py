"""Ray RLlib integration: per-worker seeding from RLlib's EnvContext, and a tiny RLlib run on 2 env runners."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from balarm_env.integrations.ray import env_seed, make_env

ROOT = Path(__file__).resolve().parents[1]

try:
    from ray.rllib.env.env_context import EnvContext
    HAVE_RAY = True
except ImportError:  # the integration is still tested against a stand-in with EnvContext's interface
    HAVE_RAY = False

    class EnvContext(dict):
        def __init__(self, env_config, worker_index, vector_index=0, remote=False, num_workers=None,
                     recreated_worker=False):
            super().__init__(env_config)
            self.worker_index, self.vector_index, self.num_workers = worker_index, vector_index, num_workers


def test_env_context_seeds_each_worker_and_passes_kwargs():
    envs = [make_env("BalArmRandom-v0", EnvContext({"seed": 5, "pitch_limit": 0.04}, worker_index=w,
                                                   vector_index=v)) for w, v in ((1, 0), (1, 1), (2, 0))]
    obs = [e.reset()[0] for e in envs]
    assert [e.get_wrapper_attr("seeds_used")[0] for e in envs] == [env_seed(5, 1, 0), env_seed(5, 1, 1),
                                                                    env_seed(5, 2, 0)]
    assert len({o.tobytes() for o in obs}) == 3                    # different tasks per worker and vector
    assert all(e.unwrapped.config.pitch_limit == 0.04 for e in envs)
    ref = gym.make("BalArmRandom-v0", pitch_limit=0.04).reset(seed=env_seed(5, 1, 0))[0]
    assert np.array_equal(obs[0], ref)                              # the same draw as a plain seeded env
    # a seed given by RLlib wins
    e = make_env("BalArm-v0", EnvContext({}, worker_index=3))
    e.reset(seed=42)
    assert e.get_wrapper_attr("seeds_used") == [42]


def test_unknown_env_id():
    with pytest.raises(ValueError, match="unknown BalArm env"):
        make_env("CartPole-v1", EnvContext({}, worker_index=0))


@pytest.mark.skipif(not HAVE_RAY, reason="ray[rllib] is not installed")
def test_rllib_ppo_on_two_env_runners(tmp_path):
    out = tmp_path / "ckpt"
    r = subprocess.run([sys.executable, "-m", "agents.rllib_ppo", "--env", "BalArm-v0", "--env-runners", "2",
                        "--iterations", "1", "--batch", "128", "--out", str(out)], capture_output=True, text=True,
                       timeout=900, cwd=ROOT)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    meta = json.loads((out / "balarm.json").read_text())
    seeds = [s for runner in meta["env_runner_seeds"] for s in runner]
    assert len(seeds) == 2 and len(set(seeds)) == 2                 # per-worker seeds differ
    from agents.policy import resolve_policy
    from balarm_env.evaluation import evaluate
    res = evaluate(resolve_policy(str(out), "BalArm-v0"), "BalArm-v0", 1, 0)                      # scored by the common harness
    assert res["per_episode"][0]["rms_pitch"] > 0

"""agents/imitation/ensemble.py: fresh students of a distill run merged with its DAgger student into one plain PPO
model."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
import yaml

from conftest import TINY

pytestmark = pytest.mark.slow     # every test here runs balarm distill (the module fixture) first


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from agents.imitation.distill import main
    run = tmp_path_factory.mktemp("ens") / "dagger"
    args = [a if a != "0" else "1" for a in TINY] + ["--rounds", "1", "--out", str(run), "--best-by", "rms_pitch"]
    t0 = time.perf_counter()
    assert main(args) == 0
    _ELAPSED["distill"] = time.perf_counter() - t0      # measured here, to check the run's own timing.json
    return run


_ELAPSED: dict = {}


def _means(model, x):
    import torch as th
    with th.no_grad():
        return model.policy.get_distribution(th.as_tensor(x)).distribution.mean.numpy()


def test_the_merged_model_averages_its_members_and_ships(run, tmp_path, monkeypatch):
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import agents.ship
    from agents.experiment import EVAL_SEED0
    from agents.imitation.ensemble import main
    from agents.policy import load_policy
    from balarm_env.evaluation import evaluate
    out = run / "ensemble"
    t0 = time.perf_counter()
    assert main([str(run), "--fits", "2", "--epochs", "3", "--eval-episodes", "1", "--workers", "2"]) == 0
    elapsed = time.perf_counter() - t0
    paths = (run / "best" / "best_model.zip", out / "fit_1.zip", out / "fit_2.zip")
    members = [PPO.load(p, device="cpu") for p in paths]
    merged = PPO.load(out / "model.zip", device="cpu")
    assert merged.policy_kwargs["net_arch"]["pi"] == [3 * 128, 3 * 128]           # TINY's students are 128 wide
    env = gym.make("BalArmRandom-v0", observe_action=True)
    vn = VecNormalize.load(str(out / "vecnormalize.pkl"), DummyVecEnv([lambda: env]))
    obs = np.load(run / "data.npz")["obs"]
    x = vn.normalize_obs(obs).astype(np.float32)
    each = [_means(m, x) for m in members]
    assert not np.allclose(each[1], each[2], atol=1e-3)                          # the fresh fits differ
    np.testing.assert_allclose(_means(merged, x), np.mean(each, axis=0), atol=1e-5)
    # the harness's numpy actor of the merged model: the members' average, clipped to the action space
    pol = load_policy(out)
    got = np.array([pol.predict(o)[0] for o in obs[:20]])
    np.testing.assert_allclose(got, np.clip(np.mean(each, axis=0)[:20], -1, 1), atol=1e-5)
    summary = json.loads((out / "ensemble.json").read_text())
    res = evaluate(pol, "BalArmRandom-v0", 1, EVAL_SEED0)["aggregate"]
    assert summary["eval"]["rms_pitch"] == res["rms_pitch"]["mean"] and len(summary["members"]) == 3
    timing = json.loads((out / "timing.json").read_text())
    assert timing["wall_s"] == pytest.approx(timing["distill_wall_s"] + timing["ensemble_wall_s"], abs=0.2)
    # each part is bounded by the wall clock measured around its call here (not by the code's own sum; the
    # parts leave out start-up, so only the upper bound is sharp)
    assert 0 < timing["ensemble_wall_s"] <= elapsed + 0.05, (timing, elapsed)
    assert 0 < timing["distill_wall_s"] <= _ELAPSED["distill"] + 0.05, (timing, _ELAPSED)
    # shipped with agents.ship --final: the model, its statistics, and every command that made it
    monkeypatch.setattr(agents.ship, "TRAINED", tmp_path / "trained")
    dest = agents.ship.ship(out, "dagger_ensemble", final=True)
    cmds = (dest / "command.txt").read_text()
    assert "balarm distill" in cmds and "balarm ensemble" in cmds and (dest / "learning_curve.png").exists()
    cfg = yaml.safe_load((dest / "config.yml").read_text())
    assert cfg["ensemble"]["members"] == 3 and cfg["ensemble"]["fit_seeds"] == [1, 2]
    assert load_policy(dest).predict(obs[0])[0].tolist() == got[0].tolist()


def test_a_rerun_reuses_the_members_fitted_alike_and_refuses_others(run, tmp_path, capsys):
    from agents.imitation.ensemble import main
    out = tmp_path / "e"
    base = [str(run), "--fits", "1", "--epochs", "2", "--eval-episodes", "0", "--out", str(out)]
    assert main(base) == 0
    blob = (out / "fit_1.zip").read_bytes()
    assert main([*base[:2], "2", *base[3:]]) == 2                                 # an existing output: refused
    assert "--resume" in capsys.readouterr().err
    assert main([*base[:2], "2", *base[3:], "--resume"]) == 0                  # one more member: fit 1 reused
    assert (out / "fit_1.zip").read_bytes() == blob and (out / "fit_2.zip").exists()
    assert [json.loads(x)["seed"] for x in (out / "fits.json").read_text().splitlines()] == [1, 2]
    assert main([*base[:4], "3", *base[5:], "--resume"]) == 2
    assert "fitted with" in capsys.readouterr().err
    assert (out / "fit_1.zip").read_bytes() == blob                              # nothing overwritten
    inv = [json.loads(x) for x in (out / "invocations.json").read_text().splitlines()]
    assert [i["fitted"] for i in inv] == [[1], [2], []] and [i["complete"] for i in inv] == [True, True, False]


def test_bad_input_is_refused_with_the_fix(run, tmp_path, capsys):
    import gymnasium as gym

    from agents.imitation.ensemble import main, merge
    from agents.imitation.student import make_student
    assert main([str(tmp_path)]) == 2
    assert "not a finished balarm distill run" in capsys.readouterr().err
    assert main([str(run), "--fits", "0", "--no-student", "--out", str(tmp_path / "x")]) == 2
    assert "no members" in capsys.readouterr().err
    env = gym.make("BalArmRandom-v0", observe_action=True)
    with pytest.raises(ValueError, match="same run"):
        merge([make_student(env, 8), make_student(env, 16)], env)
    with pytest.raises(ValueError, match="at least one"):
        merge([], env)

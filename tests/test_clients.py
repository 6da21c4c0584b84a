"""Clients nobody here wrote: Gymnasium's generic env tests (written here), plain stable-baselines3 on the
shipped agents, the CleanRL / torchrl / RLlib / SB3 snippets of docs/clients.md, the CLI's one-line errors and the
package-name checks (issue 14)."""
from __future__ import annotations

import copy
import os
import pickle
import re
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec
from gymnasium.utils.env_checker import check_env, data_equivalence
from gymnasium.utils.env_match import check_environments_match

import balarm_env
from conftest import HAVE_RAY, HAVE_TORCHRL, ROOT

IDS = balarm_env.V1_IDS
# Regression pin: the shipped BalArm-v0/dagger_mpc agent's return on the paper's scenario (seed 0), as the
# code computed it when the agent was shipped and docs/benchmark.md's benchmark row quotes it. The claims behind it
# have independent checks: plain SB3 scores what the harness scores (the docs' snippets, below), and the
# reward's formula is checked from the state (tests/test_env_claims.py).
PIN_DAGGER_MPC_RETURN = -65.940


CLIENTS_PAGE = ROOT / "docs" / "clients.md"   # the snippets live on the docs page "Using BalArm from ..."


def snippet(name: str) -> str:
    """The python block after ``<!-- snippet: name -->`` on docs/clients.md, read from the page itself."""
    m = re.search(rf"<!-- snippet: {re.escape(name)} -->\n```python\n(.*?)```", CLIENTS_PAGE.read_text(), re.S)
    assert m, f"docs/clients.md has no snippet {name!r}"
    return m.group(1)


# ---------------- Gymnasium's generic env tests, on every id ----------------

@pytest.mark.parametrize("env_id", IDS)
def test_determinism_rollout(env_id):
    """Two envs, the same seed, random actions: identical observations, rewards, flags and infos."""
    a, b = gym.make(env_id), gym.make(env_id)
    check_environments_match(a, b, num_steps=300, seed=7, info_comparison="equivalence")


@pytest.mark.parametrize("env_id", IDS)
def test_pickle_and_deepcopy_continue_the_episode(env_id):
    env = gym.make(env_id)
    env.action_space.seed(1)
    env.reset(seed=1)
    for _ in range(10):
        env.step(0.1 * env.action_space.sample())
    clones = [pickle.loads(pickle.dumps(env)), copy.deepcopy(env)]
    for _ in range(30):
        a = 0.1 * env.action_space.sample()
        ref = env.step(a)
        for c in clones:
            assert data_equivalence(c.step(a), ref, exact=True)
        if ref[2] or ref[3]:
            break


@pytest.mark.parametrize("env_id", IDS)
def test_render_modes(env_id, monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = gym.make(env_id)
    meta = env.metadata
    assert set(meta["render_modes"]) == {"human", "rgb_array"} and meta["render_fps"] > 0
    for mode in meta["render_modes"]:
        e = gym.make(env_id, render_mode=mode)
        assert e.render_mode == mode
        e.reset(seed=0)
        e.step(np.zeros(e.action_space.shape, np.float32))
        frame = e.render()
        if mode == "rgb_array":
            assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.ndim == 3
        else:
            assert frame is None
        e.close()
    with pytest.raises(ValueError, match="render_mode"), warnings.catch_warnings():
        warnings.simplefilter("ignore")   # gym.make warns first, then the env refuses
        gym.make(env_id, render_mode="ansi")


@pytest.mark.parametrize("env_id", IDS)
def test_checker_with_rendering_and_the_passive_checker(env_id):
    """Gymnasium's check_env (rendering included) and its passive checker over a rollout: no warning."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make(env_id, render_mode="rgb_array").unwrapped)
        env = gym.make(env_id)   # wrapped in PassiveEnvChecker, OrderEnforcing, TimeLimit
        env.action_space.seed(0)
        env.reset(seed=0)
        for _ in range(200):
            _, _, te, tr, _ = env.step(env.action_space.sample())
            if te or tr:
                env.reset()


@pytest.mark.parametrize("env_id", IDS)
def test_spec_round_trip(env_id):
    env = gym.make(env_id, pitch_weight=2.0)
    spec = env.spec
    assert spec.id == env_id and spec.max_episode_steps == 1000 and spec.kwargs["pitch_weight"] == 2.0
    again = EnvSpec.from_json(spec.to_json())
    assert again == spec
    remade = gym.make(again)
    assert remade.unwrapped.config == env.unwrapped.config
    check_environments_match(env, remade, num_steps=50, seed=0)
    assert gym.spec(env_id).vector_entry_point.startswith("balarm_env.envs.vector:")


def test_module_prefixed_id_imports_the_package():
    """`gym.make("balarm_env:BalArm-v0")` works in a fresh interpreter (no `import balarm_env`)."""
    code = "import gymnasium as gym; e = gym.make('balarm_env:BalArm-v0'); print(e.reset(seed=0)[0].shape)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0 and "(24,)" in r.stdout, r.stderr[-2000:]


# ---------------- the shipped agents in plain stable-baselines3 ----------------

SHIPPED = [("dagger_mpc", "BalArm-v0", 0), ("dagger_ensemble", "BalArmRandom-v0", 3),
           ("dagger_rough", "BalArmRough-v0", 0)]


@pytest.mark.parametrize("name, env_id, seed", SHIPPED)
def test_shipped_agent_in_plain_sb3_scores_what_the_harness_scores(name, env_id, seed, monkeypatch, capsys):
    """docs/clients.md's recipe, as written (the random-task agent: its directory, env and a seed swapped in):
    one episode, the return within 0.1 % of the harness's (which acts through MlpActor, in numpy)."""
    from stable_baselines3.common.policies import ActorCriticPolicy

    from agents.policy import resolve_policy
    from balarm_env.evaluation import evaluate
    d = f"agents/trained/{env_id}/{name}"
    code = snippet("sb3-load")
    assert "PPO.load" in code and "VecNormalize.load" in code and "evaluate_policy" in code
    assert "observe_action=True" in code
    code = code.replace('shipped_agent("BalArm-v0/dagger_mpc")', f'shipped_agent("{env_id}/{name}")')
    code = code.replace("print(evaluate_policy(", f"env.seed({seed})\nresult = (evaluate_policy(")
    monkeypatch.chdir(ROOT)
    ns: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        exec(compile(code, "docs/clients.md:sb3-load", "exec"), ns)
    plain = ns["result"][0]
    assert type(ns["model"].policy) is ActorCriticPolicy     # a plain MlpPolicy: nothing of BalArm's inside
    pol = resolve_policy(d, env_id)
    from agents import shipped_agent
    seen = {k: v for k, v in shipped_agent(f"{env_id}/{name}").env_kwargs.items() if k.startswith("observe_")}
    assert pol.actor is not None and pol.observation_kwargs == seen and seen["observe_action"] is True
    harness = evaluate(pol, env_id, 1, seed)["per_episode"][0]["return"]
    assert abs(plain - harness) <= 1e-3 * abs(harness), (plain, harness)
    if env_id == "BalArm-v0":
        assert abs(harness - PIN_DAGGER_MPC_RETURN) < 5e-3   # regression pin (docs/benchmark.md's benchmark row)
        from agents.benchmark import _num  # (the page's own number format: benchmark_page.md)
        page = (ROOT / "docs" / "benchmark.md").read_text()
        assert f"| dagger_mpc (shipped) | {_num(PIN_DAGGER_MPC_RETURN)} |" in page


@pytest.mark.slow
def test_plain_sb3_seeded_per_episode_plays_the_harness_episodes(monkeypatch):
    """docs/clients.md's per-episode seeding (sb3-seeds, after sb3-load) on the random-task agent, seeds 3-7:
    each episode is the harness's acting through model.predict (to Monitor's rounding), and the mean is
    within 0.1 % of the harness's (through MlpActor: seed 6 alone differs by 0.43 %, float32 rounding)."""
    from agents.policy import resolve_policy
    from balarm_env.evaluation import evaluate
    code = snippet("sb3-load").replace('"BalArm-v0/dagger_mpc"', '"BalArmRandom-v0/dagger_ensemble"')
    code = code.replace("print(evaluate_policy(", "(evaluate_policy(") + snippet("sb3-seeds").replace("print(", "(")
    monkeypatch.chdir(ROOT)
    ns: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        exec(compile(code, "docs/clients.md:sb3-seeds", "exec"), ns)
    plain = ns["returns"]
    pol = resolve_policy("BalArmRandom-v0/dagger_ensemble", "BalArmRandom-v0")
    harness = [e["return"] for e in evaluate(pol, "BalArmRandom-v0", 5, 3)["per_episode"]]
    assert abs(np.mean(plain) - np.mean(harness)) <= 1e-3 * abs(np.mean(harness)), (plain, harness)
    pol.actor = None   # act through model.predict, as SB3 does
    same = [e["return"] for e in evaluate(pol, "BalArmRandom-v0", 5, 3)["per_episode"]]
    assert np.allclose(plain, same, rtol=0, atol=1e-5), (plain, same)


def test_a_bare_sb3_zip_is_evaluated_with_its_observation(tmp_path):
    """A shipped model.zip copied with its statistics (no config.yml): the harness reads the 26-entry
    observation off the model and makes the env with observe_action=True."""
    import shutil

    from agents.policy import load_policy
    from balarm_env.evaluation import evaluate
    src = ROOT / "agents/trained/BalArm-v0/dagger_mpc"
    shutil.copy(src / "model.zip", tmp_path / "agent.zip")
    shutil.copy(src / "vecnormalize.pkl", tmp_path / "vecnormalize.pkl")
    pol = load_policy(tmp_path / "agent.zip")
    assert not pol.embedded and pol.name.startswith("ppo:") and pol.observation_kwargs == {"observe_action": True}
    res = evaluate(pol, "BalArm-v0", 1, 0)
    assert abs(res["per_episode"][0]["return"] - PIN_DAGGER_MPC_RETURN) < 5e-3      # regression pin


# ---------------- the snippets of docs/clients.md ----------------

def test_readme_sb3_training_snippet():
    ns: dict = {}
    exec(compile(snippet("sb3-train"), "docs/clients.md:sb3-train", "exec"), ns)
    assert ns["model"].num_timesteps >= 2048


def test_readme_cleanrl_snippet(capsys):
    ns: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)   # Gymnasium's wrappers say nothing
        exec(compile(snippet("cleanrl"), "docs/clients.md:cleanrl", "exec"), ns)
    out = capsys.readouterr().out
    assert len(re.findall(r"episodic_return=-?\d", out)) >= 2, out[-2000:]


def _run_snippet(tmp_path, name: str, timeout: int):
    """Run docs/clients.md's ``name`` snippet as a script in a fresh process; it must exit 0."""
    script = tmp_path / f"{name}_snippet.py"
    script.write_text(snippet(name))
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=timeout,
                       cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    return r


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_TORCHRL, reason="torchrl is not installed")
def test_readme_torchrl_snippet_batched_check_env_specs(tmp_path):
    r = _run_snippet(tmp_path, "torchrl", timeout=600)
    assert "torch.Size([2, 100])" in r.stdout, r.stdout[-2000:]


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_RAY, reason="ray[rllib] is not installed")
def test_readme_rllib_snippet(tmp_path):
    _run_snippet(tmp_path, "rllib", timeout=900)


# ---------------- one-line errors (exit status 2) ----------------

@pytest.mark.parametrize("args", [
    ["evaluate", "--policy", "passive", "--env", "CartPole-v1"],
    ["evaluate", "--policy", "passive", "--env", "Pendulum-v1", "--episodes", "1"],
    ["evaluate", "--policy", "passive", "--episodes", "1", "--env-kwargs", '{"pitch_wieght": 2}'],
    ["video", "--policy", "passive", "--out", "ep.webm"],
    ["video", "--policy", "passive", "--env", "Pendulum-v1", "--out", "ep.gif"],
])
def test_cli_errors_are_one_line_with_exit_status_2(args, capsys, tmp_path, monkeypatch):
    from agents.cli import main
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"balarm {args[0]}: error: "), err
    if "--env-kwargs" in args:
        assert "valid keywords" in err and "pitch_weight" in err
    assert not list(tmp_path.iterdir())   # nothing written


def test_nan_action_is_reported_as_sent_by_a_single_env():
    env = gym.make("BalArm-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError) as e:
        env.step(np.array([np.nan, 0.0], np.float32))
    assert "[nan, 0.0]" in str(e.value) and "env(s)" not in str(e.value)


# ---------------- package names ----------------

def _run_with_first_on_path(tmp_path, package, code):
    fake = tmp_path / "other" / package
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("NAME = 'another project'\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path / "other"), str(ROOT)])}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          cwd=tmp_path, env=env)


@pytest.mark.parametrize("package", ["baselines", "agents"])
def test_a_foreign_package_of_the_same_name_is_named_in_one_line(tmp_path, package):
    r = _run_with_first_on_path(tmp_path, package,
                                "import balarm_cli; raise SystemExit(balarm_cli.main(['evaluate', '--help']))")
    err = r.stderr.strip()
    assert r.returncode == 2 and len(err.splitlines()) == 1, (r.stdout, err)
    assert str(tmp_path / "other" / package) in err and "virtual environment" in err


def test_importing_agents_with_a_foreign_baselines_raises_a_package_clash(tmp_path):
    r = _run_with_first_on_path(tmp_path, "baselines", "import agents")
    assert r.returncode != 0 and "PackageClash" in r.stderr and "OpenAI Baselines" in r.stderr


def test_baselines_warns_when_its_folder_holds_openai_baselines_files(tmp_path):
    import shutil
    pkg = tmp_path / "baselines"
    shutil.copytree(ROOT / "baselines", pkg, ignore=shutil.ignore_patterns("__pycache__"))
    (pkg / "common").mkdir()
    (pkg / "run.py").write_text("")
    code = "import warnings; warnings.simplefilter('always'); import baselines"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path,
                       env={**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])})
    assert r.returncode == 0 and "OpenAI Baselines" in r.stderr, r.stderr[-2000:]


def test_mlp_actor_acts_as_model_predict_without_torch():
    """The harness's numpy forward pass of a plain PPO MLP policy gives model.predict's actions."""
    import torch as th
    import torch.nn as nn
    from stable_baselines3 import PPO, SAC

    from agents.policy import MlpActor, SB3Policy
    env = gym.make("BalArmRandom-v0", observe_action=True)
    X = (np.random.default_rng(0).normal(size=(300, 26)) * 3).astype(np.float32)
    for act in (nn.Tanh, nn.ReLU):
        m = PPO("MlpPolicy", env, seed=0, device="cpu", policy_kwargs=dict(activation_fn=act, net_arch=[32, 16]))
        with th.no_grad():
            m.policy.action_net.weight.mul_(300.0)   # actions on both sides of the clip at ±1
        actor = MlpActor.of(m)
        assert actor is not None
        ref = m.predict(X, deterministic=True)[0]
        assert 0.05 < np.mean(np.abs(ref) == 1.0) < 0.95
        np.testing.assert_allclose(actor(X), ref, atol=2e-6)
        pol = SB3Policy(m)
        np.testing.assert_allclose(pol.predict(X[0])[0], ref[0], atol=2e-6)
        assert pol.observation_kwargs == {"observe_action": True}
    assert MlpActor.of(SAC("MlpPolicy", env, device="cpu")) is None     # others go through model.predict

"""Training: smoke runs of every algorithm, resume, reproducibility, loading errors, the rl-zoo3 entry point."""
from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
import yaml

from conftest import ROOT, Child

TRAIN = [sys.executable, "-m", "agents.train"]


class _Ran(NamedTuple):
    returncode: int
    stdout: str
    stderr: str


def _train(tmp: Path, *args, timeout=600):
    """``balarm train`` in this process (``agents.train.main``, the command's own code: no fresh interpreter's
    imports of torch and SB3 to pay for each run); its output captured. The tests that need a process of its
    own (a signal, a kill, a fresh interpreter's determinism) start one with ``_child`` or ``_train_child``."""
    from agents.train import main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([*args, "--no-progress"])
    r = _Ran(code, out.getvalue(), err.getvalue())
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    return r


def _train_child(*args, timeout=600) -> subprocess.CompletedProcess:
    r = subprocess.run([*TRAIN, *args, "--no-progress"], capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    return r


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo", "sac", "td3", "tqc"])
def test_smoke_train_each_algorithm(tmp_path, algo):
    run = tmp_path / algo
    n_envs = ["--n-envs", "2"] if algo == "ppo" else []
    _train(tmp_path, "--algo", algo, "--env", "BalArm-v0", "--timesteps", "256", "--out", str(run),
           "--eval-freq", "128", "--eval-episodes", "1", "--checkpoint-freq", "128", *n_envs)
    for f in ("model.zip", "config.yml", "command.txt", "monitor.csv", "vecnormalize.pkl", "best/best_model.zip",
              "best/evaluations.npz", "learning_curve.png"):
        assert (run / f).exists(), f
    assert any((run / "tb").rglob("events.out.tfevents*"))
    ck = sorted((run / "checkpoints").glob("ckpt_*_steps.zip"))
    assert ck
    if algo != "ppo":
        assert sorted((run / "checkpoints").glob("ckpt_replay_buffer_*_steps.pkl"))
    cfg = yaml.safe_load((run / "config.yml").read_text())
    assert cfg["algo"] == algo and cfg["env_id"] == "BalArm-v0" and cfg["n_timesteps"] == 256


@pytest.mark.slow
def test_resume_continues_timesteps_and_curve(tmp_path):
    run = tmp_path / "sac"
    common = ["--algo", "sac", "--env", "BalArm-v0", "--eval-freq", "100000", "--checkpoint-freq", "200"]
    _train(tmp_path, *common, "--timesteps", "400", "--out", str(run))
    _train(tmp_path, "--resume", str(run), "--timesteps", "800")
    from stable_baselines3 import SAC
    model = SAC.load(run / "model.zip", device="cpu")
    assert model.num_timesteps == 800
    steps = sorted(int(p.stem.split("_")[1]) for p in (run / "checkpoints").glob("ckpt_*_steps.zip"))
    assert steps[-1] == 800 and 400 in steps
    # the TensorBoard curve carries on in the same run directory
    assert len(list((run / "tb").iterdir())) == 1
    lines = (run / "command.txt").read_text().splitlines()
    assert len(lines) == 2 and "--resume" in lines[1]
    timing = [json.loads(x) for x in (run / "timing.json").read_text().splitlines()]
    assert [t["timesteps"] for t in timing] == [400, 800]


def _child(args, ignore_sigint=False) -> Child:
    """A training subprocess (``conftest.Child``); ``ignore_sigint``: started as a background job of a
    non-interactive shell is, with SIGINT ignored."""
    pre = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if ignore_sigint else None
    return Child(TRAIN + args, preexec_fn=pre)


def _monitor_rows(run: Path) -> int:
    f = run / "monitor.csv"
    if not f.exists():
        return 0
    return sum(1 for ln in f.read_text().splitlines()[2:] if ln.strip())


@pytest.mark.slow
@pytest.mark.parametrize("how", ["sigint-ignored-by-parent", "sigterm"])
def test_stop_signal_saves_a_checkpoint_then_resume(tmp_path, how):
    """Ctrl-C works even when the parent started us with SIGINT ignored (a background job), and a
    scheduler's SIGTERM saves a checkpoint too."""
    run = tmp_path / "ppo"
    child = _child(["--algo", "ppo", "--env", "BalArm-v0", "--n-envs", "2", "--timesteps", "10000000",
                    "--out", str(run), "--eval-freq", "10000000", "--checkpoint-freq", "10000000",
                    "--no-progress"], ignore_sigint=how.startswith("sigint"))
    try:
        child.wait_for(lambda: _monitor_rows(run) >= 1, "the first finished episode in monitor.csv")
        child.p.send_signal(signal.SIGINT if how.startswith("sigint") else signal.SIGTERM)
        child.p.wait(timeout=120)
        child.drain()
    finally:
        child.kill()
    out = child.output()
    assert child.p.returncode == (130 if how.startswith("sigint") else 143), out   # 128 + the signal
    assert "checkpoint saved" in out and ("SIGINT" in out or "SIGTERM" in out), out
    ck = sorted((run / "checkpoints").glob("ckpt_*_steps.zip"))
    assert ck
    done = int(ck[-1].stem.split("_")[1])
    assert done > 0          # it trained before the signal (an episode had finished)
    _train(tmp_path, "--resume", str(run), "--timesteps", str(done + 64))
    from stable_baselines3 import PPO
    assert PPO.load(run / "model.zip", device="cpu").num_timesteps >= done + 64


def _tb_scalars(tb_dir: Path, tag: str) -> list[tuple[int, float]]:
    """(step, value) of every ``tag`` event in every events file under ``tb_dir``."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    out = []
    for f in sorted(tb_dir.rglob("events.out.tfevents*")):
        acc = EventAccumulator(str(f), size_guidance={"scalars": 0})
        acc.Reload()
        if tag in acc.Tags()["scalars"]:
            out += [(e.step, e.value) for e in acc.Scalars(tag)]
    return out


@pytest.mark.slow
def test_an_interrupted_run_resumes_its_learning_rate_schedule_and_tensorboard_steps(tmp_path):
    """PPO with a linear schedule lr(t) = 1e-3 (1 - t / T), stopped part-way and resumed with the same
    total T: every learning rate TensorBoard records, before and after the resume, is that formula at its
    step (a schedule restarted at the resume would differ), and the steps go on from the
    checkpoint in the same run directory instead of starting again from 0."""
    total, n_steps = 12_800, 64
    hp = tmp_path / "ppo_tiny.yml"
    hp.write_text(yaml.safe_dump({"BalArm-v0": {
        "policy": "MlpPolicy", "n_envs": 1, "n_steps": n_steps, "batch_size": 64, "n_epochs": 1,
        "learning_rate": "lin_1e-3", "n_timesteps": total, "normalize": False,
        "policy_kwargs": "dict(net_arch=[16])"}}))
    run = tmp_path / "ppo"
    child = _child(["--algo", "ppo", "--env", "BalArm-v0", "--hyperparams", str(hp), "--out", str(run),
                    "--eval-freq", "100000000", "--checkpoint-freq", "256", "--no-progress"])
    try:
        child.wait_for(lambda: any((run / "checkpoints").glob("ckpt_*_steps.zip")), "a first checkpoint")
        child.p.send_signal(signal.SIGINT)
        child.p.wait(timeout=120)
        child.drain()
    finally:
        child.kill()
    assert child.p.returncode == 130, child.output()
    from stable_baselines3 import PPO
    stopped = max(int(f.stem.split("_")[1]) for f in (run / "checkpoints").glob("ckpt_*_steps.zip"))
    assert 0 < stopped < total, stopped
    _train(tmp_path, "--resume", str(run))
    # PPO goes on in whole rollouts of n_steps from the checkpoint, so a stop that fell inside a rollout ends
    # the resumed run up to n_steps - 1 past the total (SB3's learn() finishes the rollout it is in)
    done = PPO.load(run / "model.zip", device="cpu").num_timesteps
    assert total <= done < total + n_steps and (done - stopped) % n_steps == 0, (stopped, done)
    lr = _tb_scalars(run / "tb", "train/learning_rate")
    steps = [s for s, _ in lr]
    assert len(steps) == len(set(steps)), "a TensorBoard step was written twice (the curve restarted)"
    assert min(steps) <= stopped < max(steps) and max(steps) >= total - 2 * n_steps, (stopped, steps[:3], steps[-3:])
    # SB3 writes an update's learning rate with the next rollout's logs: the value at step s was used at the
    # update after s - n_steps timesteps
    for step, value in lr:
        assert value == pytest.approx(1e-3 * (1 - (step - n_steps) / total), rel=1e-5, abs=1e-9), (step, value)
    assert len(list((run / "tb").iterdir())) == 1                    # one TensorBoard run, carried on


@pytest.mark.slow
def test_resume_keeps_history_best_score_and_settings(tmp_path):
    """The issue's repro: nothing of the first part is lost or reset by --resume."""
    run = tmp_path / "sac"
    _train(tmp_path, "--algo", "sac", "--env", "BalArm-v0", "--timesteps", "400", "--eval-freq", "100",
           "--eval-episodes", "1", "--checkpoint-freq", "200", "--out", str(run))
    rows0 = _monitor_rows(run)
    monitor0 = (run / "monitor.csv").read_text()
    ev0 = np.load(run / "best" / "evaluations.npz")
    best0 = float(ev0["results"].mean(axis=1).max())
    best_bytes = (run / "best" / "best_model.zip").read_bytes()
    _train(tmp_path, "--resume", str(run), "--timesteps", "800")
    assert (run / "monitor.csv").read_text().startswith(monitor0)   # appended, not overwritten ...
    assert _monitor_rows(run) > rows0
    ev = np.load(run / "best" / "evaluations.npz")
    assert list(ev["timesteps"]) == [100, 200, 300, 400, 500, 600, 700, 800]   # ... the curve goes on
    assert np.array_equal(ev["results"][:4], ev0["results"])
    later = float(ev["results"][4:].mean(axis=1).max())
    # the best model is replaced only by a better score than the first part's best
    assert ((run / "best" / "best_model.zip").read_bytes() != best_bytes) == (later > best0)
    cfg = yaml.safe_load((run / "config.yml").read_text())
    assert cfg["schedule"] == {"eval_freq": 100, "eval_episodes": 1, "checkpoint_freq": 200, "keep_checkpoints": 3}
    steps = sorted(int(p.stem.split("_")[1]) for p in (run / "checkpoints").glob("ckpt_*_steps.zip"))
    assert steps == [400, 600, 800]                           # the saved checkpoint frequency, pruned to 3
    buffers = list((run / "checkpoints").glob("ckpt_replay_buffer_*"))
    assert [b.name for b in buffers] == ["ckpt_replay_buffer_800_steps.pkl"]   # only the newest keeps it


@pytest.mark.slow
def test_resume_skips_incomplete_checkpoints_and_says_why(tmp_path):
    run = tmp_path / "sac"
    _train(tmp_path, "--algo", "sac", "--env", "BalArm-v0", "--timesteps", "600", "--eval-freq", "100000",
           "--checkpoint-freq", "200", "--out", str(run))
    ck = run / "checkpoints"
    newest = ck / "ckpt_600_steps.zip"
    newest.write_bytes(newest.read_bytes()[:1000])            # truncated newest model
    (ck / "ckpt_vecnormalize_400_steps.pkl").unlink()          # the next one lacks its statistics
    (ck / "ckpt_900_steps.zip.tmp").write_bytes(b"half")       # a write that never finished is ignored
    r = _train(tmp_path, "--resume", str(run), "--timesteps", "700")
    assert "skipping checkpoint at 600 steps: ckpt_600_steps.zip is not a complete model archive" in r.stdout
    assert "skipping checkpoint at 400 steps: its normalisation statistics" in r.stdout
    assert "checkpoint at 200 steps has no replay buffer" in r.stdout and "starts empty" in r.stdout
    assert "resuming" in r.stdout and "from ckpt_200_steps.zip" in r.stdout


@pytest.mark.slow
def test_checkpoint_writes_are_atomic(tmp_path):
    """A save that dies half-way leaves the previous checkpoint whole and no partial file under its name."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    import balarm_env  # noqa: F401
    from agents.checkpoints import list_checkpoints, save_checkpoint
    model = PPO("MlpPolicy", gym.make("BalArm-v0"), n_steps=64, batch_size=64, device="cpu")
    model.learn(64)
    save_checkpoint(model, tmp_path, off_policy=False)
    model.num_timesteps = 128

    def dies(fh, *a, **k):
        fh.write(b"PK partial")
        raise KeyboardInterrupt

    model.save = dies
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(model, tmp_path, off_policy=False)
    cks = list_checkpoints(tmp_path / "checkpoints")
    assert [c.steps for c in cks] == [64]
    # nothing of the failed checkpoint at 128 is left (its parts written before the model are removed)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["ckpt_64_steps.json", "ckpt_64_steps.zip"]


@pytest.mark.slow
def test_same_seed_gives_same_first_actions(tmp_path):
    """Two runs of the same seed, each in a fresh interpreter (as a user reruns a command: the claim is about
    processes, whose hash seeds and first states differ, not about two runs in one process)."""
    acts = []
    for k in range(2):
        run = tmp_path / f"r{k}"
        _train_child("--algo", "td3", "--env", "BalArm-v0", "--timesteps", "300", "--out", str(run),
                     "--eval-freq", "100000", "--seed", "3")
        from agents.policy import load_policy
        pol = load_policy(run)
        import gymnasium as gym
        env = gym.make("BalArm-v0")
        obs, _ = env.reset(seed=0)
        seq = []
        for _ in range(5):
            a, _ = pol.predict(obs)
            seq.append(a)
            obs, *_ = env.step(a)
        acts.append(np.array(seq))
    assert np.array_equal(acts[0], acts[1])


@pytest.mark.slow
def test_residual_agent_round_trip(tmp_path):
    run = tmp_path / "res"
    _train(tmp_path, "--algo", "sac", "--env", "BalArm-v0", "--timesteps", "200", "--out", str(run),
           "--eval-freq", "100000", "--residual", "passive", "--residual-scale", "0.5")
    from agents.policy import load_policy
    from balarm_env.evaluation import evaluate
    pol = load_policy(run)
    assert pol.residual == "passive" and pol.residual_scale == 0.5
    assert pol.embedded   # the prior travels inside model.zip
    import shutil
    shutil.copy(run / "model.zip", tmp_path / "alone.zip")   # a bare zip: the prior still comes with it
    alone = load_policy(tmp_path / "alone.zip")
    assert alone.embedded and alone.residual == "passive" and alone.residual_scale == 0.5
    res = evaluate(pol, "BalArm-v0", 1, 0)
    assert res["per_episode"][0]["return"] < 0
    # plain SB3 loads base + residual: the same actions as the harness's policy, on normalised observations
    import gymnasium as gym
    from stable_baselines3 import SAC
    model = SAC.load(run / "model.zip")
    obs, _ = gym.make("BalArm-v0").reset(seed=0)
    a_harness, _ = pol.predict(obs)
    a_plain, _ = model.predict(pol.normalize(obs), deterministic=True)
    assert np.allclose(a_plain, a_harness, atol=1e-5)
    with pytest.raises(RuntimeError, match="serves evaluation only"):
        model.set_env(gym.make("BalArm-v0"))
        model.learning_starts = 0   # it raises at the first gradient step
        model.learn(10)


@pytest.mark.slow
def test_loading_bad_models_gives_clear_errors(tmp_path):
    from agents.policy import load_policy
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_policy(tmp_path / "nothing.zip")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "model.zip").write_bytes(b"this is not a zip")
    (bad / "config.yml").write_text("algo: sac\nenv_id: BalArm-v0\n")
    with pytest.raises(ValueError, match="not a stable-baselines3 model"):
        load_policy(bad)
    nocfg = tmp_path / "nocfg"
    nocfg.mkdir()
    (nocfg / "model.zip").write_bytes(b"PK\x05\x06" + b"\0" * 18)   # an empty zip: no config, no SB3 data
    with pytest.raises(ValueError, match=r"cannot read the policy class.*give --algo"):
        load_policy(nocfg)
    # a real model, trained on the fixed-mass env (1 action), does not fit BalArm-v0 (2 actions)
    run = tmp_path / "fm"
    _train(tmp_path, "--algo", "sac", "--env", "BalArmFixedMass-v0", "--timesteps", "100", "--out", str(run),
           "--eval-freq", "100000")
    with pytest.raises(ValueError, match="does not fit"):
        load_policy(run, "BalArm-v0")
    # a truncated archive
    broken = tmp_path / "broken"
    broken.mkdir()
    data = (run / "model.zip").read_bytes()
    (broken / "model.zip").write_bytes(data[: len(data) // 2])
    (broken / "config.yml").write_text((run / "config.yml").read_text())
    with pytest.raises(ValueError):
        load_policy(broken)


@pytest.mark.slow
def test_evaluate_cli_scores_a_saved_agent(tmp_path):
    run = tmp_path / "agent"
    _train(tmp_path, "--algo", "sac", "--env", "BalArm-v0", "--timesteps", "100", "--out", str(run),
           "--eval-freq", "100000")
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "-m", "agents.cli", "evaluate", "--policy", str(run), "--env",
                        "BalArm-v0", "--episodes", "1", "--json", str(out), "--trust"], capture_output=True,
                       text=True, timeout=600, cwd=ROOT)   # (a model from outside the shipped agents: --trust)
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["per_episode"][0]["rms_pitch"] > 0


@pytest.mark.slow
def test_rl_zoo3_train_entry_point(tmp_path):
    cmd = [sys.executable, "-m", "rl_zoo3.train", "--algo", "sac", "--env", "BalArm-v0", "--gym-packages",
           "balarm_env", "--conf-file", str(ROOT / "agents/hyperparams/sac.yml"), "-n", "300",
           "--eval-freq", "-1", "-f", str(tmp_path / "logs"), "--seed", "0"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    saved = list((tmp_path / "logs").rglob("BalArm-v0.zip"))
    assert saved, list((tmp_path / "logs").rglob("*"))
    # `balarm evaluate` takes the zoo's run directory (algorithm from the zip, statistics from BalArm-v0/)
    from agents.policy import load_policy
    run = saved[0].parent
    assert (run / "BalArm-v0" / "vecnormalize.pkl").exists()
    pol = load_policy(run)
    assert pol.name.startswith("sac:") and pol.obs_rms is not None
    out = tmp_path / "zoo.json"
    r = subprocess.run([sys.executable, "-m", "agents.cli", "evaluate", "--policy", str(run), "--episodes", "1",
                        "--json", str(out), "--trust"], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(out.read_text())["per_episode"][0]["rms_pitch"] > 0


def test_hyperparams_files_parse_for_every_env():
    import balarm_env
    from agents.experiment import ALGOS, load_hyperparams, resolve
    for algo in ALGOS:
        for env_id in balarm_env.ENV_IDS:
            setup = resolve(load_hyperparams(algo, env_id), None)
            assert setup.n_timesteps > 0 and setup.n_envs >= 1 and "policy" in setup.algo_kwargs


@pytest.mark.expensive
@pytest.mark.timeout(5 * 3600)
def test_full_training_reaches_target(tmp_path):
    """A full training run (about an hour); run with `make test-all`."""
    run = tmp_path / "full"
    _train(tmp_path, "--algo", "sac", "--env", "BalArm-v0", "--residual", "passive", "--out", str(run),
           timeout=4 * 3600)
    from agents.policy import resolve_policy
    from balarm_env.evaluation import evaluate
    agent = evaluate(resolve_policy(str(run), "BalArm-v0"), "BalArm-v0", 1, 10_000)
    base = evaluate(resolve_policy("pi-hydraulic", "BalArm-v0"), "BalArm-v0", 1, 10_000)
    assert agent["aggregate"]["rms_pitch"]["mean"] <= 0.8 * base["aggregate"]["rms_pitch"]["mean"]


@pytest.mark.slow
def test_shipped_agents_load_and_benchmark_writes_its_files(tmp_path):
    from agents.benchmark import TRAINED, run, shipped_agents, write
    for env_id in ("BalArm-v0", "BalArmRandom-v0"):
        agents = shipped_agents(env_id)
        assert agents, f"no shipped agent for {env_id}"
        for a in agents:
            assert sum(p.stat().st_size for p in a.iterdir()) <= 5 * 1024 * 1024
            assert (a / "config.yml").exists() and (a / "command.txt").exists()
    res = run({"BalArm-v0": 1}, include_agents=True)
    assert {r["policy"].split(" ")[0] for r in res} >= {"passive", "pi-fixed", "pi-hydraulic", "model-based"}
    assert any("agents/trained" in r["policy"] for r in res)
    md = write(res, tmp_path)
    assert "pi-hydraulic" in md and "×" in md
    for f in ("benchmark.md", "benchmark.json", "benchmark.png"):
        assert (tmp_path / f).stat().st_size > 100
    assert TRAINED.exists()


@pytest.mark.slow
def test_benchmark_names_a_distilled_agents_teacher(tmp_path):
    import yaml

    from agents.benchmark import teacher_name, teacher_of
    (tmp_path / "config.yml").write_text(yaml.safe_dump(
        {"algo": "ppo", "distill": {"teacher": "mpc-oracle", "teacher_kwargs": {"pitch_weight": 3.0, "horizon": 80}}}))
    t = teacher_of(tmp_path)
    assert t == ("mpc-oracle", {"pitch_weight": 3.0, "horizon": 80})
    assert teacher_name(*t) == "mpc-oracle horizon=80,pitch_weight=3.0"
    (tmp_path / "config.yml").write_text(yaml.safe_dump({"algo": "ppo", "distill": {"teacher": "mpc-oracle",
                                                                                      "teacher_kwargs": {}}}))
    assert teacher_of(tmp_path) is None      # the default teacher is the mpc-oracle row already
    (tmp_path / "config.yml").write_text(yaml.safe_dump({"algo": "sac"}))
    assert teacher_of(tmp_path) is None


def test_benchmark_ratios_compare_an_agent_with_its_teacher_row():
    from agents.benchmark import ratios

    def row(policy, rms, **extra):
        agg = {k: {"mean": v, "std": 0.0} for k, v in dict(rms_pitch=rms, rms_pitch_after_1s=rms, max_abs_pitch=2 * rms,
                                                             max_abs_bounce=1e-4, failures=0.0).items()}
        return {"policy": policy, "env": "BalArmRandom-v0", "aggregate": agg, "us_per_action": 20.0, **extra}
    res = [row("pi-hydraulic", 4e-3), row("mpc-oracle", 2e-3), row("mpc-oracle pitch_weight=3.0", 1.6e-3),
           row("dagger_mpc (agents/trained/BalArmRandom-v0/dagger_mpc)", 1.8e-3, teacher="mpc-oracle pitch_weight=3.0")]
    lines = ratios(res)
    teacher_line = next(ln for ln in lines if ln.startswith("- mpc-oracle pitch_weight=3.0"))
    assert "0.40× pi-hydraulic" in teacher_line
    agent_line = next(ln for ln in lines if ln.startswith("- dagger_mpc"))
    assert "0.45× pi-hydraulic" in agent_line and "0.90× mpc-oracle" in agent_line
    assert "1.12× its teacher (mpc-oracle pitch_weight=3.0)" in agent_line and "meets the targets" in agent_line

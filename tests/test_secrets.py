"""What no one else may run or read: pickles from outside the shipped agents and the command's own run directory
(refused without --trust, one warning line with it), and Ray's temporary directory (private to the user).

All in-process and on budgets of seconds: the loads are refused (or warned about) before anything is unpickled,
and ``ray.init`` is replaced by a stand-in that records its arguments (no Ray instance starts)."""
from __future__ import annotations

import os
import pickle
import shutil
import stat
import tempfile
from pathlib import Path

import pytest

from conftest import HAVE_RAY


class _Planted:
    """A pickle whose loading runs code: it creates the file ``marker`` (as a planted pickle could do anything)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


@pytest.fixture(autouse=True)
def fresh_warnings(monkeypatch):
    """Each test starts with a process that has warned about nothing yet."""
    from agents import policy
    monkeypatch.setattr(policy, "_warned", set())


@pytest.fixture
def copied_agent(tmp_path):
    """A shipped agent's model.zip and vecnormalize.pkl copied out of agents/trained (so: not a shipped agent)."""
    from agents import shipped_agent
    a = shipped_agent("BalArm-v0/dagger_mpc")
    d = tmp_path / "agent"
    d.mkdir()
    for f in ("model.zip", "vecnormalize.pkl"):
        shutil.copy(a.files[f], d / f)
    return d


def _err_lines(capsys):
    return capsys.readouterr().err.strip().splitlines()


# ---------------- evaluate, video, diagnose: refused without --trust ----------------

@pytest.mark.parametrize("command", ["evaluate", "video", "diagnose"])
def test_a_planted_pickle_is_refused_without_trust_before_it_runs(command, copied_agent, tmp_path, capsys):
    from agents.cli import cmd_evaluate, cmd_video
    from agents.imitation.diagnose import main as diagnose
    marker = tmp_path / "the-pickle-ran"
    with open(copied_agent / "vecnormalize.pkl", "wb") as fh:
        pickle.dump(_Planted(marker), fh)
    run = {"evaluate": lambda *a: cmd_evaluate(["--policy", str(copied_agent), "--episodes", "1", *a]),
           "video": lambda *a: cmd_video(["--policy", str(copied_agent), "--out", str(tmp_path / "e.gif"), *a]),
           "diagnose": lambda *a: diagnose([str(copied_agent), "--env", "BalArm-v0", "--episodes", "1", *a])}[command]
    assert run() == 2
    err = _err_lines(capsys)
    assert len(err) == 1, err
    assert f"balarm {command}: error: refusing to load {copied_agent}" in err[0] and "--trust" in err[0], err
    assert "model.zip, vecnormalize.pkl" in err[0] and "pickles can run any code" in err[0], err
    assert not marker.exists()                      # refused before anything was unpickled
    # with --trust it is loaded, after one warning line: here the planted pickle runs (and is no VecNormalize)
    assert run("--trust") == 2
    err = _err_lines(capsys)
    assert err[0].startswith(f"balarm: warning: loading {copied_agent} (model.zip, vecnormalize.pkl)"), err
    assert "load only files you trust" in err[0] and "cannot read the normalisation statistics" in err[-1], err
    assert marker.exists()


def test_with_trust_a_model_loads_after_one_line_once_per_process(copied_agent, capsys):
    from agents.policy import UntrustedFileError, load_policy, resolve_policy
    with pytest.raises(UntrustedFileError, match="pass --trust"):
        resolve_policy(str(copied_agent), "BalArm-v0", trust=False)
    assert _err_lines(capsys) == []
    for _ in range(3):                   # e.g. once per DAgger round: one line in all
        pol = resolve_policy(str(copied_agent), "BalArm-v0", trust=True)
    assert type(pol.obs_rms).__name__ == "RunningMeanStd"
    err = _err_lines(capsys)
    assert len(err) == 1 and "balarm: warning: loading" in err[0], err
    load_policy(copied_agent / "model.zip", trust=True)     # another path: its own line
    assert len(_err_lines(capsys)) == 1


def test_the_shipped_agents_load_without_a_word_even_without_trust(capsys):
    from agents import shipped_agent
    from agents.policy import load_policy, resolve_policy
    resolve_policy("BalArm-v0/dagger_mpc", "BalArm-v0", trust=False)
    load_policy(shipped_agent("BalArm-v0/dagger_mpc").path, trust=False)
    assert _err_lines(capsys) == []


# ---------------- the command's own run directory: only if no one else can write it ----------------

def _others_can_write(d: Path) -> None:
    d.chmod(d.stat().st_mode | 0o002)


def test_the_own_run_directory_counts_only_if_no_one_else_can_write_it(copied_agent, capsys):
    from agents.policy import UntrustedFileError, check_pickles
    files = [copied_agent / "model.zip", copied_agent / "vecnormalize.pkl", copied_agent / "missing.pkl"]
    check_pickles(files, trust=False, own=[copied_agent])              # this user's, written by no one else
    assert _err_lines(capsys) == []
    with pytest.raises(UntrustedFileError):
        check_pickles(files, trust=False, own=[copied_agent / "elsewhere"])   # not under the own directory
    os.chmod(files[1], 0o666)                                          # a file that others can write
    with pytest.raises(UntrustedFileError, match=r"\(vecnormalize.pkl\)"):
        check_pickles(files, trust=False, own=[copied_agent])
    os.chmod(files[1], 0o644)
    _others_can_write(copied_agent)                                    # ... or a directory they can write into
    with pytest.raises(UntrustedFileError):
        check_pickles(files, trust=False, own=[copied_agent])
    check_pickles(files, trust=True, own=[copied_agent])
    assert len(_err_lines(capsys)) == 1
    copied_agent.chmod(0o755)
    (copied_agent / "ln.zip").symlink_to("/nonexistent/model.zip")
    check_pickles([copied_agent / "ln.zip"], trust=False, own=[copied_agent])   # (nothing there: nothing to load)


@pytest.mark.skipif(not hasattr(os, "getuid") or os.getuid() != 0, reason="needs root to give a file to another user")
def test_a_file_of_another_user_in_the_own_run_directory_is_not_trusted(copied_agent):
    from agents.policy import UntrustedFileError, check_pickles
    os.chown(copied_agent / "vecnormalize.pkl", 65534, 65534)
    with pytest.raises(UntrustedFileError):
        check_pickles([copied_agent / "vecnormalize.pkl"], trust=False, own=[copied_agent])


def test_train_resume_of_a_run_others_can_write_is_refused_without_trust(tmp_path, capsys):
    """A real run (a PPO rollout of 512 steps in-process, seconds), resumed with nothing left to train: the resume
    loads its newest checkpoint's pickles and saves them again."""
    from agents import train
    run = tmp_path / "run"
    base = ["--algo", "ppo", "--env", "BalArm-v0", "--n-envs", "1", "--env-kwargs", '{"max_episode_steps": 50}',
            "--no-progress", "--eval-episodes", "1", "--eval-freq", "100000"]
    assert train.main([*base, "--timesteps", "64", "--out", str(run)]) == 0
    capsys.readouterr()
    resume = ["--resume", str(run), "--timesteps", "64", "--no-progress"]
    assert train.main(resume) == 0                               # its own run: not a word about pickles
    assert "pickle" not in capsys.readouterr().err
    _others_can_write(run / "checkpoints")
    assert train.main(resume) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and err[0].startswith(f"balarm train: error: refusing to load {run / 'checkpoints'}"), err
    assert "ckpt_" in err[0] and "--trust" in err[0], err
    assert train.main([*resume, "--trust"]) == 0
    err = _err_lines(capsys)
    assert len(err) == 1 and err[0].startswith(f"balarm: warning: loading {run / 'checkpoints'}"), err


def test_ensemble_refuses_a_run_others_can_write_without_trust(copied_agent, tmp_path, capsys):
    import numpy as np
    import yaml

    from agents.imitation.ensemble import main
    run = copied_agent
    np.savez(run / "data.npz", obs=np.zeros((2, 26), np.float32), acts=np.zeros((2, 2), np.float32))
    (run / "config.yml").write_text(yaml.safe_dump({"env_id": "BalArm-v0", "distill": {"net_width": 8, "labels": 2}}))
    _others_can_write(run)
    assert main([str(run), "--fits", "0"]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and f"balarm ensemble: error: refusing to load {run}" in err[0] and "--trust" in err[0], err
    assert not (run / "ensemble").exists()           # refused before it wrote anything


def test_a_round_scored_by_its_command_warns_once_not_every_round(copied_agent, monkeypatch, capsys):
    """``held_out_score`` loads the round a distill or ensemble command has just written: without a word where
    only this user can write it, else one line for the whole run (the evaluation itself replaced: no episodes)."""
    import balarm_env.evaluation
    from agents.imitation.rundir import held_out_score
    agg = {m: {"mean": 0.0} for m in ("return", "rms_pitch", "max_abs_bounce", "failures")}
    monkeypatch.setattr(balarm_env.evaluation, "evaluate", lambda *a, **k: {"aggregate": agg})
    run = copied_agent.parent                  # (the round's staging directory inside its run directory)
    held_out_score(copied_agent, "BalArm-v0", 1, run=run)
    assert _err_lines(capsys) == []
    _others_can_write(run)                     # others could swap the staging directory
    for _ in range(3):
        held_out_score(copied_agent, "BalArm-v0", 1, run=run)
    assert len(_err_lines(capsys)) == 1


# ---------------- Ray's temporary directory: private to the user ----------------

@pytest.fixture
def short_tmp(monkeypatch):
    """A short temporary directory (Ray's socket paths must fit in 107 bytes), as ``tempfile.gettempdir()``."""
    d = tempfile.mkdtemp(prefix="bt", dir="/tmp")
    monkeypatch.setattr(tempfile, "tempdir", d)
    yield Path(d)
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def ray_init(monkeypatch):
    """``ray.init`` replaced by a stand-in that records its keywords and answers as a loopback node does."""
    if not HAVE_RAY:
        pytest.skip("ray is not installed (the [ray] extra)")
    import ray
    seen: list[dict] = []

    class Context:
        def __init__(self) -> None:
            self.address_info = {"node_ip_address": "127.0.0.1"}

    monkeypatch.setattr(ray, "init", lambda **kw: seen.append(kw) or Context())
    return seen


def test_a_local_ray_instance_gets_a_private_temporary_directory(short_tmp, ray_init):
    from balarm_env.integrations.ray import init_ray
    init_ray(num_cpus=1)
    temp = Path(ray_init[-1]["_temp_dir"])
    parent = short_tmp / f"balarm-ray-{os.getuid()}"
    assert temp == parent / "r"
    st = parent.lstat()
    assert stat.S_ISDIR(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o700 and st.st_uid == os.getuid()
    assert len(str(temp).encode()) + 65 <= 107           # Ray's socket paths below it still fit
    parent.chmod(0o777)                                  # (widened by hand): made private again
    init_ray(num_cpus=1)
    assert Path(ray_init[-1]["_temp_dir"]) == temp and stat.S_IMODE(parent.stat().st_mode) == 0o700


def test_a_planted_ray_directory_is_not_used(short_tmp, ray_init, tmp_path):
    from balarm_env.integrations.ray import init_ray
    elsewhere = tmp_path / "theirs"
    elsewhere.mkdir(mode=0o777)
    (short_tmp / f"balarm-ray-{os.getuid()}").symlink_to(elsewhere)   # planted by another user, say
    init_ray(num_cpus=1)
    temp = Path(ray_init[-1]["_temp_dir"])
    assert temp.parent.parent == short_tmp and temp.parent.name.startswith("balarm-ray-")
    assert not temp.parent.is_symlink()
    assert stat.S_IMODE(temp.parent.stat().st_mode) == 0o700 and not any(elsewhere.iterdir())


def test_a_long_tmpdir_falls_back_to_tmp_and_a_cluster_gets_none(ray_init, monkeypatch, tmp_path):
    from balarm_env.integrations.ray import init_ray
    long = tmp_path / ("x" * 60)
    long.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(long))
    init_ray(num_cpus=1)
    assert ray_init[-1]["_temp_dir"] == f"/tmp/balarm-ray-{os.getuid()}/r"
    init_ray(num_cpus=1, _temp_dir=str(tmp_path / "mine"))     # the caller's own choice is kept
    assert ray_init[-1]["_temp_dir"] == str(tmp_path / "mine")
    init_ray("10.0.0.5:6379")                                   # joining a cluster: its own directories
    assert "_temp_dir" not in ray_init[-1]

"""``balarm curves``: real tiny runs (PPO on BalArm-v1, 256 env steps, 2 envs, snapshots at 0.5 and 1 of the
budget, 2 held-out episodes each): the numbers in curve.json, the resume and the skip, the report's figure and
table, bad input, and (slow) the stops."""
from __future__ import annotations

import contextlib
import io
import json
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import Child

ENV = "BalArm-v1"
BUDGET = 256
# a PPO small enough for seconds: one rollout is 64 steps of 2 envs (128 timesteps), one epoch over it
HYPERPARAMS = f"""{ENV}:
  policy: 'MlpPolicy'
  n_envs: 2
  n_steps: 64
  batch_size: 64
  n_epochs: 1
  policy_kwargs: "dict(net_arch=dict(pi=[16], vf=[16]))"
  normalize: "{{'norm_obs': True, 'norm_reward': True}}"
  n_timesteps: {BUDGET}
"""


def _argv(root: Path, hp: Path, *seeds: int) -> list[str]:
    return ["run", "--algo", "ppo", "--env", ENV, "--seeds", *map(str, seeds), "--budget-steps", str(BUDGET),
            "--root", str(root), "--fractions", "0.5", "1.0", "--eval-episodes", "2", "--hyperparams", str(hp),
            "--no-progress"]


def _curves(*argv: str) -> tuple[int, str, str]:
    """``balarm curves`` in this process, its output captured."""
    from agents.curves import main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


def _curve(root: Path, seed: int) -> dict:
    return json.loads((root / "ppo" / f"{ENV}_s{seed}" / "curve.json").read_text())


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two seeds trained and evaluated by one ``balarm curves run``."""
    base = tmp_path_factory.mktemp("curves")
    hp = base / "ppo_tiny.yml"
    hp.write_text(HYPERPARAMS)
    code, out, err = _curves(*_argv(base / "runs", hp, 0, 1))
    assert code == 0, (out[-3000:], err[-3000:])
    return base / "runs", hp, out


def test_curve_json_holds_real_snapshots_scores_and_throughput(runs):
    from agents.policy import resolve_policy
    from balarm_env.evaluation import evaluate
    root, _, _ = runs
    for seed in (0, 1):
        run = root / "ppo" / f"{ENV}_s{seed}"
        c = _curve(root, seed)
        assert c["targets"] == [BUDGET // 2, BUDGET] and c["budget_steps"] == BUDGET and c["training"]["done"]
        snaps = c["snapshots"]
        assert [s["steps"] for s in snaps] == [128, 256]          # 2 envs: the timesteps move by 2
        assert 0 < snaps[0]["wall_s"] < snaps[1]["wall_s"] and 0 < snaps[0]["env_s"] < snaps[1]["env_s"]
        t = c["training"]
        assert t["steps"] == BUDGET and t["steps_per_s"] > 0 and 0 < t["env_share"] < 1
        assert t["steps_per_s"] == pytest.approx(t["steps"] / t["wall_s"])
        assert [s["ended"] for s in c["sessions"]] == ["budget"]
        for s in snaps:
            # the snapshot is the model at that step, and its scores are the harness's on held-out seeds 0, 1
            policy = resolve_policy(str(run / s["path"]), ENV, algo="ppo", trust=False, own=[run])
            assert policy.model.num_timesteps == s["steps"]
            again = evaluate(policy, ENV, 2, 0)
            e = s["eval"]
            assert (e["episodes"], e["seed"]) == (2, 0)
            assert e["mean_return"] == again["aggregate"]["return"]["mean"]
            assert e["std_return"] == again["aggregate"]["return"]["std"]
            assert e["rms_pitch"] == again["aggregate"]["rms_pitch"]["mean"]
            assert e["failures"] == again["aggregate"]["failures"]["mean"]
            assert [x["return"] for x in e["per_episode"]] == [x["return"] for x in again["per_episode"]]
            assert e["eval_timesteps"] == sum(x["steps"] for x in e["per_episode"]) > 0


def test_a_rerun_skips_finished_runs(runs):
    root, hp, _ = runs
    before = {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}
    code, out, err = _curves(*_argv(root, hp, 0, 1))
    assert code == 0, (out, err)
    assert out.count("not trained again") == 2 and "training" not in out.replace("not trained again", "")
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()} == before   # nothing written


def test_a_time_limited_run_resumes_where_it_stopped(runs, tmp_path):
    _, hp, _ = runs
    root = tmp_path / "runs"
    code, out, err = _curves(*_argv(root, hp, 0), "--budget-minutes", "1e-6")   # stops at its first step
    assert code == 0 and "--budget-minutes" in out and "rerun the same command to continue" in out, (out, err)
    first = _curve(root, 0)
    assert not first["training"]["done"] and 0 < first["training"]["steps"] < BUDGET
    assert first["sessions"][0]["ended"] == "time limit"
    code, out, err = _curves(*_argv(root, hp, 0))
    assert code == 0 and "resuming" in out, (out, err)
    c = _curve(root, 0)
    a, b = c["sessions"]
    assert b["from_steps"] == a["to_steps"] == first["training"]["steps"] and b["ended"] == "budget"
    assert [s["steps"] for s in c["snapshots"]] == [128, 256] and all(s["eval"] for s in c["snapshots"])
    assert c["training"]["wall_s"] == pytest.approx(a["wall_s"] + b["wall_s"])
    lines = (root / "ppo" / f"{ENV}_s0" / "command.txt").read_text().splitlines()
    assert len(lines) == 2 and "--resume" in lines[1] and "--residual" not in lines[0]


def _cells(table: str, algo: str) -> dict[str, str]:
    rows = [ln for ln in table.splitlines() if ln.startswith("|")]
    head = [x.strip() for x in rows[0].strip("|").split("|")]
    row = next(r for r in rows[2:] if r.split("|")[1].strip() == algo)
    return dict(zip(head, [x.strip() for x in row.strip("|").split("|")]))


def test_report_writes_a_figure_and_a_table_that_match_the_curves(runs, tmp_path):
    from agents.policy import resolve_policy
    from balarm_env.evaluation import evaluate
    root, _, _ = runs
    png, md = tmp_path / "img" / "curves.png", tmp_path / "curves.md"
    code, out, err = _curves("report", "--root", str(root), "--out", str(png), "--table", str(md),
                             "--no-slow-baselines", "--no-progress")
    assert code == 0, (out, err)
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and int.from_bytes(data[16:20], "big") >= 1200   # 10 in at 150 dpi
    table = md.read_text()
    assert table.splitlines()[0] in out
    assert table.splitlines()[0].startswith("| algo | env_id | mean_reward | std_reward | n_timesteps | "
                                            "eval_timesteps | eval_episodes |")
    finals = [_curve(root, s)["snapshots"][-1] for s in (0, 1)]
    per = [e for s in finals for e in s["eval"]["per_episode"]]
    pi = evaluate(resolve_policy("pi-hydraulic", ENV), ENV, 2, 0)["aggregate"]
    rms = np.mean([e["rms_pitch"] for e in per])
    row = _cells(table, "ppo")
    assert row == {"algo": "ppo", "env_id": ENV, "mean_reward": f"{np.mean([e['return'] for e in per]):.3f}",
                   "std_reward": f"{np.std([e['return'] for e in per]):.3f}", "n_timesteps": str(BUDGET),
                   "eval_timesteps": str(sum(e["steps"] for e in per)), "eval_episodes": "4", "seeds": "2",
                   "rms_pitch [mrad]": f"{1e3 * rms:.3f}",
                   "rms_pitch ×pi-hydraulic": f"{rms / pi['rms_pitch']['mean']:.2f}×",
                   "failures": f"{np.mean([e['failures'] for e in per]):.2f}",
                   "train time [s]": f"{np.mean([s['wall_s'] for s in finals]):.1f}",
                   "env steps/s": f"{np.mean([s['steps'] / s['wall_s'] for s in finals]):.1f}",
                   "env share": f"{100 * np.mean([s['env_s'] / s['wall_s'] for s in finals]):.1f} %"}
    ref = _cells(table, "pi-hydraulic")
    assert ref["mean_reward"] == f"{pi['return']['mean']:.3f}" and ref["eval_episodes"] == "2"
    assert ref["rms_pitch [mrad]"] == f"{1e3 * pi['rms_pitch']['mean']:.3f}"
    assert "mpc" not in {r.split("|")[1].strip() for r in table.splitlines() if r.startswith("|")}
    cache = json.loads((root / f"baselines_{ENV}_2.json").read_text())
    assert [e["seed"] for e in cache["per_episode"]["pi-hydraulic"]] == [0, 1]


def test_env_kwargs_shape_the_training_and_the_scores_stay_the_ids(runs, tmp_path):
    """A run under --env-kwargs '{"reward_log_scale": 1.0}': balarm train gets the keyword (its config says so),
    the snapshots are scored on the id itself, a rerun that asks for other keywords is refused, and the report
    names the run with its keywords, beside the plain runs of another root."""
    from agents.policy import resolve_policy
    from balarm_env.evaluation import evaluate
    plain_root, hp, _ = runs
    root = tmp_path / "runs"
    kw = ["--env-kwargs", '{"reward_log_scale": 1.0}']
    code, out, err = _curves(*_argv(root, hp, 0), *kw)
    assert code == 0, (out[-3000:], err[-3000:])
    run = root / "ppo" / f"{ENV}_s0"
    c = _curve(root, 0)
    assert c["env_kwargs"] == {"reward_log_scale": 1.0}
    assert "reward_log_scale: 1.0" in (run / "config.yml").read_text()
    s = c["snapshots"][-1]
    policy = resolve_policy(str(run / s["path"]), ENV, algo="ppo", trust=False, own=[run])
    again = evaluate(policy, ENV, 2, 0)   # the id itself, its own reward
    assert [x["return"] for x in s["eval"]["per_episode"]] == [x["return"] for x in again["per_episode"]]
    code, out, err = _curves(*_argv(root, hp, 0), "--env-kwargs", '{"reward_log_scale": 2.0}')
    assert code == 2 and "env_kwargs" in err and "another --root" in err, (out, err)
    code, out, err = _curves("report", "--root", str(plain_root), str(root), "--out", str(tmp_path / "c.png"),
                             "--no-slow-baselines", "--no-progress")
    assert code == 0, (out, err)
    algos = [r.split("|")[1].strip() for r in out.splitlines() if r.startswith("| ppo")]
    assert algos == ["ppo", "ppo reward_log_scale=1.0"]


@pytest.mark.parametrize("argv, says", [
    (["--algo", "dqn"], "argument --algo: invalid choice: 'dqn'"),
    (["--budget-steps", "-5"], "expected a positive number of env steps, got -5"),
    (["--fractions", "0", "1"], "expected a fraction of the budget in (0, 1], got 0"),
    (["--fractions", "1.5"], "expected a fraction of the budget in (0, 1], got 1.5"),
])
def test_bad_input_is_one_line_and_exit_2(argv, says, tmp_path, capsys):
    from agents.curves import main
    base = ["run", "--budget-steps", "100", "--root", str(tmp_path / "runs")]
    with pytest.raises(SystemExit) as e:
        main([*base, *argv])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and says in err and err.startswith("balarm curves run: error:")
    assert main([*base, "--env", "Nope-v1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown env 'Nope-v1'" in err
    assert not (tmp_path / "runs").exists()


def test_curves_is_a_balarm_command_under_the_stop_contract(capsys):
    from agents import cli
    assert "curves" in cli.COMMANDS and "curves" in cli.CONTRACT and "balarm curves" in (cli.__doc__ or "")
    with pytest.raises(SystemExit) as e:
        cli.main(["curves", "run", "--help"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("usage: balarm curves run ")


@pytest.mark.slow
def test_a_stop_is_one_line_and_the_rerun_goes_on(runs, tmp_path):
    """SIGINT while training (exit 130, a checkpoint), SIGTERM while evaluating (exit 143, the snapshots scored so
    far kept); each rerun goes on from there."""
    _, hp, _ = runs
    root = tmp_path / "runs"
    cmd = [sys.executable, "-m", "agents.cli", "curves", *_argv(root, hp, 0)]
    for pause, sig, code, line in (("first-step", signal.SIGINT, 130, "balarm curves: stopped at"),
                                   ("snapshot", signal.SIGTERM, 143, "SIGTERM: stopped; 1 of 2 snapshots evaluated")):
        child = Child(cmd, pause_at=pause)
        try:
            child.wait_line(f"paused at {pause}")
            child.p.send_signal(sig)
            assert child.p.wait(60) == code, child.output()
            child.drain()
            assert line in child.output(), child.output()
        finally:
            child.p.kill()
    c = _curve(root, 0)
    assert [s["ended"] for s in c["sessions"]] == ["SIGINT", "budget"]
    assert [bool(s["eval"]) for s in c["snapshots"]] == [True, False]
    code, out, err = _curves(*_argv(root, hp, 0))
    assert code == 0 and "not trained again" in out, (out, err)
    assert all(s["eval"] for s in _curve(root, 0)["snapshots"])

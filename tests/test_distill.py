"""DAgger from the mpc-oracle teacher (agents/imitation/distill.py) on a tiny budget: labels, fit, save, resume."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from conftest import ROOT, TINY


@pytest.mark.slow
def test_dagger_labels_fits_saves_and_resumes(tmp_path):
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from agents.imitation.distill import main
    from agents.imitation.student import make_student
    from agents.policy import load_policy
    run = tmp_path / "dagger"
    assert main([*TINY, "--rounds", "1", "--out", str(run), "--workers", "2"]) == 0
    lines = [json.loads(x) for x in (run / "progress.json").read_text().splitlines()]
    assert [ln["round"] for ln in lines] == [0, 1] and [ln["labels"] for ln in lines] == [80, 120]
    assert lines[0]["beta"] == 1.0 and lines[1]["beta"] == 0.5
    data = np.load(run / "data.npz")
    assert data["obs"].shape == (120, 26) and data["acts"].shape == (120, 2)   # observe_action: 26 entries
    assert np.all(np.abs(data["acts"]) <= 1.0)                       # the teacher's labels are actions
    # a plain SB3 model with its normalisation: it imitates the teacher far better than an untrained one
    env = gym.make("BalArmRandom-v0", observe_action=True)
    model = PPO.load(run / "model.zip", device="cpu")
    vn = VecNormalize.load(str(run / "vecnormalize.pkl"),
                           DummyVecEnv([lambda: gym.make("BalArmRandom-v0", observe_action=True)]))
    x = vn.normalize_obs(data["obs"])
    fitted = np.mean((model.predict(x, deterministic=True)[0] - data["acts"]) ** 2)
    fresh = np.mean((make_student(env).predict(x, deterministic=True)[0] - data["acts"]) ** 2)
    assert fitted < 0.5 * fresh, (fitted, fresh)
    assert load_policy(run).predict(data["obs"][0])[0].shape == (2,)   # and the harness loads it
    cfg = yaml.safe_load((run / "config.yml").read_text())
    assert cfg["distill"]["rounds_done"] == 2 and cfg["residual"] is None
    assert cfg["env_kwargs"] == {"observe_action": True} and cfg["distill"]["label_iterations"] == 2
    # resume: one more round, appended to the same data and progress
    assert main([*TINY, "--rounds", "2", "--out", str(run), "--resume"]) == 0
    lines = [json.loads(x) for x in (run / "progress.json").read_text().splitlines()]
    assert [ln["round"] for ln in lines] == [0, 1, 2] and lines[-1]["labels"] == 160


@pytest.mark.slow
def test_the_best_round_on_held_out_seeds_is_kept_and_shipped(tmp_path, monkeypatch):
    import agents.ship
    from agents.experiment import EVAL_SEED0
    from agents.imitation.distill import main
    from agents.policy import load_policy, resolve_policy
    from balarm_env.evaluation import evaluate
    run = tmp_path / "dagger"
    # a condition in --env-kwargs: the held-out scores and the references are on the env with it
    cond = {"observe_action": True, "action_delay": 3}
    args = [a if a != "0" else "1" for a in TINY] + ["--rounds", "1", "--out", str(run), "--best-by", "rms_pitch",
                                                      "--env-kwargs", json.dumps(cond)]
    assert args[args.index("--eval-episodes") + 1] == "1"
    assert main(args) == 0
    refs = json.loads((run / "reference.json").read_text())
    pi = evaluate(resolve_policy("pi-hydraulic", "BalArmRandom-v0"), "BalArmRandom-v0", 1, EVAL_SEED0, cond)
    assert refs["pi-hydraulic"]["rms_pitch"] == pi["aggregate"]["rms_pitch"]["mean"]
    lines = [json.loads(x) for x in (run / "progress.json").read_text().splitlines()]
    scores = [ln["eval"]["rms_pitch"] for ln in lines]
    k = int(np.argmin(scores))
    assert lines[0]["best"] and lines[1]["best"] == (scores[1] < scores[0])   # round 0 is the first best
    assert (run / "best" / "best_model.zip").exists() and (run / "best" / "vecnormalize.pkl").exists()
    # agents.ship ships best/ and records its round; the shipped model scores what that round scored
    monkeypatch.setattr(agents.ship, "TRAINED", tmp_path / "trained")
    dest = agents.ship.ship(run, "dagger_mpc")
    cfg = yaml.safe_load((dest / "config.yml").read_text())
    assert cfg["distill"]["shipped_round"] == k and cfg["distill"]["shipped_labels"] == lines[k]["labels"]
    got = evaluate(load_policy(dest), "BalArmRandom-v0", 1, EVAL_SEED0, cond)["aggregate"]["rms_pitch"]["mean"]
    assert got == scores[k]
    ideal = evaluate(load_policy(dest), "BalArmRandom-v0", 1, EVAL_SEED0)["aggregate"]["rms_pitch"]["mean"]
    assert ideal != got          # the delay changes the episode: the score above was not on the ideal plant


def test_the_best_score_so_far_compares_only_rounds_scored_on_as_many_episodes(tmp_path):
    from agents.imitation.rundir import best_score as _best_score
    lines = [{"round": 0}, {"round": 1, "eval_episodes": 5, "eval": {"rms_pitch": 1e-3, "return": -10.0}},
             {"round": 2, "eval_episodes": 30, "eval": {"rms_pitch": 3e-3, "return": -50.0}},
             {"round": 3, "eval_episodes": 30, "eval": {"rms_pitch": 2e-3, "return": -60.0}}]
    p = tmp_path / "progress.json"
    p.write_text("".join(json.dumps(x) + "\n" for x in lines))
    assert _best_score(p, "rms_pitch", 30) == 2e-3 and _best_score(p, "return", 30) == -50.0
    assert _best_score(p, "rms_pitch", 5) == 1e-3 and _best_score(p, "rms_pitch", 10) is None


@pytest.mark.slow
def test_an_episode_is_the_same_whichever_worker_collects_it():
    from agents.imitation.collect import collect, collect_parallel
    kw = {"horizon": 20, "reset_iterations": 5}
    seeds = [11, 12, 13]
    one = collect("BalArmRandom-v0", seeds, 1.0, (0, 0), None, None, kw, 30, log=lambda s: None, noise=0.2)
    two = collect_parallel(2, "BalArmRandom-v0", seeds, 1.0, (0, 0), None, None, None, kw, 30, "mpc-oracle", 0.2)
    assert np.array_equal(one[0], two[0]) and np.array_equal(one[1], two[1]) and one[2] == two[2]
    clean = collect("BalArmRandom-v0", seeds[:1], 1.0, (0, 0), None, None, kw, 30, log=lambda s: None)
    assert not np.array_equal(clean[0], one[0][:30])        # the noise moved the states (labels stay clean)


@pytest.mark.slow
def test_learning_curve_is_drawn_from_the_rounds_progress(tmp_path, monkeypatch, capsys):
    from agents.imitation.distill import main
    from agents.imitation.rundir import plot_progress
    lines = [{"round": k, "labels": 1000 * (k + 1), "wall_s": 60.0 * (k + 1), "eval_episodes": 5,
              "eval": {"return": -100.0 / (k + 1), "rms_pitch": 1e-3 / (k + 1)}} for k in range(3)]
    (tmp_path / "progress.json").write_text("".join(json.dumps(x) + "\n" for x in lines))
    (tmp_path / "reference.json").write_text(json.dumps({"pi-hydraulic": {"return": -150.0, "rms_pitch": 8e-4},
                                                          "mpc-oracle": {"return": -60.0, "rms_pitch": 4e-4}}))
    out = plot_progress(tmp_path)
    assert out == tmp_path / "learning_curve.png" and out.stat().st_size > 10_000
    # a resumed run scored on more episodes is a second series; an ensemble's score one more point
    with (tmp_path / "progress.json").open("a") as fh:
        fh.write(json.dumps({"round": 3, "labels": 4000, "wall_s": 240.0, "eval_episodes": 30,
                             "eval": {"return": -30.0, "rms_pitch": 3e-4}}) + "\n")
    from matplotlib.figure import Figure
    figs, save = [], Figure.savefig
    monkeypatch.setattr(Figure, "savefig", lambda self, *a, **k: (figs.append(self), save(self, *a, **k))[1])
    plot_progress(tmp_path, extra={"label": "ensemble of 3", "labels": 4000, "wall_s": 300.0,
                                   "eval": {"return": -20.0, "rms_pitch": 2e-4}}, title="t")
    labels = figs[0].axes[0].get_legend_handles_labels()[1]
    assert labels[:3] == ["student after each round (5 episodes)", "student after each round (30 episodes)",
                          "ensemble of 3"], labels
    out.unlink()
    assert main(["--out", str(tmp_path), "--plot-only"]) == 0 and out.exists()
    assert main(["--out", str(tmp_path / "empty"), "--plot-only"]) == 2    # one line on stderr, no traceback
    assert "no progress.json" in capsys.readouterr().err


@pytest.mark.slow
def test_diagnose_swaps_one_action_component_between_student_and_teacher(tmp_path):
    from agents.imitation.diagnose import Hybrid, diagnose, main
    from agents.policy import load_policy
    from balarm_env.evaluation import evaluate
    from baselines import make_controller
    student, kw = "agents/trained/BalArmRandom-v0/dagger_ensemble", {"horizon": 20, "reset_iterations": 5}
    cap = {"max_episode_steps": 150}   # the mechanism, not a score: 1.5 s episodes (past the 1 s of the metric)
    rows = diagnose(student, "BalArmRandom-v0", 1, 600_000, kw, cap)
    by = {r["policy"]: r for r in rows}
    ek = {"observe_action": True, **cap}
    alone = evaluate(make_controller("mpc-oracle", "BalArmRandom-v0", **kw), "BalArmRandom-v0", 1, 600_000, ek)
    assert by["teacher (mpc-oracle)"]["per_episode_rms_pitch"] == [alone["per_episode"][0]["rms_pitch"]]
    stu = evaluate(load_policy(student), "BalArmRandom-v0", 1, 600_000, cap)
    assert by["student"]["per_episode_rms_pitch"] == [stu["per_episode"][0]["rms_pitch"]]
    for hybrid in ("student torque, teacher valve", "teacher torque, student valve"):
        v = by[hybrid]["rms_pitch"]
        assert v not in (by["student"]["rms_pitch"], by["teacher (mpc-oracle)"]["rms_pitch"]), hybrid
    # the hybrid's executed action: the teacher's component where asked, the student's elsewhere
    import gymnasium as gym
    env = gym.make("BalArmRandom-v0", observe_action=True)
    s = load_policy(student)
    h = Hybrid(s, make_controller("mpc-oracle", "BalArmRandom-v0", **kw), (1,))
    h.bind(env)
    twin = make_controller("mpc-oracle", "BalArmRandom-v0", **kw)   # a second teacher on the same env
    twin.bind(env)
    obs, _ = env.reset(seed=3)
    t_state = None
    for k in range(5):   # the student's torque, the teacher's valve, on the states the hybrid itself reaches
        start = np.array([k == 0])
        a, _ = h.predict(obs, episode_start=start)
        a_t, t_state = twin.predict(obs, state=t_state, episode_start=start)
        assert a.shape == (2,) and a[0] == np.float32(s.predict(obs)[0][0])
        assert a[1] == np.float32(np.asarray(a_t).reshape(-1)[1]) and a[0] != np.float32(a_t[0]), (k, a, a_t)
        obs, *_ = env.step(a)
    out = tmp_path / "d.json"
    assert main([student, "--episodes", "1", "--teacher-kwargs", json.dumps(kw), "--env-kwargs", json.dumps(cap),
                 "--json", str(out)]) == 0
    assert json.loads(out.read_text()) == rows         # the command's rows are the function's


def _children(pid: int) -> list[int]:
    from pathlib import Path
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:           # it exited meanwhile
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _running(pid: int) -> bool:
    """The process exists and is not a zombie (one left unreaped by a container's init counts as gone)."""
    from pathlib import Path
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _is_spawned_worker(pid: int) -> bool:
    from pathlib import Path
    try:
        return b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


@pytest.mark.slow
def test_collecting_workers_exit_when_the_distill_process_is_killed(tmp_path):
    """A SIGTERM to the distill process alone (a scheduler's) must not leave its spawned workers running."""
    import os
    import signal
    import subprocess
    import sys
    import threading
    import time
    from pathlib import Path

    import pytest
    if not Path("/proc/self/stat").exists():
        pytest.skip("reads the process table from /proc")
    root = ROOT
    args = [a for a in TINY if a != "--max-steps" and a != "40"]
    args[args.index("--bc-episodes") + 1] = "40"           # a round 0 that outlasts the test
    p = subprocess.Popen([sys.executable, "-m", "agents.cli", "distill", *args, "--rounds", "1", "--workers", "2",
                          "--out", str(tmp_path / "run")], cwd=root, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(p.stdout), daemon=True).start()
    workers: list[int] = []
    try:
        deadline = time.time() + 120
        while time.time() < deadline and p.poll() is None:
            # wait until both spawned workers exist (the test kills the parent while they start up)
            kids = _children(p.pid)
            if sum(map(_is_spawned_worker, kids)) == 2:
                workers = kids           # the two workers and multiprocessing's resource tracker
                break
            time.sleep(0.1)
        assert workers, f"the two workers never appeared:\n{''.join(lines)[-3000:]}"
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=60)
        deadline = time.time() + 30
        while time.time() < deadline and any(map(_running, workers)):
            time.sleep(0.1)
        alive = [w for w in workers if _running(w)]
        assert not alive, f"workers {alive} outlived the distill process:\n{''.join(lines)[-3000:]}"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        for w in [w for w in workers + _children(p.pid) if _running(w)]:   # orphans of a failed run
            try:
                os.kill(w, signal.SIGKILL)
            except OSError:
                pass

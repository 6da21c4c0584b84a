"""The project's commands run, and what they report holds by an independent route: `balarm bench`,
`balarm tune-baselines`, `balarm reproduce --sensitivity --record-gains`, the demo (``make demo``) and
``agents.compare_figure``. Heavy defaults are shrunk (grids, episodes) but the code paths are the commands'.
"""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import independent as ind
from conftest import ROOT


@pytest.mark.slow
def test_bench_quick_writes_its_numbers(tmp_path):
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "-m", "agents.cli", "bench", "--quick", "--json", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    for key in ("compile_cold_s", "import_cached_s", "single_step_us", "kernel_us_per_env_step"):
        assert np.isfinite(res[key]) and res[key] > 0, key
    assert all(v > 0 for v in res["vector_env_steps_per_s"].values())
    assert res["import_cached_s"] < res["compile_cold_s"]          # the warm cache is what makes start-up fast
    assert "env-steps/s" in r.stdout and f"wrote {out}" in r.stdout
    # the ratios to Gymnasium's references, measured in the same process, and the commit they belong to
    for key in ("vector_over_cartpole_vector", "single_over_pendulum"):
        ratio = res["ratios"][key]
        assert ratio["low"] <= ratio["ratio"] <= ratio["high"] and ratio["subject_s"] > 0 < ratio["reference_s"]
        assert abs(ratio["subject_s"] / ratio["reference_s"] / ratio["ratio"] - 1) < 1.0   # a ratio of these times
    assert res["commit"] and f"commit {res['commit']}" in r.stdout
    assert "/ `CartPoleVectorEnv` (N = 1024)" in r.stdout and "Pendulum-v1" in r.stdout


def test_tune_baselines_writes_the_best_of_its_grid(tmp_path, monkeypatch):
    """A 2 x 2 grid of the passive arm's gains: the written choice is the combination whose RMS pitch, scored
    here by the plain single-env harness (not the sweep's vector batch), is lowest over the same tasks."""
    from balarm_env.evaluation import evaluate
    from baselines import make_controller
    from baselines import tune as T
    grid = {"kp": [400.0, 3200.0], "kd": [40.0, 320.0]}
    monkeypatch.setitem(T.GRIDS, "passive", grid)
    out = tmp_path / "gains.json"
    out.write_text(json.dumps({"other": {"gains": {"x": 1.0}}}))
    assert T.main(["--controllers", "passive", "--n-random", "1", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["other"] == {"gains": {"x": 1.0}}                      # other entries are kept
    entry = data["passive"]
    assert entry["combinations"] == 4 and entry["grid"] == grid
    scores = {}
    for kp in grid["kp"]:
        for kd in grid["kd"]:
            pol = make_controller("passive", "BalArm-v0", kp=kp, kd=kd)
            paper = evaluate(pol, "BalArm-v0", 1, 0)["per_episode"][0]
            rand = evaluate(pol, "BalArmRandom-v0", 1, T.SEED0)["per_episode"][0]
            assert paper["failures"] == rand["failures"] == 0
            scores[(kp, kd)] = (paper["rms_pitch"] + rand["rms_pitch"]) / 2
    best = min(scores, key=scores.get)
    assert (entry["gains"]["kp"], entry["gains"]["kd"]) == best, scores
    assert entry["objective"] == pytest.approx(scores[best], rel=1e-9)


def test_record_gains_writes_the_criterions_choice(tmp_path, monkeypatch):
    """`reproduce --sensitivity --record-gains` on a small grid: the gains file (a copy) gets the choice that
    the criterion makes from sensitivity.json's own numbers; its other entries, and the real file, stay."""
    import baselines
    from baselines import reproduce as R
    from baselines import sensitivity as S
    real = baselines.GAINS_FILE.read_bytes()
    copy = tmp_path / "gains.json"
    copy.write_bytes(real)
    monkeypatch.setattr(R, "GAINS_FILE", copy)
    monkeypatch.setattr(baselines, "GAINS_FILE", copy)
    tuned = baselines.tuned_gains("pi-fixed")             # its figures mark this anchor: the grid holds it
    small = {"kp": sorted({100.0, tuned["kp"]}), "kd": sorted({20.0, tuned["kd"]}), "kp_t": [tuned["kp_t"]],
             "ki_t": [tuned["ki_t"]]}
    full_sweep = S.sweep
    monkeypatch.setattr(S, "sweep", lambda grid=None, deadbands=None, cutoffs=(0.5,):
                        full_sweep(small, deadbands=[0.5, 1.0], cutoffs=(0.5,)))
    with pytest.raises(SystemExit):
        R.main(["--record-gains", "--out", str(tmp_path / "x")])       # needs --sensitivity
    R.sensitivity(tmp_path, record=True)
    res = json.loads((tmp_path / "sensitivity.json").read_text())
    fixed = res["fixed"]
    ok = [i for i in range(len(fixed["settle_s"])) if not fixed["failures"][i]]
    # the criterion (baselines/sensitivity.py CRITERION): the shortest settling time, ties by RMS pitch
    want = min(ok, key=lambda i: (fixed["settle_s"][i], fixed["rms_pitch"][i]))
    gains = {k: res["pi"][k][want] for k in ("kp", "kd", "kp_t", "ki_t")}
    data = json.loads(copy.read_text())
    entry = data[R.SAME_GAIN]
    assert {k: entry["gains"][k] for k in gains} == gains
    assert entry["gains"]["deadband"] == R.SETTLE_THRESHOLD
    assert entry["command"] == "balarm reproduce --sensitivity --record-gains"
    assert baselines.tuned_gains(R.SAME_GAIN) == entry["gains"]        # what the controllers then read
    before = json.loads(real)
    assert {k: v for k, v in data.items() if k != R.SAME_GAIN} == {k: v for k, v in before.items()
                                                                    if k != R.SAME_GAIN}
    assert (ROOT / "baselines/gains.json").read_bytes() == real                  # the real file is untouched
    assert all((tmp_path / f).stat().st_size > 1000 for f in ("sensitivity.png", "sensitivity_map.png"))


def test_demo_check_values_and_held_arm_figure(tmp_path, capsys):
    """``make demo``'s first part: its check values are the arms' gravity moments on a level base computed
    here from the bodies' positions (tests/independent.py), and the model page's table (docs/model.md, which the
    install page includes) quotes them."""
    from agents.demo import check_values, main
    from balarm_env.physics import Params, paper_scenario
    assert main(["--out", str(tmp_path), "--held-arm-only"]) == 0
    assert (tmp_path / "held_arm.png").stat().st_size > 10_000
    assert "the model's check values" in capsys.readouterr().out
    sc = paper_scenario()
    main_m, comp_m, _ = ind.level_base_moments(Params(), *sc.plan.starts, sc.q3_start, sc.fluid_start)
    cv = check_values()
    # the demo's convention is the opposite sign of m g x (its main arm moment is negative, docs/model.md: -23.50)
    assert cv["main_arm_moment_Nm"] == pytest.approx(-float(main_m), rel=1e-9)
    assert cv["comp_arm_moment_Nm"] == pytest.approx(-float(comp_m), rel=1e-9)
    assert cv["net_moment_Nm"] == pytest.approx(-float(main_m + comp_m), rel=1e-9)
    page = (ROOT / "docs" / "model.md").read_text()
    table = page.split("<!-- check-values-start -->", 1)[1].split("<!-- check-values-end -->", 1)[0]
    assert f"| {cv['main_arm_moment_Nm']:.2f} N·m |".replace("-", "−") in table
    assert f"| +{cv['comp_arm_moment_Nm']:.2f} N·m |" in table


@pytest.mark.slow
def test_the_whole_demo_runs_and_its_figure_says_what_its_numbers_say(tmp_path, capsys):
    """The demo in-process on one episode per id (the mechanism; its defaults only add episodes), and its bar
    chart's labels: each a finite ratio to pi-hydraulic's RMS pitch, from the numbers in benchmark.json (the
    demo runs no MPC, so no floor: the labels once read "nan×")."""
    import math

    from agents.benchmark import bar_labels
    from agents.demo import main
    assert main(["--out", str(tmp_path), "--random-episodes", "1", "--rough-episodes", "1",
                 "--mpc-episodes", "0"]) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "held_arm.png").exists() and (tmp_path / "reproduce" / "table2.json").exists()
    assert "mpc-oracle" in out and "[4/4]" in out and "done in" in out
    bench = tmp_path / "demo_benchmark"
    assert (bench / "benchmark.png").stat().st_size > 10_000
    results = json.loads((bench / "benchmark.json").read_text())
    assert {r["env"] for r in results} == {"BalArm-v0", "BalArmRandom-v0", "BalArmRough-v0"}
    shipped = {r["policy"].split(" (")[0] for r in results if "(agents/trained/" in r["policy"]}
    assert shipped == {"dagger_mpc", "dagger_ensemble", "dagger_rough"}       # every shipped agent, Rough's too
    text = bar_labels(results)
    for env, t in text.items():
        assert t["title"].startswith(f"{env}, 1 held-out seed (") and "mpc-oracle" not in t["title"], t["title"]
        ref = next(r for r in results if r["env"] == env and r["policy"] == "pi-hydraulic")
        for r in (r for r in results if r["env"] == env):
            q = r["aggregate"]["rms_pitch"]["mean"] / ref["aggregate"]["rms_pitch"]["mean"]
            assert math.isfinite(q) and text[env]["labels"][r["policy"]] == f"{q:.2f}×", (env, r["policy"])
    # the result page's sections (benchmark_page.md): one per id, each row's RMS pitch the json's, in mrad
    from agents.benchmark import _num, _short
    page = (bench / "benchmark_page.md").read_text()
    assert [ln.split("`")[1] for ln in page.splitlines() if ln.startswith("## ")] == list(text)
    for r in results:
        section = page.split(f"## `{r['env']}`")[1].splitlines()
        row = next(ln for ln in section if ln.startswith(f"| {_short(r['policy'])} |"))
        assert row.split(" | ")[2] == _num(1e3 * r["aggregate"]["rms_pitch"]["mean"]), (row, r["policy"])


def test_compare_figure_draws_its_policies(tmp_path):
    import matplotlib.image as mpimg

    from agents.compare_figure import main
    out = tmp_path / "cmp.png"
    assert main(["--seed", "0", "--policies", "passive", "pi-hydraulic", "--out", str(out)]) == 0
    img = mpimg.imread(out)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
    assert img[..., :3].std() > 0.05            # not a blank canvas


def test_the_commands_leave_out_the_v0_notice_whatever_the_import_order():
    """``import agents`` before gymnasium: gymnasium.logger's own "once" filter, put in front at its import, must not
    bring back the "out of date" notice the commands leave out (it did: the filter was installed first)."""
    code = ("import warnings; warnings.simplefilter('default'); import agents; import gymnasium as gym; "
            "import balarm_env; gym.make('BalArm-v0').close(); print('made')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0 and "made" in r.stdout, r.stderr[-3000:]
    assert "out of date" not in r.stderr, r.stderr[-3000:]


def _git_checkout() -> bool:
    return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True).returncode == 0


@pytest.mark.skipif(not _git_checkout(), reason="balarm bench --against reads commits from git")
def test_bench_against_loads_another_commits_tree_beside_this_one(tmp_path):
    """The other tree is HEAD's balarm_env under another name (no 'balarm_env' left in its sources), its ids
    registered with the prefix and pointing into it; this tree's ids stay this tree's. (Import only: timing
    it would compile a second kernel.)"""
    import re

    from balarm_env.bench_ab import materialise
    name = materialise("HEAD", tmp_path / "a")
    sources = list((tmp_path / "a" / name).rglob("*.py"))
    assert len(sources) > 20 and not [p for p in sources if re.search(r"\bbalarm_env\b", p.read_text())]
    code = ("import gymnasium as gym; from pathlib import Path; from balarm_env.bench_ab import load; "
            f"n = load('HEAD', Path({str(tmp_path / 'b')!r})); import balarm_env; "
            "print(n, gym.spec('ABBalArm-v0').entry_point, gym.spec('ABBalArm-v0').vector_entry_point, "
            "gym.spec('BalArm-v0').entry_point)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    n, entry, vector, ours = out.stdout.split()[-4:]
    assert n == "balarm_ab_HEAD" and entry.startswith(f"{n}.envs.") and vector.startswith(f"{n}.envs.")
    assert ours.startswith("balarm_env.envs.")


def test_bench_against_a_commit_git_cannot_give_is_one_line(capsys):
    from balarm_env.bench import main
    with pytest.raises(SystemExit) as e:
        main(["--against", "no-such-commit-xyz"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and "no-such-commit-xyz" in err and "git log" in err

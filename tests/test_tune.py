"""Hyperparameter sweeps: two `balarm tune` workers on one PostgreSQL study, storage errors, rl-zoo3's path."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

import pg_server

TUNE = [sys.executable, "-m", "agents.cli", "tune", "--algo", "sac", "--env", "BalArm-v0",
        "--timesteps", "300", "--eval-freq", "150", "--eval-episodes", "1"]


@pytest.fixture(scope="module")
def pg_url():
    if not pg_server.available():
        if os.environ.get("CI"):
            pytest.fail("PostgreSQL binaries not found; .ci/run installs the postgresql package")
        pytest.skip("PostgreSQL is not installed (apt-get install postgresql)")
    server = pg_server.Server()
    url = server.start()        # raises with the server's log, and cleans up, when it fails
    try:
        yield url
    finally:
        server.stop()


@pytest.mark.slow
def test_a_failed_pg_start_raises_with_the_log_and_cleans_up(monkeypatch):
    """createdb that always fails: start() raises with the server's log, stops the server, removes its dir."""
    if not pg_server.available():
        pytest.skip("PostgreSQL is not installed (apt-get install postgresql)")
    real = pg_server._binary
    monkeypatch.setattr(pg_server, "_binary", lambda name: "false" if name == "createdb" else real(name))
    monkeypatch.setattr(pg_server.time, "sleep", lambda s: None)
    server = pg_server.Server()
    with pytest.raises(RuntimeError, match=r"(?s)createdb failed 50 times.*server log:"):
        server.start()
    assert not os.path.exists(server.dir)
    deadline = time.time() + 30            # no server left listening on its port
    while time.time() < deadline:
        import socket
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", server.port)) != 0:
                break
        time.sleep(0.2)
    else:
        raise AssertionError(f"a server still listens on port {server.port}")


def _trials(url, study):
    import optuna
    return optuna.load_study(study_name=study, storage=url).get_trials(deepcopy=False)


def _kill_b_mid_trial(a, b, both_running, running, timeout):
    """Watch the study (an event the test can see) until ``both_running(running())``, then SIGKILL worker b."""
    deadline = time.time() + timeout
    while time.time() < deadline and a.poll() is None:
        if both_running(running()):
            b.send_signal(signal.SIGKILL)
            b.wait()
            return
        time.sleep(0.2)
    raise AssertionError("never saw both workers running a trial")


def _reap(*procs):
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.mark.slow
def test_two_workers_share_a_postgres_study_and_survive_a_kill(pg_url, tmp_path):
    import optuna
    from optuna.trial import TrialState
    env = dict(os.environ, BALARM_TUNE_HEARTBEAT_S="1")
    study = "two-workers"
    out = tmp_path / "best.yml"
    common = [*TUNE, "--storage", pg_url, "--study", study, "--out", str(out)]
    # the test's own storage first: its tables then exist before the test polls (the two workers still
    # race each other to create the study, which `balarm tune` retries)
    optuna.storages.RDBStorage(pg_url)
    a = subprocess.Popen([*common, "--trials", "6"], env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    b = subprocess.Popen([*common, "--trials", "6"], env=env, cwd=tmp_path, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    # kill worker b in the middle of a trial: wait until two trials run at once, then SIGKILL b
    try:
        def running():
            try:
                return [t for t in _trials(pg_url, study) if t.state == TrialState.RUNNING]
            except KeyError:        # the study is not created yet
                return []
        _kill_b_mid_trial(a, b, lambda rs: len(rs) >= 2 and any(t.number >= 1 for t in rs), running, 120)
        output, _ = a.communicate(timeout=300)
    finally:
        _reap(a, b)
    assert a.returncode == 0, output
    trials = _trials(pg_url, study)
    numbers = [t.number for t in trials]
    assert len(numbers) == len(set(numbers))                        # every trial recorded once
    states = [t.state for t in trials]
    assert TrialState.RUNNING not in states, states                 # the killed trial did not stay running
    assert TrialState.FAIL in states                                # it was marked failed ...
    retried = [t for t in trials if t.system_attrs.get("failed_trial") is not None]
    assert retried, "the stale trial was not retried"               # ... and retried by the live worker
    assert sum(s in (TrialState.COMPLETE, TrialState.PRUNED) for s in states) >= 6  # worker a ran all 6
    assert out.exists() and "BalArm-v0:" in out.read_text()
    best = optuna.load_study(study_name=study, storage=pg_url).best_trial
    assert f"trial {best.number}" in out.read_text()


def test_sqlite_is_refused_with_alternatives(tmp_path):
    r = subprocess.run([*TUNE, "--storage", f"sqlite:///{tmp_path}/o.db", "--study", "x", "--trials", "1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "SQLite" in r.stderr and "journal:" in r.stderr and "postgresql://" in r.stderr


def test_unreachable_storage_gives_clear_error():
    r = subprocess.run([*TUNE, "--storage", "postgresql://u:secret@127.0.0.1:1/db", "--study", "x", "--trials", "1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "cannot open the storage" in r.stderr and "server running" in r.stderr
    assert "secret" not in r.stderr                                   # the password is not printed


@pytest.mark.slow
def test_journal_storage_single_machine_and_its_best_yml_trains(tmp_path):
    """Two trials on a journal file; the best-trial yml it writes is what `balarm train --hyperparams` reads."""
    import yaml
    log = tmp_path / "optuna.log"
    best_yml = tmp_path / "best.yml"
    r = subprocess.run([*TUNE, "--storage", f"journal:{log}", "--study", "j", "--trials", "2", "--out",
                        str(best_yml)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert log.exists() and best_yml.exists()
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend
    st = optuna.load_study(study_name="j", storage=JournalStorage(JournalFileBackend(str(log))))
    assert len(st.trials) == 2
    best = yaml.safe_load(best_yml.read_text())
    assert set(best) == {"BalArm-v0"}
    p = st.best_trial.params                    # what Optuna stored for the best trial
    hp = best["BalArm-v0"]
    for name in ("learning_rate", "gamma", "batch_size", "tau"):
        assert hp[name] == p[name], name
    assert f"net_arch=[{p['net_width']}, {p['net_width']}]" in hp["policy_kwargs"]
    # ... and a training run started from the file uses exactly its hyperparameters
    run = tmp_path / "from_best"
    r = subprocess.run([sys.executable, "-m", "agents.train", "--algo", "sac", "--env", "BalArm-v0",
                        "--hyperparams", str(best_yml), "--timesteps", "120", "--eval-freq", "100000",
                        "--out", str(run), "--no-progress"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    config = yaml.safe_load((run / "config.yml").read_text())
    assert config["hyperparams"] == hp
    from stable_baselines3 import SAC
    model = SAC.load(run / "model.zip", device="cpu")      # the trained model carries the trial's values
    assert (model.gamma, model.batch_size, model.tau) == (p["gamma"], p["batch_size"], p["tau"])
    assert model.lr_schedule(1.0) == pytest.approx(p["learning_rate"])
    assert model.policy.net_arch == [p["net_width"]] * 2


@pytest.mark.slow
def test_rl_zoo3_optimize_with_storage(tmp_path):
    log = tmp_path / "zoo.log"
    cmd = [sys.executable, "-m", "rl_zoo3.train", "--algo", "sac", "--env", "BalArm-v0", "--gym-packages",
           "balarm_env", "--conf-file", os.path.abspath("agents/hyperparams/sac.yml"), "-optimize",
           "--n-trials", "1", "--n-timesteps", "300", "--n-evaluations", "1", "--eval-episodes", "1",
           "--storage", str(log), "--study-name", "zoo", "--no-optim-plots", "-f", str(tmp_path / "logs"),
           "--n-startup-trials", "1", "--sampler", "random", "--pruner", "none", "--seed", "0"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    assert log.exists() and log.stat().st_size > 0


@pytest.mark.slow
def test_two_workers_share_a_journal_and_survive_a_kill(tmp_path):
    """A journal file has no heartbeats: the live worker fails and retries the dead worker's trial."""
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend
    from optuna.trial import TrialState
    log = tmp_path / "optuna.log"
    study = "journal-two"
    out = tmp_path / "best.yml"
    common = [*TUNE, "--storage", f"journal:{log}", "--study", study, "--out", str(out)]
    a = subprocess.Popen([*common, "--trials", "6"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    b = subprocess.Popen([*common, "--trials", "6"], cwd=tmp_path, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)

    def trials():
        if not log.exists():
            return []
        try:
            return optuna.load_study(study_name=study, storage=JournalStorage(JournalFileBackend(str(log)))).trials
        except KeyError:        # the study is not created yet
            return []

    try:
        def running():
            return [t for t in trials() if t.state == TrialState.RUNNING and "worker" in t.user_attrs]
        _kill_b_mid_trial(a, b, lambda rs: len(rs) >= 2 and any(t.user_attrs["worker"]["pid"] == b.pid for t in rs),
                          running, 180)
        output, _ = a.communicate(timeout=600)
    finally:
        _reap(a, b)
    assert a.returncode == 0, output
    assert "its worker (pid" in output and "queued for a retry" in output, output
    final = trials()
    numbers = [t.number for t in final]
    assert len(numbers) == len(set(numbers))
    states = [t.state for t in final]
    assert TrialState.RUNNING not in states, states
    assert TrialState.FAIL in states
    assert any(t.system_attrs.get("failed_trial") is not None for t in final), "the stale trial was not retried"


def test_journal_path_that_is_a_directory_is_refused(tmp_path):
    r = subprocess.run([*TUNE, "--storage", f"journal:{tmp_path}", "--study", "x", "--trials", "1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "is a directory" in lines[0] and "optuna.log" in lines[0], r.stderr

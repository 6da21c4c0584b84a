"""Hyperparameter sweeps: two `balarm tune` workers on one PostgreSQL study, storage errors, rl-zoo3's path."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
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
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend
    from optuna.trial import TrialState
    study = optuna.load_study(study_name="zoo", storage=JournalStorage(JournalFileBackend(str(log))))
    states = [t.state for t in study.trials]
    assert TrialState.COMPLETE in states, (states, r.stdout[-2000:], r.stderr[-3000:])   # a trial ran to its end
    assert study.best_trial.value is not None and np.isfinite(study.best_trial.value)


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


# ---------------- the storage password: hidden wherever a URL is printed, and given apart from it ----------------

# the passwords, and one with every character a URL gives a meaning to (its pieces long enough to find)
PASSWORDS = ["Sec?ret12", "Zq@9:x/Y#%s?k&Secr3t", "Qx7@Hu9:Lm3/Vb8?Kd2#Rt5&Wz4%Np6"]
HOST = "@127.0.0.1:1/optuna"          # port 1: nothing listens there, a connection is refused at once


def _leaks(pw, text):
    """The pieces of password ``pw`` (between the characters a URL gives a meaning to) that ``text`` shows."""
    import re
    from urllib.parse import quote
    pieces = [p for p in re.split(r"[@:/?#&%]", pw) if len(p) >= 3]
    return [p for p in [pw, quote(pw, safe=""), *pieces] if p in text]


def _one_line(capsys):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("encoded", [False, True], ids=["raw", "percent-encoded"])
@pytest.mark.parametrize("pw", PASSWORDS)
def test_the_storage_password_is_never_printed(pw, encoded, capsys):
    """Redacted with SQLAlchemy's own parse of the URL (what the storage connects with); where that does not
    read the URL as written (a raw '@', or a port that is no number), everything up to the last '@' is hidden."""
    from urllib.parse import quote

    from agents import tune
    url = f"postgresql://tuner:{quote(pw, safe='') if encoded else pw}{HOST}"
    shown = tune._redact(url)
    assert not _leaks(pw, shown) and shown.endswith(HOST), shown
    if encoded or "@" not in pw:    # SQLAlchemy reads it as meant: only the password is hidden
        assert shown == f"postgresql://tuner:***{HOST}"
    assert tune.main(["--storage", url, "--study", "x", "--trials", "1"]) == 2
    err = _one_line(capsys)
    assert "cannot open the storage" in err and shown in err and not _leaks(pw, err), err


@pytest.mark.parametrize("url", ["postgresql://tuner@127.0.0.1:1/optuna", "postgresql://127.0.0.1:1/optuna",
                                 "sqlite:////tmp/optuna.db", "journal:/tmp/optuna.log", "runs/optuna.log"])
def test_a_url_without_a_password_is_shown_as_it_is(url):
    from agents import tune
    assert tune._redact(url) == url


def test_a_refused_sqlite_url_is_shown_without_its_password(capsys):
    from agents import tune
    assert tune.main(["--storage", "sqlite:///o.db", "--study", "x"]) == 2
    assert "SQLite storage (sqlite:///o.db) is refused" in _one_line(capsys)


@pytest.fixture
def seen_urls(monkeypatch):
    """The URLs `balarm tune` hands to Optuna's RDBStorage (which then fails, as an unreachable server does)."""
    import optuna
    seen = []

    def fake(url, **kwargs):
        seen.append(url)
        raise RuntimeError("connection refused")
    monkeypatch.setattr(optuna.storages, "RDBStorage", fake)
    monkeypatch.delenv("BALARM_STORAGE_PASSWORD", raising=False)
    return seen


@pytest.mark.parametrize("how", ["file", "env"])
def test_the_password_can_come_from_a_file_or_the_environment(how, seen_urls, tmp_path, monkeypatch, capsys):
    from sqlalchemy.engine import make_url

    from agents import tune
    pw = PASSWORDS[1]
    args = ["--storage", f"postgresql://tuner{HOST}", "--study", "x", "--trials", "1"]
    if how == "file":
        f = tmp_path / "db-password"
        f.write_text(pw + "\n")             # (the first line; its newline is not part of the password)
        f.chmod(0o600)
        args += ["--storage-password-file", str(f)]
    else:
        monkeypatch.setenv("BALARM_STORAGE_PASSWORD", pw)
    assert tune.main(args) == 2
    (url,) = seen_urls
    assert make_url(url).password == pw and make_url(url).host == "127.0.0.1"   # SQLAlchemy reads it back whole
    err = _one_line(capsys)
    assert f"postgresql://tuner:***{HOST}" in err and not _leaks(pw, err), err


NO_PW = f"postgresql://tuner{HOST}"


@pytest.mark.parametrize("storage, extra, env, message", [
    (NO_PW, ["--storage-password-file", "{f}"], "env-pw", "given twice"),
    ("postgresql://tuner:inurl@h/db", ["--storage-password-file", "{f}"], None, "already holds a password"),
    ("postgresql://tuner:inurl@h/db", [], "env-pw", "already holds a password"),
    ("journal:{d}/o.log", ["--storage-password-file", "{f}"], None, "is for a database URL"),
    (NO_PW, ["--storage-password-file", "{d}/missing"], None, "cannot read the storage password file"),
])
def test_a_password_given_twice_or_where_it_does_not_apply_is_refused(storage, extra, env, message, seen_urls,
                                                                    tmp_path, monkeypatch, capsys):
    from agents import tune
    f = tmp_path / "pw"
    f.write_text("from-file\n")
    if env:
        monkeypatch.setenv("BALARM_STORAGE_PASSWORD", env)
    args = [a.format(f=f, d=tmp_path) for a in ["--storage", storage, "--study", "x", *extra]]
    assert tune.main(args) == 2 and not seen_urls
    err = _one_line(capsys)
    assert message in err and "inurl" not in err and "from-file" not in err, err


def test_a_journal_ignores_the_password_variable(monkeypatch):
    from agents import tune
    assert tune.storage_password("journal:o.log", None, {"BALARM_STORAGE_PASSWORD": "x"}) is None


def test_the_help_tells_how_to_keep_the_password_out_of_ps(capsys):
    from agents import tune
    with pytest.raises(SystemExit):
        tune.main(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--storage-password-file" in out and "$BALARM_STORAGE_PASSWORD" in out and "ps" in out


# ---------------- a storage lost during the sweep: one line ----------------

class _Lost:
    """A storage that starts failing as a lost PostgreSQL server does, from its ``after``-th call of ``method``."""

    def __init__(self, storage, method, after):
        self.calls = 0
        real = getattr(storage, method)

        def failing(*a, **k):
            self.calls += 1
            if self.calls > after:
                import optuna
                from sqlalchemy.exc import OperationalError
                try:
                    raise OperationalError("UPDATE trials SET ...", {}, Exception(
                        "server closed the connection unexpectedly"))
                except OperationalError as e:     # as Optuna's RDBStorage wraps it
                    raise optuna.exceptions.StorageInternalError("An exception is raised during the commit.") from e
            return real(*a, **k)
        setattr(storage, method, failing)


@pytest.mark.parametrize("how", ["sqlite-file-gone", "create_new_trial", "set_trial_intermediate_value"])
def test_a_storage_lost_mid_sweep_is_one_line(how, tmp_path, monkeypatch, capsys):
    """In-process, on a budget of milliseconds: a trivial objective instead of training. The storage fails
    after two trials: an SQLite file (Optuna's RDBStorage, heartbeats on, as with PostgreSQL) replaced by a
    directory, or a storage whose writes raise what a lost server raises, in Optuna's own bookkeeping or
    inside a trial (its report of an evaluation)."""
    import logging
    import warnings

    import optuna
    from optuna.storages import JournalStorage, RDBStorage
    from optuna.storages.journal import JournalFileBackend

    from agents import tune
    db = tmp_path / "o.db"
    if how == "sqlite-file-gone":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")     # (heartbeats are experimental in Optuna)
            storage = RDBStorage(f"sqlite:///{db}", heartbeat_interval=1, grace_period=3)
    else:
        storage = JournalStorage(JournalFileBackend(str(tmp_path / "o.log")))
        _Lost(storage, how, 2)

    def objective_factory(args, base):
        def objective(trial):
            x = trial.suggest_float("x", 0.0, 1.0)
            if how == "sqlite-file-gone" and trial.number == 2:
                storage.engine.dispose()
                db.rename(tmp_path / "o.db.gone")
                db.mkdir()
            trial.report(x, 1)
            return x
        return objective
    monkeypatch.setattr(tune, "make_storage", lambda url, password=None: storage)
    monkeypatch.setattr(tune, "objective_factory", objective_factory)
    for h in logging.getLogger("optuna").handlers:      # Optuna's log (a failed trial's traceback) into capsys
        if type(h) is logging.StreamHandler:            # (its own handler, not pytest's)
            monkeypatch.setattr(h, "stream", sys.stderr)
    verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.WARNING)   # (not the line of each finished trial)
    try:
        rc = tune.main(["--storage", f"postgresql://tuner:Sec?ret12{HOST}", "--study", "s", "--trials", "5",
                        "--out", str(tmp_path / "best.yml")])
    finally:
        optuna.logging.set_verbosity(verbosity)
    err = _one_line(capsys)
    assert rc == 1, err
    assert f"lost the storage postgresql://tuner:***{HOST}" in err and "OperationalError" in err, err
    assert ("unable to open database file" if how == "sqlite-file-gone" else "server closed the connection") in err
    assert not _leaks("Sec?ret12", err) and "Traceback" not in err

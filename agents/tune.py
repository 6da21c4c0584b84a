"""``balarm tune``: Optuna hyperparameter search for ``balarm train``, shared by any number of workers.

    balarm tune --algo sac --env BalArm-v0 --trials 20 --storage journal:./optuna.log --study sac-balarm
    balarm tune ... --storage postgresql://user@host:5432/optuna --storage-password-file ~/.balarm-db   (many machines)

Every worker runs the same command against the same storage and study; Optuna hands each a different
trial. Trials are pruned on the evaluation metric (the mean evaluation return, reported every
``--eval-freq`` steps) by a median pruner. With a relational storage, workers send heartbeats, so a trial
whose worker dies is marked failed and retried once by another worker (``RetryFailedTrialCallback``).
A journal file has no heartbeats; there each trial records its worker (host, pid), and every worker fails
and retries the trials of dead workers on its machine before each of its trials (:func:`fail_stale_trials`).
The best trial's hyperparameters are written in the ``agents/hyperparams`` format.

The database password: a password in the ``--storage`` URL shows in ``ps`` and in the shell's history, so
give the URL without one and the password in a file (``--storage-password-file PATH``: its first line, the
file mode 0600) or in the environment variable ``BALARM_STORAGE_PASSWORD``; it is put into the URL with
SQLAlchemy's ``URL.set(password=...)``, so it needs no percent-encoding. A password kept in the URL must be
percent-encoded where it holds ``@ : / ? # & %``. Every URL printed has its password hidden; a storage lost
during the sweep ends it with one line (exit status 1) and keeps the trials recorded so far.

SQLite is refused: it serialises writers with file locks, which parallel workers turn into "database is
locked" errors and lost trials (and it is not safe on network file systems). Use a journal file for one
machine, PostgreSQL (or MySQL) for many.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from ._args import pos_int
from .experiment import ALGOS, EVAL_SEED0, TRAIN_SEED0, load_hyperparams, make_envs, make_model, resolve

if TYPE_CHECKING:
    import optuna
    from optuna.storages import BaseStorage

HEARTBEAT_S = int(os.environ.get("BALARM_TUNE_HEARTBEAT_S", "10"))  # tests shorten it


class StorageError(ValueError):
    pass


PASSWORD_ENV = "BALARM_STORAGE_PASSWORD"


def _is_journal(url: str) -> bool:
    return url.startswith("journal:") or url.endswith(".log")


def storage_password(url: str, password_file: str | None, environ: Mapping[str, str] | None = None) -> str | None:
    """The database password given apart from ``url`` (which then shows in ``ps``): the first line of
    ``password_file`` (``--storage-password-file``), else ``$BALARM_STORAGE_PASSWORD``, else None. A password
    given both ways, or also in the URL, is refused (StorageError), as is a password file for a journal."""
    env = os.environ if environ is None else environ
    if password_file is None and not env.get(PASSWORD_ENV):
        return None
    if _is_journal(url) or "://" not in url:
        if password_file is not None:
            raise StorageError(f"--storage-password-file is for a database URL (postgresql://user@host/db), "
                               f"not for the storage {_redact(url)}")
        return None          # (the variable, set for another sweep, does not concern a journal file)
    if password_file is not None and env.get(PASSWORD_ENV):
        raise StorageError(f"the storage password is given twice: by --storage-password-file and by ${PASSWORD_ENV}; "
                           "give one")
    u = _parsed(url)
    if u is None or u.password is not None:
        raise StorageError(f"the storage URL {_redact(url)} already holds a password (or does not parse); with "
                           f"--storage-password-file or ${PASSWORD_ENV} give it without one: "
                           "postgresql://user@host:5432/db")
    if password_file is None:
        return env[PASSWORD_ENV]
    try:
        with open(os.path.expanduser(password_file), encoding="utf-8") as fh:
            pw = fh.readline().rstrip("\r\n")
    except (OSError, UnicodeDecodeError) as e:
        raise StorageError(f"cannot read the storage password file {password_file}: "
                           f"{getattr(e, 'strerror', None) or e}") from None
    if not pw:
        raise StorageError(f"the storage password file {password_file} is empty (its first line is the password)")
    return pw


def with_password(url: str, password: str | None) -> str:
    """``url`` with ``password`` put in by SQLAlchemy (``URL.set(password=...)``, percent-encoded as it needs)."""
    if password is None:
        return url
    from sqlalchemy.engine import make_url
    return str(make_url(url).set(password=password).render_as_string(hide_password=False))


def make_storage(url: str, password: str | None = None) -> BaseStorage:
    """An Optuna storage from a URL: ``journal:PATH`` (or a ``.log`` path), or an RDB URL (not SQLite), its
    password (if given apart from the URL: :func:`storage_password`) put in."""
    from optuna.storages import JournalStorage, RDBStorage
    from optuna.storages.journal import JournalFileBackend

    if url.startswith("sqlite"):
        raise StorageError(
            f"SQLite storage ({_redact(url)}) is refused for `balarm tune`: parallel workers contend for its file lock "
            "('database is locked'), lose trials, and it is unsafe on network file systems. Use "
            "`--storage journal:PATH` for workers on one machine, or a PostgreSQL URL "
            "(postgresql://user:password@host:5432/db) for workers on many machines.")
    if _is_journal(url):
        path = url[len("journal:"):] if url.startswith("journal:") else url
        if not path or Path(path).is_dir():
            raise StorageError(f"journal path {path!r} is a directory (or empty): give a file path, e.g. "
                               f"journal:{Path(path or '.') / 'optuna.log'}")
        try:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            return JournalStorage(JournalFileBackend(path))
        except OSError as e:
            raise StorageError(f"cannot open the journal file {path}: {e.strerror or e}") from None
    if "://" not in url:
        shown = url if "@" not in url else "***@" + url.rsplit("@", 1)[1]
        raise StorageError(f"unknown storage {shown!r}: give journal:PATH or an RDB URL such as "
                           "postgresql://user:password@host:5432/db")
    url = with_password(url, password)
    import time
    import warnings
    for attempt in range(6):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")   # heartbeats are marked experimental in Optuna
                return RDBStorage(url, heartbeat_interval=HEARTBEAT_S, grace_period=3 * HEARTBEAT_S,
                                  engine_kwargs={"pool_pre_ping": True, "connect_args": _connect_args(url)},
                                  **_stale_callback())
        except Exception as e:  # sqlalchemy's OperationalError, ImportError for a missing driver, ...
            # workers starting together on a fresh database race to create Optuna's tables: retry
            if type(e).__name__ in ("IntegrityError", "ProgrammingError") and attempt < 5:
                time.sleep(0.5 * (attempt + 1))
                continue
            if _parsed(url) is None:   # (the parser's message may quote a piece of the password)
                raise StorageError(f"cannot open the storage {_redact(url)}: SQLAlchemy does not read the URL as "
                                   f"written ({type(e).__name__}): percent-encode @ : / ? # & % in the password "
                                   f"(%40 %3A %2F %3F %23 %26 %25), or give it with --storage-password-file or "
                                   f"${PASSWORD_ENV}") from None
            first = _scrub(str(e).splitlines()[0] if str(e) else "", url)
            raise StorageError(f"cannot open the storage {_redact(url)}: {type(e).__name__}: {first} -- is the "
                               "server running and reachable, and the database created?") from None
    raise AssertionError("unreachable: the last attempt returns or raises")


def _stale_callback() -> dict:
    """Retry (once) a trial whose worker stopped sending heartbeats, with whichever API this Optuna has."""
    import optuna.storages as st
    if hasattr(st, "RetryHeartbeatStaleTrialCallback"):
        return {"heartbeat_stale_trial_callback": st.RetryHeartbeatStaleTrialCallback(max_retry=1)}
    return {"failed_trial_callback": st.RetryFailedTrialCallback(max_retry=1)}


def _connect_args(url: str) -> dict:
    return {"connect_timeout": 5} if url.startswith("postgresql") else {}


def _secrets(url: str) -> list[str]:
    """The secret parts of a database URL: everything between '://' and the *last* '@' after the user name
    (a password may hold '@', ':', '/', '?', '#' or '&', raw or percent-encoded), the password as SQLAlchemy
    reads it (which stops at the first '@'), their percent-decoded forms and their pieces."""
    from urllib.parse import unquote
    if "://" not in url:
        return []
    rest = url.split("://", 1)[1]
    if "@" not in rest:
        return []
    userinfo = rest.rsplit("@", 1)[0]
    out = [userinfo.split(":", 1)[1]] if ":" in userinfo else []
    try:
        from sqlalchemy.engine import make_url
        pw = make_url(url).password
        if pw:
            out.append(str(pw))
    except Exception:
        pass
    import re
    whole = {*out, *map(unquote, out)}
    # and each piece between '@', ':', '/', '?', '#' and '&': a driver that read the URL otherwise may print one
    # as a host name, a port or a database
    pieces = {p for w in whole for p in re.split(r"[@:/?#&]", w) if len(p) >= 3}
    return [s for s in whole | pieces if s]


def _parsed(url: str) -> Any:
    """SQLAlchemy's own reading of ``url`` (``sqlalchemy.engine.make_url``: what the storage connects with), or
    None where it does not parse or reads a raw '@' of the password into the host, port, database or query
    (``postgresql://u:p@ss@host/db``: SQLAlchemy's password ends at the first '@')."""
    try:
        from sqlalchemy.engine import make_url
        u = make_url(url)
    except Exception:   # ArgumentError (no URL), ValueError (a port that is no number), ImportError
        return None
    rest = [u.host, u.database, *u.query.keys(), *(str(v) for v in u.query.values())]
    return None if any("@" in str(x) for x in rest if x) else u


def _redact(url: str) -> str:
    """``scheme://user:***@host/db``: SQLAlchemy's parse of the URL with the password hidden
    (``render_as_string(hide_password=True)``); a URL it does not parse, or parses with a raw '@' of the
    password left in the host or beyond, has everything between '://' and the last '@' hidden."""
    if "://" not in url:
        return url
    u = _parsed(url)
    if u is not None:
        return str(u.render_as_string(hide_password=True))
    scheme, rest = url.split("://", 1)
    if "@" not in rest:
        return url
    return f"{scheme}://***@{rest.rsplit('@', 1)[1]}"


def _scrub(text: str, url: str) -> str:
    """``text`` (a driver's error message) with every secret of ``url`` replaced by ***."""
    for s in sorted(_secrets(url), key=len, reverse=True):
        text = text.replace(s, "***")
    return text


# ---- journal storage: a worker that dies leaves its trial RUNNING; live workers fail and retry it ----

def _process_start(pid: int) -> str | None:
    """The kernel's start time of process ``pid`` (guards against a reused pid), or None if unknown."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def worker_identity() -> dict:
    import socket
    return {"host": socket.gethostname(), "pid": os.getpid(), "start": _process_start(os.getpid())}


def _alive(worker: dict) -> bool:
    try:
        os.kill(int(worker["pid"]), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    start = _process_start(int(worker["pid"]))
    return worker.get("start") is None or start is None or start == worker["start"]


def fail_stale_trials(study: optuna.Study, log: Callable[[str], object] = print) -> list[int]:
    """Mark FAIL, and retry once, every RUNNING trial whose worker on this host is gone.

    Journal files serve the workers of one machine, and a journal storage has no heartbeats: each trial
    records its worker (host, pid, process start time) and every worker checks the others' before each
    of its trials and at its end. Workers on other hosts are never judged. Two workers that find the same
    stale trial race harmlessly: only the one whose FAIL is recorded enqueues the retry.
    """
    import socket

    import optuna
    from optuna.storages import RetryFailedTrialCallback
    from optuna.trial import TrialState
    host = socket.gethostname()
    failed = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        w = t.user_attrs.get("worker")
        if not w or w.get("host") != host or _alive(w):
            continue
        try:
            if not study._storage.set_trial_state_values(t._trial_id, TrialState.FAIL):
                continue
        except (RuntimeError, optuna.exceptions.UpdateFinishedTrialError):
            continue   # another worker got there first
        RetryFailedTrialCallback(max_retry=1)(study, study._storage.get_trial(t._trial_id))
        log(f"trial {t.number}: its worker (pid {w['pid']}) is gone; marked failed and queued for a retry")
        failed.append(t.number)
    return failed


def sample(trial: optuna.Trial | _Fixed, algo: str, base: dict[str, Any]) -> dict[str, Any]:
    """Hyperparameters of one trial, on top of the yml entry ``base``."""
    hp = dict(base)
    hp["learning_rate"] = trial.suggest_float("learning_rate", 1e-5, 3e-3, log=True)
    hp["gamma"] = trial.suggest_categorical("gamma", [0.98, 0.99, 0.995])
    width = trial.suggest_categorical("net_width", [64, 128, 256])
    if algo in ("sac", "td3", "tqc"):
        hp["batch_size"] = trial.suggest_categorical("batch_size", [128, 256, 512])
        hp["tau"] = trial.suggest_categorical("tau", [0.005, 0.01, 0.02])
        extra = ", n_critics=2" if algo == "tqc" else ""
        sde = ", log_std_init=-3" if hp.get("use_sde") else ""
        hp["policy_kwargs"] = f"dict(net_arch=[{width}, {width}]{sde}{extra})"
    else:
        hp["n_steps"] = trial.suggest_categorical("n_steps", [128, 256, 512])
        hp["gae_lambda"] = trial.suggest_categorical("gae_lambda", [0.9, 0.95, 0.98])
        hp["clip_range"] = trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3])
        hp["ent_coef"] = trial.suggest_float("ent_coef", 1e-8, 1e-2, log=True)
        hp["policy_kwargs"] = (f"dict(log_std_init=-2, ortho_init=False, activation_fn=nn.Tanh, "
                               f"net_arch=dict(pi=[{width}, {width}], vf=[{width}, {width}]))")
    return hp


def objective_factory(args: argparse.Namespace, base: dict[str, Any]) -> Callable[[optuna.Trial], float]:
    from .callbacks import TrialEvalCallback

    def objective(trial: optuna.Trial) -> float:
        import torch
        torch.set_num_threads(args.threads)
        trial.set_user_attr("worker", worker_identity())
        if args.journal:
            fail_stale_trials(trial.study)
        hp_raw = sample(trial, args.algo, base)
        setup = resolve(hp_raw, args.n_envs)
        venv, eval_env = make_envs(setup, args.env, {}, TRAIN_SEED0 + trial.number, args.eval_episodes)
        model = make_model(args.algo, setup, venv, args.timesteps, trial.number)
        cb = TrialEvalCallback(trial, eval_env, max(1, args.eval_freq // max(1, setup.n_envs)), EVAL_SEED0,
                               args.eval_episodes)
        try:
            model.learn(args.timesteps, callback=cb)
            if cb.n_reports == 0:   # budget shorter than one evaluation period: evaluate once at the end
                cb.evaluate_and_report()
        finally:
            venv.close()
            eval_env.close()
        trial.set_user_attr("hyperparams", hp_raw)
        return cb.last

    return objective


def write_best(study: optuna.Study, env_id: str, algo: str, base: dict[str, Any], out: Path, timesteps: int) -> Path:
    best = study.best_trial
    hp = dict(best.user_attrs.get("hyperparams", {})) or sample(_Fixed(best.params), algo, base)
    hp["n_timesteps"] = float(base.get("n_timesteps", timesteps))
    out.parent.mkdir(parents=True, exist_ok=True)
    header = (f"# Best of Optuna study {study.study_name!r}: trial {best.number}, mean evaluation return "
              f"{best.value:.4g}\n# written by `balarm tune`; use with `balarm train --hyperparams {out}`\n")
    out.write_text(header + yaml.safe_dump({env_id: hp}, sort_keys=False))
    return out


class _Fixed:
    """A stand-in trial that answers with fixed parameters (to rebuild a config from best.params)."""

    def __init__(self, params: dict[str, Any]) -> None:
        self.params = params

    def suggest_float(self, name: str, *a: object, **k: object) -> Any:   # (a parameter's value, of any kind)
        return self.params[name]

    suggest_categorical = suggest_float


# ---- a storage lost mid-sweep: one line, not Optuna's and SQLAlchemy's tracebacks ----

def _storage_fault(e: BaseException) -> BaseException | None:
    """The storage error behind ``e`` (``e`` itself or one in its chain of causes and contexts: Optuna's
    bookkeeping after a failed write can raise another error, an ``UnboundLocalError`` even): the first
    SQLAlchemy error (``OperationalError``, ``DBAPIError``, ...: it names the driver's cause) if there is one,
    else Optuna's ``StorageInternalError``; None for any other error."""
    import optuna
    try:
        from sqlalchemy.exc import SQLAlchemyError
        kinds: tuple[type[BaseException], ...] = (SQLAlchemyError,)
    except ImportError:
        kinds = ()
    chain: list[BaseException] = [e]
    for x in chain:     # (breadth first; the list grows as it is read)
        chain += [c for c in (x.__cause__, x.__context__) if c is not None and all(c is not y for y in chain)]
    return next((x for x in chain if isinstance(x, kinds)),
                next((x for x in chain if isinstance(x, optuna.exceptions.StorageInternalError)), None))


def _fault_line(fault: BaseException, url: str) -> str:
    text = str(fault).strip()
    return _scrub(f"{type(fault).__name__}: {text.splitlines()[0] if text else ''}", url)


class _StorageLost(BaseException):
    """A storage error inside a trial, carried past Optuna's handling of a failed trial (which would log it with
    its traceback, then fail on the lost storage again): a ``BaseException``, as ``KeyboardInterrupt`` is. The
    trial stays RUNNING in the storage; heartbeats (or, for a journal file, :func:`fail_stale_trials`) fail
    it and retry it once when the storage is back."""

    def __init__(self, fault: BaseException) -> None:
        super().__init__(str(fault))
        self.fault = fault


def _storage_faults_end_the_sweep(objective: Callable[[optuna.Trial], float]) -> Callable[[optuna.Trial], float]:
    def run(trial: optuna.Trial) -> float:
        try:
            return objective(trial)
        except Exception as e:
            fault = _storage_fault(e)
            if fault is not None:
                raise _StorageLost(fault) from e
            raise
    return run


@contextlib.contextmanager
def _quiet_heartbeat_faults() -> Iterator[None]:
    """While the sweep runs, a storage error in Optuna's heartbeat thread is not printed: the sweep's own thread
    meets the lost storage too, and says so in one line."""
    import threading
    previous = threading.excepthook

    def hook(a: threading.ExceptHookArgs) -> None:
        if a.exc_value is None or _storage_fault(a.exc_value) is None:
            previous(a)
    threading.excepthook = hook
    try:
        yield
    finally:
        threading.excepthook = previous


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="balarm tune", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algo", choices=ALGOS, default="sac")
    ap.add_argument("--env", default="BalArm-v1")
    ap.add_argument("--trials", type=pos_int, default=20, help="trials this worker runs")
    ap.add_argument("--storage", required=True,
                    help="journal:PATH or postgresql://user@host:5432/db (SQLite is refused); a password in the "
                         "URL shows in `ps`: give it with --storage-password-file or $" + PASSWORD_ENV + " instead")
    ap.add_argument("--storage-password-file", default=None, metavar="PATH",
                    help="read the database password from the first line of this file (make it mode 0600) and put "
                         "it into the --storage URL, which then holds none; or set $" + PASSWORD_ENV + " (giving "
                         "both, or a URL that holds a password too, is refused)")
    ap.add_argument("--study", required=True, help="study name; workers with the same name share it")
    ap.add_argument("--timesteps", type=pos_int, default=20_000, help="training budget of one trial")
    ap.add_argument("--eval-freq", type=int, default=5_000)
    ap.add_argument("--eval-episodes", type=int, default=3)
    ap.add_argument("--n-envs", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="best config file (default runs/tune/<study>/best_<algo>.yml)")
    return ap


def main(argv: list[str] | None = None) -> int:
    """0 done; 2 a storage that cannot be used (refused, unreachable); 1 a storage lost mid-sweep (one line)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        password = storage_password(args.storage, args.storage_password_file)
        storage = make_storage(args.storage, password)
    except StorageError as e:
        print(f"balarm tune: error: {e}", file=sys.stderr)
        return 2
    url = args.storage if _is_journal(args.storage) else with_password(args.storage, password)
    try:
        with _quiet_heartbeat_faults():
            return _sweep(args, storage)
    except (Exception, _StorageLost) as e:
        fault = e.fault if isinstance(e, _StorageLost) else _storage_fault(e)
        if fault is None:
            raise
        shown = url if _is_journal(url) else _redact(url)
        print(f"balarm tune: error: lost the storage {shown} during the sweep: {_fault_line(fault, url)} -- is the "
              "server still running and reachable? The trials recorded so far are kept; rerun the same command "
              "to go on with the study", file=sys.stderr)
        return 1


def _sweep(args: argparse.Namespace, storage: BaseStorage) -> int:
    import optuna
    base = load_hyperparams(args.algo, args.env)
    study = optuna.create_study(study_name=args.study, storage=storage, direction="maximize", load_if_exists=True,
                                sampler=optuna.samplers.TPESampler(n_startup_trials=5),
                                pruner=optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=1))
    args.journal = not isinstance(storage, optuna.storages.RDBStorage)   # RDB storages have heartbeats
    if args.journal:
        fail_stale_trials(study)
    study.optimize(_storage_faults_end_the_sweep(objective_factory(args, base)), n_trials=args.trials,
                   catch=(ValueError,))
    if args.journal:
        fail_stale_trials(study)
    out = Path(args.out or f"runs/tune/{args.study}/best_{args.algo}.yml")
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if done:
        path = write_best(study, args.env, args.algo, base, out, args.timesteps)
        print(f"best trial {study.best_trial.number}: {study.best_value:.4g}; wrote {path}")
    print(json.dumps({"trials": len(study.trials), "complete": len(done)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

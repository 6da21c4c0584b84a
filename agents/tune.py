"""``balarm tune``: Optuna hyperparameter search for ``balarm train``, shared by any number of workers.

    balarm tune --algo sac --env BalArm-v0 --trials 20 --storage journal:./optuna.log --study sac-balarm
    balarm tune ... --storage postgresql://user:password@host:5432/optuna      (many machines)

Every worker runs the same command against the same storage and study; Optuna hands each a different
trial. Trials are pruned on the evaluation metric (the mean evaluation return, reported every
``--eval-freq`` steps) by a median pruner. With a relational storage, workers send heartbeats, so a trial
whose worker dies is marked failed and retried once by another worker (``RetryFailedTrialCallback``).
A journal file has no heartbeats; there each trial records its worker (host, pid), and every worker fails
and retries the trials of dead workers on its machine before each of its trials (:func:`fail_stale_trials`).
The best trial's hyperparameters are written in the ``agents/hyperparams`` format.

SQLite is refused: it serialises writers with file locks, which parallel workers turn into "database is
locked" errors and lost trials (and it is not safe on network file systems). Use a journal file for one
machine, PostgreSQL (or MySQL) for many.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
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


def make_storage(url: str) -> BaseStorage:
    """An Optuna storage from a URL: ``journal:PATH`` (or a ``.log`` path), or an RDB URL (not SQLite)."""
    from optuna.storages import JournalStorage, RDBStorage
    from optuna.storages.journal import JournalFileBackend

    if url.startswith("sqlite"):
        raise StorageError(
            f"SQLite storage ({url}) is refused for `balarm tune`: parallel workers contend for its file lock "
            "('database is locked'), lose trials, and it is unsafe on network file systems. Use "
            "`--storage journal:PATH` for workers on one machine, or a PostgreSQL URL "
            "(postgresql://user:password@host:5432/db) for workers on many machines.")
    if url.startswith("journal:") or url.endswith(".log"):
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
        raise StorageError(f"unknown storage {url!r}: give journal:PATH or an RDB URL such as "
                           "postgresql://user:password@host:5432/db")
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
    """The secret parts of a database URL: everything after the user name up to the *last* '@' before the
    query (a password may hold '@', ':' or '/'), the password as SQLAlchemy reads it (which stops at the
    first '@'), their percent-decoded forms and their pieces."""
    from urllib.parse import unquote
    if "://" not in url:
        return []
    rest = url.split("://", 1)[1].split("?", 1)[0]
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
    # and each piece between '@', ':' and '/': a driver that read the URL otherwise may print one as a host name
    pieces = {p for w in whole for p in re.split(r"[@:/]", w) if len(p) >= 3}
    return [s for s in whole | pieces if s]


def _redact(url: str) -> str:
    """``scheme://user:***@host/db``: the user info up to the last '@' is hidden, whatever it holds."""
    if "://" not in url:
        return url
    scheme, rest = url.split("://", 1)
    authority, sep, query = rest.partition("?")
    if "@" not in authority:
        return url
    userinfo, host = authority.rsplit("@", 1)
    user = userinfo.split(":", 1)[0]
    return f"{scheme}://{user}:***@{host}{sep}{query}"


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


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="balarm tune", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algo", choices=ALGOS, default="sac")
    ap.add_argument("--env", default="BalArm-v0")
    ap.add_argument("--trials", type=pos_int, default=20, help="trials this worker runs")
    ap.add_argument("--storage", required=True, help="journal:PATH or postgresql://... (SQLite is refused)")
    ap.add_argument("--study", required=True, help="study name; workers with the same name share it")
    ap.add_argument("--timesteps", type=pos_int, default=20_000, help="training budget of one trial")
    ap.add_argument("--eval-freq", type=int, default=5_000)
    ap.add_argument("--eval-episodes", type=int, default=3)
    ap.add_argument("--n-envs", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="best config file (default runs/tune/<study>/best_<algo>.yml)")
    args = ap.parse_args(argv)
    import optuna
    try:
        storage = make_storage(args.storage)
    except StorageError as e:
        print(f"balarm tune: error: {e}", file=sys.stderr)
        return 2
    base = load_hyperparams(args.algo, args.env)
    study = optuna.create_study(study_name=args.study, storage=storage, direction="maximize", load_if_exists=True,
                                sampler=optuna.samplers.TPESampler(n_startup_trials=5),
                                pruner=optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=1))
    args.journal = not isinstance(storage, optuna.storages.RDBStorage)   # RDB storages have heartbeats
    if args.journal:
        fail_stale_trials(study)
    study.optimize(objective_factory(args, base), n_trials=args.trials, catch=(ValueError,))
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

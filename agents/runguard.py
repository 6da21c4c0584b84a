"""What keeps a run directory whole: stops that always stop, one writer per directory, commits, one-line faults.

Every long command (``balarm train``, ``balarm distill``, ``balarm ensemble``) uses the same pieces:

* :class:`StopSignals` turns SIGINT and SIGTERM into :class:`Stop`, a ``BaseException`` (as
  ``KeyboardInterrupt`` is), so that no ``except Exception`` on the way (a cache's recovery, a library's
  retry) can swallow it. Inside :meth:`StopSignals.critical` (a checkpoint, the final save, a round's
  commit) a signal is held back and raised when the section ends, so what is being written is finished
  first. The command then exits with ``128 + signal`` (130 for SIGINT, 143 for SIGTERM) and one line
  saying what was saved.
* :class:`RunLock` holds ``<run>/.lock`` (an ``flock`` that the kernel drops when the holder dies, so a
  lock left by a dead process is taken over, saying so). A second process is refused in one line naming
  the holder: pid, host and start time.
* :func:`open_run_dir` refuses an existing run directory unless the command resumes it, and with
  ``move_aside`` renames the old one to ``<run>.old-<time>`` (never deletes it).
* :class:`Commit` writes several files as one step: each into ``<run>/.staging/``, then a ``.commit.json``
  that lists them (the commit point), then the renames. :func:`recover` finishes a commit that a kill
  interrupted after that point and discards one interrupted before it, so a step is either complete in
  every file or absent from all of them.
* :func:`os_error_line` turns a filesystem fault into one line that names the path and the cause
  (read-only, full: how much is free, permission).

Test hook: with ``BALARM_PAUSE_AT=<point>[:<n>]`` in the environment, :func:`point` prints ``balarm: paused
at <point>`` to stderr (at its n-th pass, default the first) and waits for one signal there, so that a test
stops a child at a moment the child reports. The points: ``parsed``, ``learn``, ``first-step``,
``checkpoint``, ``final-save`` (``balarm train``), ``collect-<round>`` and ``commit <what>`` (a commit
after its commit point; distill's rounds are ``round-<k>``).
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import socket
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import FrameType
from typing import Any

__all__ = ["Stop", "StopSignals", "RunLock", "RunDirError", "open_run_dir", "Commit", "recover",
           "remove_stale_tmp", "os_error_line", "point", "exit_code", "run_command"]


class Stop(BaseException):
    """SIGINT or SIGTERM. A ``BaseException``: only the command's ``main`` handles it."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def exit_code(signum: int) -> int:
    """The shell's convention: 128 + the signal's number (130 for SIGINT, 143 for SIGTERM)."""
    return 128 + int(signum)


class StopSignals:
    """SIGINT and SIGTERM raise :class:`Stop`, except inside :meth:`critical`, which holds them back.

    Installed for the process (whatever the parent did with the signals: a background job of a
    non-interactive shell starts with SIGINT ignored); :meth:`restore` puts the old handlers back.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.depth = 0
        self.pending: int | None = None
        self.stopping = False        # after the first Stop: further signals are only recorded
        self.waiting = False         # a test point waits for a signal (:func:`point`)
        self.waited: int | None = None
        self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.waiting:
            self.waited = signum
            return
        if self.depth or self.stopping:
            if self.pending is None:
                self.pending = signum
            return
        self.stopping = True
        raise Stop(signum)

    @contextlib.contextmanager
    def critical(self) -> Iterator[None]:
        """A section that a signal does not interrupt; a signal that came meanwhile is raised at its end."""
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
        if self.depth == 0 and self.pending is not None and not self.stopping:
            signum, self.pending = self.pending, None
            self.stopping = True
            raise Stop(signum)

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


_current: StopSignals | None = None


def install() -> StopSignals:
    """The process's :class:`StopSignals` (installed on first use)."""
    global _current
    if _current is None:
        _current = StopSignals()
    return _current


def critical() -> contextlib.AbstractContextManager[None]:
    """:meth:`StopSignals.critical` of the installed handler (a plain no-op context when none is installed)."""
    return _current.critical() if _current is not None else contextlib.nullcontext()


_hits: dict[str, int] = {}


def point(name: str) -> None:
    """A moment a test may stop the process at: ``BALARM_PAUSE_AT=name`` (its first time) or ``name:N``
    (its N-th time); otherwise nothing."""
    want = os.environ.get("BALARM_PAUSE_AT")
    if not want or _current is None:
        return
    _hits[name] = _hits.get(name, 0) + 1
    target, _, nth = want.partition(":")
    if target != name or _hits[name] != (int(nth) if nth else 1):
        return
    guard = _current
    guard.waiting = True             # from here a signal is only recorded: no race with the line below
    try:
        print(f"balarm: paused at {name} (pid {os.getpid()})", file=sys.stderr, flush=True)
        while guard.waited is None:  # Python runs the handler in this thread, between two sleeps
            time.sleep(0.01)
    finally:
        guard.waiting = False
    signum, guard.waited = guard.waited, None
    guard._handle(signum, None)      # as if it came now: Stop, or held back inside a critical section


def run_command(name: str, body: Callable[[list[str] | None, dict[str, Any]], int], argv: list[str] | None,
                refused: tuple[type[Exception], ...] = ()) -> int:
    """A long command's ``main``: ``body(argv, state)`` with SIGINT and SIGTERM turned into :class:`Stop`.

    Exit status: what ``body`` returns; 128 + the signal after a stop, with one line saying what was saved
    (``state["saved"]``, which ``body`` keeps up to date, and ``state["run"]`` if set); 2 for a refused
    request (a :class:`RunDirError`, a ``ValueError``, and the exception types in ``refused``), 1 for a
    filesystem fault, each in one line on stderr prefixed with ``name``.
    """
    refused = (RunDirError, ValueError, *refused)
    guard = install()
    state: dict[str, Any] = {"run": None, "saved": "nothing was saved"}
    try:
        return int(body(argv, state))
    except Stop as e:
        where = f" ({state['run']})" if state.get("run") else ""
        print(f"\n{e}: stopped; {state['saved']}{where}", flush=True)
        return exit_code(e.signum)
    except refused as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"{name}: error: {os_error_line(e)}", file=sys.stderr)
        return 1
    finally:
        guard.restore()


# ---------------- one-line faults ----------------

def os_error_line(e: OSError, path: Path | str | None = None) -> str:
    """``cannot write PATH: CAUSE`` for a filesystem fault (read-only, full with the free space, permission)."""
    where = path or getattr(e, "filename", None) or "?"
    if e.errno == errno.EROFS:
        cause = "the filesystem is read-only"
    elif e.errno in (errno.ENOSPC, errno.EDQUOT):
        try:
            d = Path(where)
            while not d.exists() and d != d.parent:
                d = d.parent
            free = shutil.disk_usage(d).free
            cause = f"no space left on the device ({free / 2**20:.1f} MB free)"
        except OSError:
            cause = "no space left on the device"
        if e.errno == errno.EDQUOT:
            cause = "disk quota exceeded"
    elif e.errno in (errno.EACCES, errno.EPERM):
        cause = "permission denied"
    else:
        cause = e.strerror or type(e).__name__
    return f"cannot write {where}: {cause}"


# ---------------- the lock ----------------

class RunDirError(RuntimeError):
    """A run directory that cannot be used as asked (held by another process, already holding a run)."""


def _boot_ticks(pid: int) -> str | None:
    """The start time of ``pid`` since boot (/proc), or None: with the pid it identifies one process."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat.rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


class RunLock:
    """An exclusive ``flock`` on ``<run>/.lock``, whose text says who holds it."""

    NAME = ".lock"

    def __init__(self, run: Path) -> None:
        self.run = Path(run)
        self.path = self.run / self.NAME
        self._fd: int | None = None

    def acquire(self, log: Callable[[str], object] = print) -> RunLock:
        import fcntl
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._read(fd)
            os.close(fd)
            who = (f"pid {holder.get('pid')} on {holder.get('host')}, started {holder.get('started')}"
                   if holder else "another process")
            raise RunDirError(f"{self.run} is in use by {who}; wait for it to finish or stop it "
                              "(one process per run directory)") from None
        old = self._read(fd)
        if old and old.get("pid") != os.getpid():
            log(f"{self.run}: taking over the lock of pid {old.get('pid')} on {old.get('host')} "
                f"(started {old.get('started')}), which is gone")
        me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S"),
              "boot_ticks": _boot_ticks(os.getpid())}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(me) + "\n").encode(), 0)
        self._fd = fd
        return self

    @staticmethod
    def _read(fd: int) -> dict[str, Any]:
        try:
            data = os.pread(fd, 4096, 0).decode()
            return json.loads(data) if data.strip() else {}
        except (OSError, ValueError):
            return {}

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)     # the flock goes with the descriptor; the file stays (its text is harmless)
            self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire() if self._fd is None else self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _holds_a_run(run: Path) -> bool:
    return run.is_dir() and any(p.name != RunLock.NAME for p in run.iterdir())


def open_run_dir(run: Path, *, resume: bool, move_aside: bool = False, what: str = "run",
                 resume_hint: str = "--resume", log: Callable[[str], object] = print) -> RunLock:
    """Create (or, resuming, reuse) the run directory ``run`` and lock it; returns the held lock.

    A directory that already holds a run is refused unless ``resume``; ``move_aside`` renames it to
    ``<run>.old-<time>`` first (never deleting anything). RunDirError says what to do; OSError is a
    filesystem fault (:func:`os_error_line`).
    """
    run = Path(run)
    if resume and not run.is_dir():
        raise RunDirError(f"{run} does not exist: nothing to resume")
    if not resume and _holds_a_run(run):
        if not move_aside:
            raise RunDirError(f"{run} already holds a {what}; continue it with {resume_hint}, choose another "
                              "directory, or pass --move-aside to rename the old one (nothing is deleted)")
        with RunLock(run):          # not while another process uses it
            pass
        dest = run.with_name(f"{run.name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
        k = 1
        while dest.exists():
            dest = run.with_name(f"{run.name}.old-{time.strftime('%Y%m%d-%H%M%S')}-{k}")
            k += 1
        os.rename(run, dest)
        log(f"moved the old {what} aside: {run} -> {dest}")
    run.mkdir(parents=True, exist_ok=True)
    lock = RunLock(run).acquire(log)
    if not resume and _holds_a_run(run):     # another process created it between the check and the lock
        lock.release()
        raise RunDirError(f"{run} already holds a {what} (written meanwhile by another process)")
    return lock


def remove_stale_tmp(run: Path, log: Callable[[str], object] = print) -> list[Path]:
    """Delete the ``*.tmp`` files an interrupted writer left under ``run`` (call it holding the lock)."""
    gone = []
    for p in sorted(Path(run).rglob("*.tmp")):
        if p.is_file():
            size = p.stat().st_size
            p.unlink()
            gone.append(p)
            log(f"removed a stale temporary file {p} ({size / 2**20:.1f} MB) left by an interrupted write")
    return gone


# ---------------- several files as one step ----------------

STAGING = ".staging"
JOURNAL = ".commit.json"


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def recover(run: Path, log: Callable[[str], object] = print) -> str | None:
    """Finish or discard a commit that was interrupted in ``run``; returns what was done, or None."""
    run = Path(run)
    journal, staging = run / JOURNAL, run / STAGING
    if journal.exists():
        names = json.loads(journal.read_text())["files"]
        for name in names:
            if (staging / name).exists():
                (run / name).parent.mkdir(parents=True, exist_ok=True)
                os.replace(staging / name, run / name)
        _fsync_dir(run)
        journal.unlink()
        shutil.rmtree(staging, ignore_errors=True)
        msg = f"{run}: finished a commit that was interrupted after its commit point ({len(names)} files)"
        log(msg)
        return msg
    if staging.exists():
        shutil.rmtree(staging)
        msg = f"{run}: discarded a step that was interrupted before its commit point"
        log(msg)
        return msg
    return None


class Commit:
    """Files written into ``<run>/.staging/`` by :meth:`path`, then moved into place together by :meth:`apply`."""

    def __init__(self, run: Path, label: str = "") -> None:
        self.run = Path(run)
        self.label = label
        self.staging = self.run / STAGING
        recover(self.run)
        self.staging.mkdir(parents=True)
        self.names: list[str] = []

    def path(self, name: str) -> Path:
        """Where to write ``name`` (a path relative to the run directory) for this commit."""
        if name not in self.names:
            self.names.append(name)
        p = self.staging / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def write_text(self, name: str, text: str) -> None:
        self.path(name).write_text(text)

    def apply(self) -> None:
        """fsync every staged file, write the commit point, then rename each into place."""
        for name in self.names:
            with open(self.staging / name, "rb+") as fh:
                os.fsync(fh.fileno())
        tmp = self.run / (JOURNAL + ".tmp")
        with open(tmp, "w") as fh:
            json.dump({"files": self.names}, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.run / JOURNAL)     # the commit point
        _fsync_dir(self.run)
        point(f"commit {self.label}".strip())
        recover(self.run, log=lambda msg: None)

    def discard(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)

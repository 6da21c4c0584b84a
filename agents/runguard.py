"""What keeps a run directory whole: stops that always stop, one writer per directory, commits, one-line faults.

Every long command (``balarm train``, ``distill``, ``ensemble``, ``robustness``, ``benchmark``, ``reproduce``,
``tune-baselines``, ``compare-figure``, ``curves``) uses the same pieces:

* :class:`StopSignals` turns SIGINT and SIGTERM into :class:`Stop`, a ``BaseException`` (as
  ``KeyboardInterrupt`` is), so that no ``except Exception`` on the way (a cache's recovery, a library's
  retry) can swallow it. Inside :meth:`StopSignals.critical` (a checkpoint, the final save, a round's
  commit) a signal is held back and raised when the section ends, so what is being written is finished
  first. The command then exits with ``128 + signal`` (130 for SIGINT, 143 for SIGTERM) and one line
  saying what was saved. The ``balarm`` entry point installs them first of all (:func:`entry`), so a stop
  during the imports is one line too. SIGINT stops a run from its first line to its last, also where the
  run inherited it ignored (a background job of a script): one choice for the whole run.
* :class:`process_pool`: spawned workers that ignore SIGINT (only the command acts on a Ctrl-C), exit when the
  command is gone, and are terminated and joined at once when it stops.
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
  (read-only, full: how much is free on that file's filesystem, over the file-size limit, permission).
  Single output files are written whole by ``balarm_env._paths.atomic_write`` (a temporary file beside it,
  then ``os.replace``), which names its file in the OSError of a failed write.

Test hook: with ``BALARM_PAUSE_AT=<point>[:<n>]`` in the environment, :func:`point` prints ``balarm: paused
at <point>`` to stderr (at its n-th pass, default the first) and waits for one signal there, so that a test
stops a child at a moment the child reports. The points: ``entry`` (the ``balarm`` entry point, before
any import), ``parsed``, ``learn``, ``first-step``, ``checkpoint``, ``final-save`` (``balarm train``),
``collect-<round>`` and ``commit <what>`` (a commit after its commit point; distill's rounds are
``round-<k>``), ``member`` (ensemble), ``cell`` (robustness), ``row`` (benchmark), ``study`` and ``tables``
(reproduce), ``controller`` (tune-baselines), ``trace`` (compare-figure), ``snapshot`` (curves: a snapshot's
evaluation): each after one unit of work.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import FrameType, TracebackType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from concurrent.futures import ProcessPoolExecutor

__all__ = ["Stop", "StopSignals", "RunLock", "RunDirError", "open_run_dir", "Commit", "recover",
           "remove_stale_tmp", "os_error_line", "point", "exit_code", "run_command", "entry", "hand_over",
           "handling", "process_pool"]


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

    Installed for the process, both of them, also where SIGINT came ignored (a background job of a script:
    a Ctrl-C stops it too); :meth:`restore` puts the old handlers back (``previous``: the ones to put back where
    an entry point's own recorder of the first moments is installed now).
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, previous: dict[int, Any] | None = None) -> None:
        self.depth = 0
        self.pending: int | None = None
        self.stopping = False        # after the first Stop: further signals are only recorded
        self.waiting = False         # a test point waits for a signal (:func:`point`)
        self.waited: int | None = None
        self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        for s, h in (previous or {}).items():
            if s in self._old:
                self._old[signal.Signals(s)] = h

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
_started = False      # a command's work has begun (run_command's body, or a command outside the contract)


def install() -> StopSignals:
    """The process's :class:`StopSignals` (installed on first use)."""
    global _current
    if _current is None:
        _current = StopSignals()
    return _current


@contextlib.contextmanager
def handling(previous: dict[int, Any] | None = None) -> Iterator[StopSignals]:
    """The process's :class:`StopSignals` for the block: the outermost block (the entry point's, or a command's
    ``main`` called on its own) installs it and puts the old handlers back at its end."""
    global _current
    if _current is not None:
        yield _current
        return
    guard = _current = StopSignals(previous)
    try:
        yield guard
    finally:
        if _current is guard:
            _current = None
        guard.restore()


def hand_over() -> None:
    """For a command outside the stop contract (``evaluate``, ``tune``, ...), once its imports are done: SIGINT
    and SIGTERM get back the handlers they had before the entry point, so that the command's own work stops as
    it always did; a SIGINT that came ignored becomes Python's own (``KeyboardInterrupt``), so that SIGINT stops
    the run throughout, as in the commands of the contract."""
    global _current, _started
    _started = True
    if _current is not None:
        guard, _current = _current, None
        guard.restore()
        if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
            signal.signal(signal.SIGINT, signal.default_int_handler)


def entry(body: Callable[[], int], previous: dict[int, Any] | None = None,
          pending: Callable[[], int | None] = lambda: None) -> int:
    """The ``balarm`` entry point around ``body`` (the dispatch to a command, with its imports): SIGINT and SIGTERM
    become :class:`Stop` from here on, so a stop at any moment, the first second's imports included, ends in one
    line with ``128 + signal``. ``previous`` and ``pending``: what the entry point recorded before it could import
    this module (the handlers to restore, a signal that came meanwhile)."""
    global _started
    _started = False
    with handling(previous) as guard:
        try:
            early = pending()
            if early is not None:
                guard._handle(early, None)
            point("entry")
            return int(body())
        except Stop as e:
            what = "stopped" if _started else "stopped before the work started; nothing was saved"
            print(f"balarm: {e}: {what}", flush=True)
            return exit_code(e.signum)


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
    global _started
    refused = (RunDirError, ValueError, *refused)
    state: dict[str, Any] = {"run": None, "saved": "nothing was saved"}
    with handling():
        _started = True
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


# ---------------- one-line faults ----------------

def _fsync_dir(d: Path) -> None:
    from balarm_env._paths import fsync_dir  # (here, not at the top: this module imports the stdlib only)
    fsync_dir(d)


def os_error_line(e: OSError, path: Path | str | None = None) -> str:
    """``cannot write PATH: CAUSE`` for a filesystem fault (``balarm_env._paths.os_error_line``: read-only; full,
    with the space free on PATH's filesystem; over the file-size limit; permission)."""
    from balarm_env._paths import os_error_line as line
    return line(e, path)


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


# what a balarm command leaves in every directory it writes a run into (the lock first of all)
_RUN_MARKS = (RunLock.NAME, "command.txt", "config.yml", "progress.json", "model.zip", "checkpoints", "fits.json",
              "invocations.json", ".staging", ".commit.json")


def _other_content(run: Path) -> str | None:
    """For an existing directory that is not a balarm run: what it holds (``notes.txt, a.csv and 2 more``)."""
    names = sorted(p.name for p in run.iterdir())
    if any(n in _RUN_MARKS for n in names):
        return None
    return ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")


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
        other = _other_content(run)
        if not move_aside and other is not None:
            raise RunDirError(f"{run} is an existing directory that is not a balarm run (it holds {other}); choose "
                              "another directory, or pass --move-aside to rename it (nothing is deleted)")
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

    @contextlib.contextmanager
    def staging_faults(self) -> Iterator[Commit]:
        """The block that stages (and applies) this commit. A failure before the commit point removes
        ``.staging`` at once, so that no truncated file stays there until the next start; an OSError names the
        file being staged (the last :meth:`path`: a write into an open file raises without a name)."""
        try:
            yield self
        except BaseException as e:
            if isinstance(e, OSError) and self.names:
                from balarm_env._paths import name_the_file
                name_the_file(e, self.staging / self.names[-1])
            if not (self.run / JOURNAL).exists():
                self.discard()
            raise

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


# ---------------- worker processes ----------------

def _worker_start(parent: int, initializer: Callable[..., object] | None, initargs: tuple[Any, ...]) -> None:
    """A :class:`process_pool` worker's start: SIGINT ignored (a Ctrl-C reaches the whole process group; the
    command alone acts on it), an exit as soon as the command ``parent`` is gone (a SIGKILL of it alone), then
    ``initializer``."""
    import threading
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.2)
        os._exit(1)
    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
    if initializer is not None:
        initializer(*initargs)


class process_pool:
    """A spawned ``ProcessPoolExecutor`` of ``n`` workers (:func:`_worker_start`). Leaving the block normally
    waits for the jobs; leaving it by an exception (a :class:`Stop`, a failed job) terminates the workers at once
    and joins them, so that no process outlives the command. ``writes_in``: the directories where the workers
    write with ``atomic_write``; a terminated worker's temporary file there (``.tmp-<its pid>-...``) is removed
    after it, so that a stop leaves no torn file behind."""

    def __init__(self, n: int, initializer: Callable[..., object] | None = None,
                 initargs: tuple[Any, ...] = (), writes_in: tuple[Path, ...] = ()) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        self.writes_in = writes_in
        self.pool = ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"), initializer=_worker_start,
                                        initargs=(os.getpid(), initializer, initargs))

    def __enter__(self) -> ProcessPoolExecutor:
        return self.pool

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if kind is None:
            self.pool.shutdown(wait=True)
            return
        with critical():          # a second Ctrl-C is not to interrupt the clean-up
            self.terminate()

    def terminate(self) -> None:
        procs = list((getattr(self.pool, "_processes", None) or {}).values())
        for proc in procs:
            if proc.is_alive():
                proc.terminate()
        self.pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.join(5)
            if proc.is_alive():
                proc.kill()
                proc.join(1)
        for d in self.writes_in:
            for proc in procs:
                for torn in d.glob(f".tmp-{proc.pid}-*"):
                    with contextlib.suppress(OSError):
                        torn.unlink()

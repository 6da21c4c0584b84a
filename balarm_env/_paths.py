"""Output paths: checked before a command's work starts (one line saying why a file or directory cannot be
written: ``balarm evaluate --json``, ``balarm bench --json``, ``balarm video --out``, ``balarm reproduce --out``),
and written whole (:func:`atomic_write`, which every command's outputs go through); a write that fails is one
line naming its file (:func:`os_error_line`).
"""
from __future__ import annotations

import errno
import os
import secrets
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["output_problem", "file_arg", "dir_arg", "atomic_write", "fsync_dir", "name_the_file", "os_error_line",
           "free_bytes"]


def _first_existing(p: Path) -> Path:
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _read_only(p: Path) -> bool:
    try:
        return bool(os.statvfs(p).f_flag & os.ST_RDONLY)
    except (OSError, AttributeError):
        return False


def _why(e: OSError, where: Path) -> str:
    if e.errno == errno.EROFS or _read_only(where):
        return f"{where} is on a read-only filesystem"
    if e.errno in (errno.EACCES, errno.EPERM):
        return f"permission denied in {where}"
    return f"cannot create a file in {where} ({e.strerror or type(e).__name__})"


def output_problem(path: str | Path, kind: str = "file") -> str | None:
    """None if the command can write ``path`` (a ``"file"``, or a ``"dir"`` to write files into, its missing
    parents created), else one line saying why not. Nothing is left behind: the check creates and removes
    one temporary file in the nearest existing directory."""
    p = Path(path)
    if kind == "file" and p.is_dir():
        return f"{path} is a directory; give a file name"
    if kind == "dir" and p.exists() and not p.is_dir():
        return f"cannot write into {path}: it is a file, not a directory"
    target = p if kind == "dir" else p.parent
    where = _first_existing(target)
    if not where.is_dir():
        return f"cannot write {path}: {where} is not a directory"
    if kind == "file" and p.exists():
        if _read_only(p):
            return f"cannot write {path}: {p} is on a read-only filesystem"
        if not os.access(p, os.W_OK):
            return f"cannot write {path}: permission denied"
    try:   # what os.access cannot tell (a read-only mount as root, /proc, a full quota): try it
        fd, probe = tempfile.mkstemp(dir=where, prefix=".balarm-write-check-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        return f"cannot write {path}: {_why(e, where)}"
    return None


def file_arg(text: str) -> str:
    """argparse ``type`` of an output file: rejected before the command runs, in argparse's error line."""
    import argparse
    problem = output_problem(text, "file")
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


def dir_arg(text: str) -> str:
    """argparse ``type`` of an output directory (created if missing)."""
    import argparse
    problem = output_problem(text, "dir")
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


def name_the_file(e: OSError, path: str | os.PathLike[str]) -> OSError:
    """``e`` naming ``path`` if it names no file (a write into an open file handle raises without one), or names
    a temporary file of :func:`atomic_write` (which stands for ``path``); returns ``e``."""
    if not e.filename or Path(os.fsdecode(e.filename)).name.startswith(".tmp-"):
        e.filename = os.fspath(path)
    return e


def atomic_write(path: str | os.PathLike[str], data: str | bytes | Callable[[Path], object]) -> Path:
    """Write ``path`` whole or not at all: ``data`` (text or bytes, or a function that writes the temporary file it
    is given, e.g. ``lambda p: fig.savefig(p)``) goes to a temporary file in the same directory, which is flushed
    to disk and renamed onto ``path``, so that a stop, a kill or a full disk at any moment leaves the earlier file
    as it was. The temporary file (``.tmp-<pid>-<random>-<name>``: it ends in the same name, so a writer that goes
    by the extension, as matplotlib does, sees the right one) is removed on any failure, and an OSError names
    ``path``. Returns ``path``."""
    target = Path(path)
    tmp = target.with_name(f".tmp-{os.getpid()}-{secrets.token_hex(3)}-{target.name}")
    try:
        if isinstance(data, (str, bytes)):
            with open(tmp, "x" if isinstance(data, str) else "xb") as fh:
                fh.write(data)
        else:
            data(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except OSError as e:
        name_the_file(e, target)
        raise
    finally:
        if tmp.exists():
            tmp.unlink()
    fsync_dir(target.parent)   # the rename itself, on disk
    return target


def fsync_dir(d: Path) -> None:
    """Flush directory ``d``'s entries (a rename into it) to disk; where that cannot be done, nothing."""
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


def free_bytes(path: str | os.PathLike[str]) -> int | None:
    """The space free to this user on the filesystem that holds ``path`` (``os.statvfs`` of its nearest existing
    parent directory), or None."""
    d = Path(path).parent
    try:
        while not d.exists() and d != d.parent:
            d = d.parent
        st = os.statvfs(d)
    except OSError:
        return None
    return int(st.f_bavail * st.f_frsize)


def _file_size_limit() -> int | None:
    """This process's file-size limit in bytes (``ulimit -f``), or None for none."""
    try:
        import resource
        soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    except (ImportError, OSError, ValueError):
        return None
    return None if soft == resource.RLIM_INFINITY else int(soft)


def os_error_line(e: OSError, path: str | os.PathLike[str] | None = None) -> str:
    """``cannot write PATH: CAUSE`` for a filesystem fault: read-only; full, with the space free on the filesystem
    that holds PATH (not on the current directory's); over the file-size limit (``ulimit -f``); permission. PATH:
    ``path``, else the error's file name; an error that names none says so (a write into an open file raises
    without a name: :func:`name_the_file`)."""
    where = path or e.filename
    name = os.fsdecode(where) if where else None
    if e.errno == errno.EROFS:
        cause = "the filesystem is read-only"
    elif e.errno == errno.EDQUOT:
        cause = "disk quota exceeded"
    elif e.errno == errno.ENOSPC:
        free = free_bytes(name) if name else None
        cause = "no space left on the device" + (f" ({free / 2**20:.1f} MB free)" if free is not None else "")
    elif e.errno == errno.EFBIG:
        limit = _file_size_limit()
        cause = (f"the file would exceed this process's file-size limit (ulimit -f: {limit / 2**20:.1f} MB)"
                 if limit is not None else "the file would exceed the largest file the filesystem allows")
    elif e.errno in (errno.EACCES, errno.EPERM):
        cause = "permission denied"
    else:
        cause = e.strerror or type(e).__name__
    return f"cannot write {name}: {cause}" if name else f"cannot write a file (the system did not say which): {cause}"

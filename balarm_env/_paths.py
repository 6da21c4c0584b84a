"""Output paths checked before a command's work starts: one line saying why a file or directory cannot be
written (``balarm evaluate --json``, ``balarm bench --json``, ``balarm video --out``, ``balarm reproduce --out``).
"""
from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

__all__ = ["output_problem", "file_arg", "dir_arg"]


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

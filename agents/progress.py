"""Progress bars of the long commands (``balarm evaluate``, ``benchmark``, ``robustness``, ``reproduce``,
``distill``): tqdm's, on stderr, shown only where stderr is a terminal and ``--no-progress`` was not given.

A bar never goes into a file or a pipe (a log, CI, a test's captured output): there :func:`bar` returns a
bar that draws nothing, so the commands' own lines stay as they are. Without tqdm (a base install that
lacks it) no bar is drawn either.
"""
from __future__ import annotations

import argparse
import sys
from typing import IO, Any, Protocol

NO_PROGRESS_HELP = "draw no progress bar (one is drawn on stderr only when it is a terminal)"


class Bar(Protocol):
    """What the commands call on a bar."""

    def update(self, n: int = 1) -> object: ...

    def close(self) -> None: ...


class _Hidden:
    """A bar that draws nothing."""

    def update(self, n: int = 1) -> None:
        return None

    def close(self) -> None:
        return None


def shown(enabled: bool = True, stream: IO[Any] | None = None) -> bool:
    """Whether a bar is drawn: ``enabled`` (no ``--no-progress``) and ``stream`` (stderr) is a terminal."""
    stream = sys.stderr if stream is None else stream
    try:
        return enabled and bool(stream.isatty())
    except (AttributeError, ValueError, OSError):   # no isatty, or a closed stream
        return False


def bar(total: int | None, desc: str, unit: str, enabled: bool = True, initial: int = 0,
        stream: IO[Any] | None = None) -> Bar:
    """A tqdm bar of ``total`` units (None: a count without a total) on ``stream`` (stderr), or one that
    draws nothing where :func:`shown` is false or tqdm is missing. The caller closes it."""
    stream = sys.stderr if stream is None else stream
    if not shown(enabled, stream):
        return _Hidden()
    try:
        from tqdm import tqdm
    except ImportError:
        return _Hidden()
    t: Bar = tqdm(total=total, desc=desc, unit=unit, initial=initial, file=stream, leave=False, dynamic_ncols=True)
    return t


def add_flag(ap: argparse.ArgumentParser) -> None:
    """The ``--no-progress`` option of a command."""
    ap.add_argument("--no-progress", action="store_true", help=NO_PROGRESS_HELP)

"""The ``balarm`` command's entry point (pyproject ``[project.scripts]``).

It lives outside ``agents`` so that it can say, in one line, when the ``agents`` or ``baselines`` Python
finds is another project's (both are generic names; docs/layout.md, "Package names"), instead of a traceback.

Its first lines take SIGINT and SIGTERM, before any import: a stop while the package check and the command's
imports run ends in one line (``balarm: SIGINT: stopped before the work started; nothing was saved``, exit 130;
143 for SIGTERM) instead of a ``KeyboardInterrupt`` traceback or a silent death. Until ``agents.runguard`` takes
them over (:func:`agents.runguard.entry`) a signal is only recorded. SIGINT stops the run also where it came
ignored (a background job of a script): one choice from the first line to the last (docs/reliability.md).
"""
from __future__ import annotations

import signal
import sys
from types import FrameType, ModuleType
from typing import Any


class _EarlySignals:
    """SIGINT and SIGTERM from the first line of :func:`main` until ``agents.runguard`` takes them over: recorded,
    not raised (SIGINT too where it came ignored: it stops the whole run)."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.previous: dict[int, Any] = {int(s): signal.signal(s, self._record) for s in (signal.SIGINT,
                                                                                          signal.SIGTERM)}

    def _record(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is None:
            self.signum = signum

    def restore(self) -> None:
        for s, h in self.previous.items():
            signal.signal(s, h)


def _clash_module() -> ModuleType | None:
    """BalArm's ``agents/_clash.py``, loaded by its path beside this file (importing it through the name
    ``agents`` would import whichever ``agents`` comes first, which is what is to be checked)."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parent / "agents" / "_clash.py"
    spec = importlib.util.spec_from_file_location("_balarm_clash", path)
    if spec is None or spec.loader is None or not path.exists():
        return None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _refused(early: _EarlySignals, e: ImportError) -> int:
    early.restore()
    if early.signum is not None:   # a stop came first
        print(f"balarm: {signal.Signals(early.signum).name}: stopped before the work started; nothing was saved")
        return 128 + early.signum
    print(f"balarm: error: {e}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    early = _EarlySignals()
    clash = _clash_module()
    try:
        if clash is not None:
            clash.check_package("agents")
            clash.check_package("baselines")
        from agents import runguard  # stdlib only (and the agents package)
    except ImportError as e:   # PackageClash: another project's agents or baselines comes first
        return _refused(early, e)

    def dispatch() -> int:
        from agents.cli import main as cli_main
        return cli_main(argv)
    try:
        return runguard.entry(dispatch, early.previous, lambda: early.signum)
    except ImportError as e:   # agents._clash.PackageClash among them
        print(f"balarm: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

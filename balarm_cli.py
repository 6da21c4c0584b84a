"""The ``balarm`` command's entry point (pyproject ``[project.scripts]``).

It lives outside ``agents`` so that it can say, in one line, when the ``agents`` or ``baselines`` Python
finds is another project's (both are generic names; docs/layout.md, "Package names"), instead of a traceback.
"""
from __future__ import annotations

import sys
from types import ModuleType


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


def main(argv: list[str] | None = None) -> int:
    clash = _clash_module()
    try:
        if clash is not None:
            clash.check_package("agents")
            clash.check_package("baselines")
    except ImportError as e:   # PackageClash: another project's agents or baselines comes first
        print(f"balarm: error: {e}", file=sys.stderr)
        return 2
    try:
        from agents.cli import main as cli_main
    except ImportError as e:   # agents._clash.PackageClash among them
        print(f"balarm: error: {e}", file=sys.stderr)
        return 2
    return cli_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())

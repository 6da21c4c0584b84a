"""The ``balarm`` command's entry point (pyproject ``[project.scripts]``).

It lives outside ``agents`` so that it can say, in one line, when the ``agents`` or ``baselines`` Python
finds is another project's (both are generic names; README, "Package names"), instead of a traceback.
"""
from __future__ import annotations

import sys


def main(argv=None) -> int:
    import importlib.util
    try:
        spec = importlib.util.find_spec("agents._clash")   # BalArm's agents has this module; others do not
    except ImportError as e:   # agents is a plain module, or BalArm's agents found a foreign baselines
        print(f"balarm: error: {e}", file=sys.stderr)
        return 2
    if spec is None:
        found = importlib.util.find_spec("agents")
        where = "no package" if found is None else (found.submodule_search_locations or [found.origin])[0]
        print(f"balarm: error: BalArm's package 'agents' is shadowed by {where}; use a virtual environment "
              "without that package, or uninstall it and reinstall BalArm", file=sys.stderr)
        return 2
    try:
        from agents.cli import main as cli_main
    except ImportError as e:   # agents._clash.PackageClash among them
        print(f"balarm: error: {e}", file=sys.stderr)
        return 2
    return cli_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())

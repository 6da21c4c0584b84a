"""Detect another project's ``agents`` or ``baselines`` in place of BalArm's (docs/layout.md, "Package names").

BalArm installs its three folders as the top-level packages ``balarm_env``, ``baselines`` and ``agents``.
Another distribution may use the same names (OpenAI Baselines is ``baselines``); whichever comes first on
``sys.path`` wins, and a non-editable install of both mixes their files in one folder. These checks find
the package without importing it and compare it with BalArm's by its own files, so they cost no import.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

__all__ = ["PackageClash", "check_package", "check_siblings"]

# files that only BalArm's packages have, by package
SIGNATURE = {"baselines": ("controllers.py", "reproduce.py"), "agents": ("cli.py", "policy.py", "residual.py")}


class PackageClash(ImportError):
    """A package named like one of BalArm's is another project's."""


def check_package(name: str) -> Path:
    """The folder of BalArm's package ``name``; PackageClash if the ``name`` Python finds is another's."""
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        spec = None
    # (None: a module, not a package; typeshed types the fallback list as the locations' list[str])
    where = None if spec is None else (spec.submodule_search_locations or [None])[0]  # type: ignore[list-item]
    if where is None or not all((Path(where) / f).exists() for f in SIGNATURE[name]):
        found = "no such package" if spec is None else f"the one at {where or spec.origin}"
        raise PackageClash(
            f"BalArm needs its own top-level package {name!r}, but Python finds {found}, which is another "
            f"project's (OpenAI Baselines, for one, is also named 'baselines'). Use a virtual environment "
            f"without it, or uninstall it (pip uninstall {name}) and reinstall BalArm")
    return Path(where)


def check_siblings() -> None:
    """BalArm's ``baselines`` is the one Python imports (called when ``agents`` is imported)."""
    check_package("baselines")

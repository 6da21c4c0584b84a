"""Warn when this folder also holds another project's ``baselines`` (docs/layout.md, "Package names").

A non-editable ``pip install`` of BalArm beside OpenAI Baselines puts both projects' files into one
``site-packages/baselines/``; the last install's ``__init__.py`` wins and the other project breaks.
"""
from __future__ import annotations

import warnings
from pathlib import Path

__all__ = ["FOREIGN", "warn_if_mixed"]

FOREIGN = ("run.py", "logger.py", "common", "ppo2", "deepq", "a2c", "her")   # OpenAI Baselines' top level


def warn_if_mixed() -> list[str]:
    here = Path(__file__).resolve().parent
    found = [f for f in FOREIGN if (here / f).exists()]
    if found:
        warnings.warn(f"{here} holds BalArm's baselines and also {found}, which look like OpenAI Baselines' "
                      "files (both projects install a 'baselines' package); use separate virtual environments",
                      RuntimeWarning, stacklevel=2)
    return found

"""Shared pieces of the test suite: paths, optional-dependency flags, the tiny distillation budget.

``pyproject.toml`` puts the repository root and ``tests/`` on ``sys.path`` (``pythonpath``), so both
``pytest`` and ``python -m pytest`` from the root collect the suite, and test modules import these names
with ``from conftest import ROOT``.  Markers: ``slow`` (subprocess training, PostgreSQL, RLlib, fresh-cache
processes; ``make test-fast`` skips them) and ``expensive`` (training to target; only ``make test-all``).
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
PY = sys.executable
HAVE_RAY = importlib.util.find_spec("ray") is not None
HAVE_TORCHRL = importlib.util.find_spec("torchrl") is not None

# agents.distill on a budget of seconds: two BC episodes, one DAgger episode of 40 steps, a short teacher.
TINY = ["--env", "BalArmRandom-v0", "--bc-episodes", "2", "--episodes", "1", "--max-steps", "40", "--epochs", "20",
        "--eval-episodes", "0", "--teacher-kwargs", '{"horizon": 20, "reset_iterations": 5}',
        "--env-kwargs", '{"observe_action": true}', "--noise", "0.1", "--label-iterations", "2"]

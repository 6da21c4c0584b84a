"""Classical baselines for BalArm: the paper's PI (+ hydraulic logic), a passive hold and a model-based
controller, and two model-predictive controllers (``mpc``: from the sensors; ``mpc-oracle``: the upper
bound that reads the true task from its env), and ``limit``, the non-causal optimum of each episode (the
benchmark's true floor). ``make_controller(name, env)`` builds one with the tuned
gains of ``gains.json``.

Layer: ``baselines`` builds on ``balarm_env`` (its physics, observation layout and harness) and imports
nothing from ``agents``.

``baselines`` is also OpenAI Baselines' name: ``agents`` (and the ``balarm`` command) check that this is
the one Python finds, and this module warns if its folder also holds OpenAI Baselines' files (docs/layout.md,
"Package names")."""
from __future__ import annotations

from ._clash import warn_if_mixed

warn_if_mixed()

import json
from pathlib import Path
from typing import Any

from .controllers import (
    Controller,
    EnvLike,
    ModelBased,
    Passive,
    PIFixed,
    PIHydraulic,
    PIHydraulicFiltered,
    action_dim_of,
)
from .mpc import MPC, MPCOracle
from .mpc.limit import Limit

__all__ = ["CONTROLLERS", "make_controller", "tuned_gains", "Controller", "Passive", "PIFixed",
           "PIHydraulic", "PIHydraulicFiltered", "ModelBased", "MPC", "MPCOracle", "Limit"]

CONTROLLERS: dict[str, type[Controller]] = {c.name: c for c in (Passive, PIFixed, PIHydraulic, ModelBased, MPC,
                                                                 MPCOracle)}
CONTROLLERS[PIHydraulicFiltered.name] = PIHydraulicFiltered   # not the paper's: its valve logic on a low-passed e
CONTROLLERS[Limit.name] = Limit   # not a controller: the non-causal optimum, the benchmark's floor
GAINS_FILE = Path(__file__).with_name("gains.json")


def tuned_gains(name: str) -> dict[str, Any]:
    """The gains recorded by the tuning sweep (``balarm tune-baselines``), or {} if none."""
    if not GAINS_FILE.exists():
        return {}
    data = json.loads(GAINS_FILE.read_text())
    return dict(data.get(name, {}).get("gains", {}))


def make_controller(name: str, env: EnvLike = "BalArm-v1", **gains: Any) -> Controller:
    """A controller by name, for the action space of ``env`` (an env id, an env or an action space), with
    tuned gains overridden by ``gains``."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; known: {sorted(CONTROLLERS)}")
    return CONTROLLERS[name](action_dim=action_dim_of(env), **{**tuned_gains(name), **gains})

"""BalArm physics: parameters, main-arm motions, the compiled model and the paper's constraint method.

``docs/model.md`` defines the system, and lists the paper's errata and what this package does instead.
"""
from .model import (
    DEFAULT_DT,
    DEFAULT_SUBSTEP,
    Equilibrium,
    Sensors,
    Simulator,
    arm_moments,
    bias_forces,
    body_points,
    mass_matrix,
    mechanical_energy,
    static_equilibrium,
)
from .motion import MotionPlan, Segment, paper_motion
from .params import VALVE_MODES, Params
from .scenario import Scenario, paper_scenario

__all__ = [
    "Params", "VALVE_MODES", "MotionPlan", "Segment", "paper_motion", "DEFAULT_DT", "DEFAULT_SUBSTEP",
    "Equilibrium", "Sensors", "Simulator", "arm_moments", "bias_forces", "body_points", "mass_matrix",
    "mechanical_energy", "static_equilibrium", "Scenario", "paper_scenario",
]

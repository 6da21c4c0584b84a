"""The paper's scenario (docs/model.md) and the generic task description the environments reset to."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from .motion import MotionPlan, paper_motion

__all__ = ["Scenario", "paper_scenario"]


@dataclass(frozen=True)
class Scenario:
    """A task: the main-arm plan, the compensating arm's start angle and the bellows' start fill."""

    plan: MotionPlan = field(default_factory=paper_motion)
    q3_start: float = 0.0          # compensating joint [rad] (0: link at beta1 = 110° in the base frame)
    fluid_start: float = 5.0       # bellows fluid [kg] (Table 1's 5 kg tip mass)
    duration: float = 10.0         # episode length [s]

    def __post_init__(self) -> None:
        if not isinstance(self.plan, MotionPlan):
            raise TypeError(f"Scenario.plan must be a MotionPlan, got {type(self.plan).__name__}")
        for name in ("q3_start", "fluid_start", "duration"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"Scenario.{name} must be finite")
        if self.duration <= 0:
            raise ValueError(f"Scenario.duration must be > 0, got {self.duration}")
        if self.fluid_start < 0:
            raise ValueError(f"Scenario.fluid_start must be >= 0, got {self.fluid_start}")


def paper_scenario() -> Scenario:
    """Link 1 vertical, SRM horizontal away from the compensating arm, q3 = 0, 5 kg bellows; SRM turns +50°."""
    return Scenario()

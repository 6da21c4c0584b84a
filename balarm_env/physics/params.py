"""Physical parameters of the BalArm system (``docs/model.md``, "Parameters").

:class:`Params` holds the *primary* quantities only: masses, lengths, spring constants and the hydraulic
limits. Everything that follows from them (link inertias, the base inertia, the total mass) is a property
computed on demand, so a derived value can never disagree with the values it comes from.

Angles are in radians. The defaults are the model's (docs/model.md): the paper's Table 1 plus the values it marks
*assumed* (base plate size, pivot radii, springs' dampers, the sump position, the bellows' dry mass).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Params", "VALVE_MODES"]

VALVE_MODES = ("proportional", "bang_bang")

_DEG = math.pi / 180.0

# (field, rule) pairs checked by Params.__post_init__; rules: "pos" > 0, "nonneg" >= 0.
_POSITIVE = (
    "base_mass", "base_length", "base_height",
    "link1_mass", "link1_length", "link2_mass", "link2_length",
    "comp_mass", "comp_length", "link_width",
    "main_pivot_radius", "comp_pivot_radius",
    "spring_k1", "spring_k2", "spring_h1", "spring_h2",
    "tau_max", "bellows_capacity",
)
_NONNEGATIVE = (
    "gravity", "payload_mass", "tip_dry_mass", "damper_c1", "damper_c2",
    "stop_stiffness", "stop_damping", "fluid_inventory", "max_flow", "valve_tau",
)


@dataclass(frozen=True)
class Params:
    """Parameters of the base, the two-link main arm, the compensating arm and the hydraulic plant.

    All fields are SI (kg, m, s, N, rad). Defaults are the model's (docs/model.md). Construction validates every
    field and raises :class:`ValueError` naming the offending field; use :meth:`replace` to derive a variant.
    """

    gravity: float = 9.81
    # base: rigid plate (length x height *assumed*), COM guided vertically
    base_mass: float = 3.0
    base_length: float = 0.5
    base_height: float = 0.1
    # main arm: link 1 (long reach arm), link 2 (short reach arm, SRM), payload at link 2's tip
    link1_mass: float = 5.530
    link1_length: float = 1.0
    link1_com: float = 0.5
    link2_mass: float = 1.106
    link2_length: float = 0.2
    link2_com: float = 0.1
    payload_mass: float = 10.0
    # compensating link; the bellows (dry mass + fluid) is a point mass at its tip
    comp_mass: float = 3.871
    comp_length: float = 0.7
    comp_com: float = 0.35
    tip_dry_mass: float = 0.0
    link_width: float = 0.085
    # pivots in the base frame: radius and angle from the base COM
    main_pivot_radius: float = 0.05
    main_pivot_angle: float = 70.0 * _DEG
    comp_pivot_radius: float = 0.05
    comp_pivot_angle: float = 110.0 * _DEG
    # half-car suspension: springs/dampers at x = +h1 (main-arm side) and x = -h2
    spring_k1: float = 40_000.0
    spring_k2: float = 40_000.0
    damper_c1: float = 400.0
    damper_c2: float = 400.0
    spring_h1: float = 0.2
    spring_h2: float = 0.2
    # compensating joint: torque limit and travel with stiff spring-damper end stops
    tau_max: float = 80.0
    q3_min: float = -70.0 * _DEG
    q3_max: float = 80.0 * _DEG
    stop_stiffness: float = 5_000.0
    stop_damping: float = 60.0
    # hydraulic plant
    fluid_inventory: float = 6.0
    bellows_capacity: float = 6.0
    max_flow: float = 0.5
    valve_tau: float = 0.05
    valve_mode: str = "proportional"
    bang_bang_threshold: float = 1.0 / 3.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "valve_mode":
                if v not in VALVE_MODES:
                    raise ValueError(f"Params.valve_mode must be one of {VALVE_MODES}, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ValueError(f"Params.{f.name} must be a real number, got {type(v).__name__} {v!r}")
            if not math.isfinite(float(v)):
                raise ValueError(f"Params.{f.name} must be finite, got {v!r}")
        for name in _POSITIVE:
            if getattr(self, name) <= 0.0:
                raise ValueError(f"Params.{name} must be > 0, got {getattr(self, name)!r}")
        for name in _NONNEGATIVE:
            if getattr(self, name) < 0.0:
                raise ValueError(f"Params.{name} must be >= 0, got {getattr(self, name)!r}")
        for com, length in (("link1_com", "link1_length"), ("link2_com", "link2_length"),
                            ("comp_com", "comp_length")):
            if not 0.0 <= getattr(self, com) <= getattr(self, length):
                raise ValueError(f"Params.{com} must lie in [0, {length}={getattr(self, length)}], "
                                 f"got {getattr(self, com)!r}")
        if not self.q3_min < self.q3_max:
            raise ValueError(f"Params.q3_min ({self.q3_min}) must be below Params.q3_max ({self.q3_max})")
        if not 0.0 < self.bang_bang_threshold < 1.0:
            raise ValueError(f"Params.bang_bang_threshold must lie in (0, 1), got {self.bang_bang_threshold!r}")
        if self.fluid_max <= 0.0:
            raise ValueError("Params.fluid_inventory must be > 0 for the bellows to hold any fluid "
                             f"(got {self.fluid_inventory!r})")

    # ---- derived quantities (never stored) ----
    @staticmethod
    def _bar_inertia(mass: float, length: float, width: float) -> float:
        return mass * (length * length + width * width) / 12.0

    @property
    def base_inertia(self) -> float:
        """I_b = M_b (l² + h²) / 12 about the base COM [kg·m²]."""
        return self._bar_inertia(self.base_mass, self.base_length, self.base_height)

    @property
    def link1_inertia(self) -> float:
        return self._bar_inertia(self.link1_mass, self.link1_length, self.link_width)

    @property
    def link2_inertia(self) -> float:
        return self._bar_inertia(self.link2_mass, self.link2_length, self.link_width)

    @property
    def comp_inertia(self) -> float:
        return self._bar_inertia(self.comp_mass, self.comp_length, self.link_width)

    @property
    def total_mass(self) -> float:
        """Mass of the whole system; constant, since fluid only moves between sump and bellows [kg]."""
        return (self.base_mass + self.link1_mass + self.link2_mass + self.payload_mass
                + self.comp_mass + self.tip_dry_mass + self.fluid_inventory)

    @property
    def fluid_max(self) -> float:
        """Most fluid the bellows can hold: its capacity, or the whole inventory if that is less [kg]."""
        return min(self.bellows_capacity, self.fluid_inventory)

    @property
    def pitch_stiffness(self) -> float:
        """k1 h1² + k2 h2² (docs/model.md; the paper's Eq. 11 prints a minus sign) [N·m/rad]."""
        return self.spring_k1 * self.spring_h1 ** 2 + self.spring_k2 * self.spring_h2 ** 2

    def replace(self, **changes: Any) -> Params:
        """A copy with some fields changed (validated). Unknown names raise ``TypeError``."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - names)
        if unknown:
            raise TypeError(f"Params has no field(s) {unknown}; valid fields: {sorted(names)}")
        return dataclasses.replace(self, **changes)

    def to_array(self) -> np.ndarray:
        """The flat float64 array the compiled kernel reads (layout in :mod:`balarm_env.physics.kernel`)."""
        from . import kernel as k

        a = np.zeros(k.NP, dtype=np.float64)
        a[k.P_G] = self.gravity
        a[k.P_MB] = self.base_mass
        a[k.P_IB] = self.base_inertia
        a[k.P_M1], a[k.P_L1], a[k.P_LC1], a[k.P_I1] = (self.link1_mass, self.link1_length,
                                                       self.link1_com, self.link1_inertia)
        a[k.P_M2], a[k.P_L2], a[k.P_LC2], a[k.P_I2] = (self.link2_mass, self.link2_length,
                                                       self.link2_com, self.link2_inertia)
        a[k.P_MP] = self.payload_mass
        a[k.P_M3], a[k.P_L3], a[k.P_LC3], a[k.P_I3] = (self.comp_mass, self.comp_length,
                                                       self.comp_com, self.comp_inertia)
        a[k.P_MTIP] = self.tip_dry_mass
        a[k.P_R0], a[k.P_PHI0] = self.main_pivot_radius, self.main_pivot_angle
        a[k.P_RS1], a[k.P_BETA1] = self.comp_pivot_radius, self.comp_pivot_angle
        a[k.P_K1], a[k.P_K2] = self.spring_k1, self.spring_k2
        a[k.P_C1], a[k.P_C2] = self.damper_c1, self.damper_c2
        a[k.P_H1], a[k.P_H2] = self.spring_h1, self.spring_h2
        a[k.P_TAUMAX] = self.tau_max
        a[k.P_Q3MIN], a[k.P_Q3MAX] = self.q3_min, self.q3_max
        a[k.P_KSTOP], a[k.P_CSTOP] = self.stop_stiffness, self.stop_damping
        a[k.P_INV] = self.fluid_inventory
        a[k.P_MFMAX] = self.fluid_max
        a[k.P_QMAX] = self.max_flow
        a[k.P_TAUV] = self.valve_tau
        a[k.P_BANG] = 1.0 if self.valve_mode == "bang_bang" else 0.0
        a[k.P_BANGTH] = self.bang_bang_threshold
        return a

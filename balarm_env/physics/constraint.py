"""The paper's simultaneous-constraint method (its Eqs. 1-10), rederived with the errata fixed.

For a *clamped* base (fixed position and pitch), the motion of each arm is known, and Newton-Euler for
each link gives a sparse linear system ``[A]{x} = {b}`` in the link accelerations, the joint forces, the
joint torques and the moment the arm exerts on the base. This module builds and solves those systems
with plain numpy, from the link geometry alone. It is a documented piece of the paper, and an independent
check of the Lagrangian model in :mod:`balarm_env.physics.kernel` (see ``tests/test_physics.py``,
``test_constraint_method_matches_model_for_clamped_base_along_trajectory``).

Differences from the paper's printed system (docs/model.md, "The paper's errata"):

* Rows 13-14 are new: the paper has no Euler (rotational) equation for the links, so it cannot give the
  servo torques and omits the links' rotary inertia I*alpha from the reaction moment.
* The reaction moment (the paper's row 13, Eq. 8) is the moment of the forces the base applies, taken
  about the base COM: T = -(r_pivot x F_01) - tau_1. The paper's row 13 of B omits the payload's weight
  (it has M1 g r_p1x + M2 g r_p2x only); here gravity enters through each body's Newton equation.
* The compensating arm (the paper's Eq. 10) prints 7 rows against 8 unknowns, labels the unknowns
  beta''_s2x..., and mixes l_sc1 and l_sc2 on its right-hand side. Here it is the same construction as
  the main arm: 4 kinematic rows (link COM and tip accelerations), 4 Newton rows, 1 Euler row, 1 moment.

Sign conventions are the model's (docs/model.md): x right, y up, angles and moments counter-clockwise positive.
``F_ij`` is the force that body i exerts on body j; the servo torque tau_j acts on link j from the body
before it (the base for link 1 and the compensating link).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .params import Params

__all__ = ["MainArmSolution", "CompArmSolution", "main_arm_constraint", "comp_arm_constraint"]

MAIN_UNKNOWNS = ("a1x", "a1y", "a2x", "a2y", "apx", "apy", "F01x", "F01y", "F12x", "F12y",
                 "F2px", "F2py", "tau1", "tau2", "T_main")
COMP_UNKNOWNS = ("a3x", "a3y", "atx", "aty", "F03x", "F03y", "F3tx", "F3ty", "tau3", "T_comp")


def _e(a: float) -> np.ndarray:
    return np.array([math.cos(a), math.sin(a)])


def _perp(a: float) -> np.ndarray:
    return np.array([-math.sin(a), math.cos(a)])


@dataclass(frozen=True)
class MainArmSolution:
    A: np.ndarray
    b: np.ndarray
    x: np.ndarray

    def __getitem__(self, name: str) -> float:
        return float(self.x[MAIN_UNKNOWNS.index(name)])


@dataclass(frozen=True)
class CompArmSolution:
    A: np.ndarray
    b: np.ndarray
    x: np.ndarray

    def __getitem__(self, name: str) -> float:
        return float(self.x[COMP_UNKNOWNS.index(name)])


def main_arm_constraint(theta: float, q: Sequence[float] | np.ndarray, qd: Sequence[float] | np.ndarray,
                        qdd: Sequence[float] | np.ndarray, params: Params | None = None) -> MainArmSolution:
    """Solve the main arm's 15x15 constraint system for a base clamped at pitch ``theta``.

    q, qd, qdd: the main joints' angles, rates and accelerations [q1, q2] (relative angles).
    """
    p = Params() if params is None else params
    g = p.gravity
    a1 = theta + p.main_pivot_angle + q[0]
    a2 = a1 + q[1]
    w1, w2 = qd[0], qd[0] + qd[1]
    al1, al2 = qdd[0], qdd[0] + qdd[1]
    r0 = p.main_pivot_radius * _e(theta + p.main_pivot_angle)   # pivot, from the base COM
    rc1 = r0 + p.link1_com * _e(a1)                             # link 1 COM
    rj2 = r0 + p.link1_length * _e(a1)                          # joint 2
    rc2 = rj2 + p.link2_com * _e(a2)                            # link 2 COM
    rpl = rj2 + p.link2_length * _e(a2)                         # payload
    m1, m2, mp = p.link1_mass, p.link2_mass, p.payload_mass
    # kinematics (the paper's Eqs. 2-4): a = sum_k l_k (alpha_k e_perp - omega_k^2 e)

    def k1(length: float) -> np.ndarray:
        return np.asarray(length * (al1 * _perp(a1) - w1 * w1 * _e(a1)))

    def k2(length: float) -> np.ndarray:
        return np.asarray(length * (al2 * _perp(a2) - w2 * w2 * _e(a2)))

    acc1 = k1(p.link1_com)
    acc2 = k1(p.link1_length) + k2(p.link2_com)
    accp = k1(p.link1_length) + k2(p.link2_length)
    A = np.zeros((15, 15))
    b = np.zeros(15)
    ix = {n: i for i, n in enumerate(MAIN_UNKNOWNS)}
    for row, (name, val) in enumerate(zip(("a1x", "a1y", "a2x", "a2y", "apx", "apy"),
                                          (*acc1, *acc2, *accp))):
        A[row, ix[name]] = 1.0
        b[row] = val
    # Newton: link 1: F01 - F12 - m1 g = m1 a1; link 2: F12 - F2p - m2 g = m2 a2; payload: F2p - mp g = mp ap
    for c, axis in enumerate("xy"):
        grav = (0.0, 1.0)[c]
        r = 6 + c
        A[r, ix["F01" + axis]], A[r, ix["F12" + axis]], A[r, ix["a1" + axis]] = 1.0, -1.0, -m1
        b[r] = m1 * g * grav
        r = 8 + c
        A[r, ix["F12" + axis]], A[r, ix["F2p" + axis]], A[r, ix["a2" + axis]] = 1.0, -1.0, -m2
        b[r] = m2 * g * grav
        r = 10 + c
        A[r, ix["F2p" + axis]], A[r, ix["ap" + axis]] = 1.0, -mp
        b[r] = mp * g * grav
    # Euler about each link's COM: link 1: tau1 - tau2 + (r0-rc1) x F01 + (rj2-rc1) x (-F12) = I1 al1
    d0, d2 = r0 - rc1, rj2 - rc1
    A[12, ix["tau1"]], A[12, ix["tau2"]] = 1.0, -1.0
    A[12, ix["F01x"]], A[12, ix["F01y"]] = -d0[1], d0[0]
    A[12, ix["F12x"]], A[12, ix["F12y"]] = d2[1], -d2[0]
    b[12] = p.link1_inertia * al1
    # link 2: tau2 + (rj2-rc2) x F12 + (rpl-rc2) x (-F2p) = I2 al2
    d1, dp = rj2 - rc2, rpl - rc2
    A[13, ix["tau2"]] = 1.0
    A[13, ix["F12x"]], A[13, ix["F12y"]] = -d1[1], d1[0]
    A[13, ix["F2px"]], A[13, ix["F2py"]] = dp[1], -dp[0]
    b[13] = p.link2_inertia * al2
    # moment on the base about its COM: T_main = -(r0 x F01) - tau1
    A[14, ix["T_main"]] = 1.0
    A[14, ix["F01x"]], A[14, ix["F01y"]] = -r0[1], r0[0]
    A[14, ix["tau1"]] = 1.0
    x = np.linalg.solve(A, b)
    return MainArmSolution(A, b, x)


def comp_arm_constraint(theta: float, q3: float, q3d: float, q3dd: float, fluid_mass: float,
                        params: Params | None = None) -> CompArmSolution:
    """Solve the compensating arm's 10x10 constraint system for a base clamped at pitch ``theta``."""
    p = Params() if params is None else params
    g = p.gravity
    a3 = theta + p.comp_pivot_angle + q3
    rs = p.comp_pivot_radius * _e(theta + p.comp_pivot_angle)
    rc3 = rs + p.comp_com * _e(a3)
    rt = rs + p.comp_length * _e(a3)
    m3, mt = p.comp_mass, p.tip_dry_mass + fluid_mass

    def kin(length: float) -> np.ndarray:
        return np.asarray(length * (q3dd * _perp(a3) - q3d * q3d * _e(a3)))

    A = np.zeros((10, 10))
    b = np.zeros(10)
    ix = {n: i for i, n in enumerate(COMP_UNKNOWNS)}
    for row, (name, val) in enumerate(zip(("a3x", "a3y", "atx", "aty"), (*kin(p.comp_com), *kin(p.comp_length)))):
        A[row, ix[name]] = 1.0
        b[row] = val
    for c, axis in enumerate("xy"):
        grav = (0.0, 1.0)[c]
        r = 4 + c
        A[r, ix["F03" + axis]], A[r, ix["F3t" + axis]], A[r, ix["a3" + axis]] = 1.0, -1.0, -m3
        b[r] = m3 * g * grav
        r = 6 + c
        A[r, ix["F3t" + axis]], A[r, ix["at" + axis]] = 1.0, -mt
        b[r] = mt * g * grav
    d0, dt = rs - rc3, rt - rc3
    A[8, ix["tau3"]] = 1.0
    A[8, ix["F03x"]], A[8, ix["F03y"]] = -d0[1], d0[0]
    A[8, ix["F3tx"]], A[8, ix["F3ty"]] = dt[1], -dt[0]
    b[8] = p.comp_inertia * q3dd
    A[9, ix["T_comp"]] = 1.0
    A[9, ix["F03x"]], A[9, ix["F03y"]] = -rs[1], rs[0]
    A[9, ix["tau3"]] = 1.0
    x = np.linalg.solve(A, b)
    return CompArmSolution(A, b, x)

"""An independent formulation of the BalArm kinematics, for the tests only.

It knows nothing of the kernel: it writes each body's world position from the model's geometry (docs/model.md), and gets
Jacobians by complex-step differentiation of those positions (exact to rounding). From them it builds
M = sum m J^T J + I Jw^T Jw and b = sum m J^T (J'q' + g y_hat), and the gravity potential's Hessian.
"""
from __future__ import annotations

import numpy as np

from balarm_env.physics import Params


def bodies(params: Params, fluid_mass: float):
    """(mass, rotary inertia, angle-selector over q) for every body; position function below."""
    p = params
    sump = p.fluid_inventory - fluid_mass
    return [
        ("base", p.base_mass + sump, p.base_inertia, np.array([0, 1, 0, 0, 0.0])),
        ("link1", p.link1_mass, p.link1_inertia, np.array([0, 1, 1, 0, 0.0])),
        ("link2", p.link2_mass, p.link2_inertia, np.array([0, 1, 1, 1, 0.0])),
        ("payload", p.payload_mass, 0.0, None),
        ("comp", p.comp_mass, p.comp_inertia, np.array([0, 1, 0, 0, 1.0])),
        ("tip", p.tip_dry_mass + fluid_mass, 0.0, None),
    ]


def position(name: str, q, p: Params):
    """World position of a body's COM; works for complex q (complex-step differentiation)."""
    y, th, q1, q2, q3 = q
    e = lambda a: np.array([np.cos(a), np.sin(a)])  # noqa: E731
    base = np.array([0.0 * y, y])
    piv = base + p.main_pivot_radius * e(th + p.main_pivot_angle)
    a1 = th + p.main_pivot_angle + q1
    a2 = a1 + q2
    cpiv = base + p.comp_pivot_radius * e(th + p.comp_pivot_angle)
    a3 = th + p.comp_pivot_angle + q3
    return {
        "base": lambda: base,
        "link1": lambda: piv + p.link1_com * e(a1),
        "link2": lambda: piv + p.link1_length * e(a1) + p.link2_com * e(a2),
        "payload": lambda: piv + p.link1_length * e(a1) + p.link2_length * e(a2),
        "comp": lambda: cpiv + p.comp_com * e(a3),
        "tip": lambda: cpiv + p.comp_length * e(a3),
    }[name]()


def jacobian(name, q, p, h=1e-30):
    q = np.asarray(q, dtype=complex)
    J = np.empty((2, 5))
    for j in range(5):
        dq = np.zeros(5, dtype=complex)
        dq[j] = 1j * h
        J[:, j] = np.imag(position(name, q + dq, p)) / h
    return J


def directional_velocity(name, q, v, p, h=1e-30):
    """J(q) v by one complex step along v."""
    return np.imag(position(name, np.asarray(q, dtype=complex) + 1j * h * np.asarray(v), p)) / h


def velocity_product(name, q, qd, p, s=1e-3):
    """J'(q, q') q' = d/ds [J(q + s q') q'] at s = 0, by a 4th-order central difference in s."""
    q = np.asarray(q, float)
    qd = np.asarray(qd, float)
    f = lambda k: directional_velocity(name, q + k * s * qd, qd, p)  # noqa: E731
    return (-f(2) + 8 * f(1) - 8 * f(-1) + f(-2)) / (12 * s)


def mass_matrix_ref(q, fluid_mass, p: Params):
    M = np.zeros((5, 5))
    for name, m, inertia, sel in bodies(p, fluid_mass):
        J = jacobian(name, q, p)
        M += m * J.T @ J
        if sel is not None:
            M += inertia * np.outer(sel, sel)
    return M


def bias_ref(q, qd, fluid_mass, p: Params):
    b = np.zeros(5)
    for name, m, _inertia, _sel in bodies(p, fluid_mass):
        J = jacobian(name, q, p)
        acc = velocity_product(name, q, qd, p) + np.array([0.0, p.gravity])
        b += m * J.T @ acc
    return b


def gravity_hessian(q, fluid_mass, p: Params, h=1e-4):
    """d²V_g/dq² by central differences of the complex-step gradient of V_g = sum m g y."""
    def grad(qq):
        g = np.zeros(5)
        for name, m, _i, _s in bodies(p, fluid_mass):
            g += m * p.gravity * jacobian(name, qq, p)[1]
        return g
    H = np.empty((5, 5))
    for j in range(5):
        d = np.zeros(5)
        d[j] = h
        H[:, j] = (-grad(q + 2 * d) + 8 * grad(q + d) - 8 * grad(q - d) + grad(q - 2 * d)) / (12 * h)
    return 0.5 * (H + H.T)


def level_base_moments(p: Params, q1, q2, q3, fluid_mass):
    """Static moments on a level base at rest, from the bodies' horizontal positions (arrays broadcast):
    (gravity moment of the main arm about the base reference point, the same of the compensating arm, the
    gravity torque joint 3 must hold).  A body of mass m at horizontal position x relative to a point
    pulls with moment m g x about it (the sign convention is irrelevant to margins: all three share it)."""
    q1, q2, q3, mf = np.broadcast_arrays(*(np.asarray(v, float) for v in (q1, q2, q3, fluid_mass)))
    a1 = p.main_pivot_angle + q1
    a2 = a1 + q2
    a3 = p.comp_pivot_angle + q3
    piv = p.main_pivot_radius * np.cos(p.main_pivot_angle)
    cpiv = p.comp_pivot_radius * np.cos(p.comp_pivot_angle)
    x_l1 = piv + p.link1_com * np.cos(a1)
    x_l2 = piv + p.link1_length * np.cos(a1) + p.link2_com * np.cos(a2)
    x_pay = piv + p.link1_length * np.cos(a1) + p.link2_length * np.cos(a2)
    x_comp = cpiv + p.comp_com * np.cos(a3)
    x_tip = cpiv + p.comp_length * np.cos(a3)
    g = p.gravity
    main = g * (p.link1_mass * x_l1 + p.link2_mass * x_l2 + p.payload_mass * x_pay)
    m_tip = p.tip_dry_mass + mf
    comp = g * (p.comp_mass * x_comp + m_tip * x_tip)
    hold = g * (p.comp_mass * (x_comp - cpiv) + m_tip * (x_tip - cpiv))
    return main, comp, hold


def balance_margin_ref(p: Params, q1_t, q2_t, n_q3: int = 121):
    """The documented balanceability margin [N m]: how far -T_main(t) along the plan stays inside the moments
    the compensating arm can hold statically (q3 over its travel, n_q3 points; an empty or a full bellows;
    holding torque within tau_max). Negative: some instant cannot be balanced."""
    q3 = np.linspace(p.q3_min, p.q3_max, n_q3)
    reach = []
    for mf in (0.0, p.fluid_max):
        _, comp, hold = level_base_moments(p, 0.0, 0.0, q3, mf)
        reach.extend(comp[np.abs(hold) <= p.tau_max])
    lo, hi = min(reach), max(reach)
    need = -level_base_moments(p, q1_t, q2_t, 0.0, 0.0)[0]
    return float(min((need - lo).min(), (hi - need).min()))

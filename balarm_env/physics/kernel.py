"""The one compiled physics kernel of BalArm.

Everything that simulates the system calls into this module: the public model API
(:mod:`balarm_env.physics.model`), the single environment, the vector environment and the baselines.
Nothing else writes the equations of motion.

Layouts (all float64, C-contiguous):

* parameter array ``p`` of length :data:`NP`, built by :meth:`Params.to_array`; indices ``P_*`` below.
* generalised coordinates ``q = [y, theta, q1, q2, q3]`` (MODEL.md's order).
* simulation state ``x`` of length :data:`NX`:
  ``[y, theta, q3, ydot, thetadot, q3dot, fluid_mass, valve_opening]``.
  The sump holds ``fluid_inventory - fluid_mass``: one number stores the fluid, so sump + bellows equals
  the inventory by construction.
* main-arm plan ``plan`` of shape ``(2, K, 5)``: for each main joint (q1, q2), K segments
  ``[t_start, t_end, q_from, q_to, shape]`` in time order (shape 0 = cycloidal, 1 = quintic). Before the
  first segment the joint holds ``q_from`` of segment 0, between and after segments it holds the last
  ``q_to``. Unused rows have ``t_start = inf``.
* sensor row of length :data:`NS`, indices ``S_*`` below.

Model (MODEL.md): Lagrange's equations ``M(q, m_f) q'' + b(q, q', m_f) = Q`` for the base (bounce y,
pitch theta), the main arm driven along its plan by ideal servos, and the compensating joint driven by
the torque tau3. ``b`` collects Coriolis, centrifugal and gravity terms; ``Q`` holds the suspension, the
joint torques and the compensating joint's end stops. The fluid moves with the body that holds it and
its flow momentum is neglected, so a change of m_f changes ``M`` and ``b`` but adds no thrust term.

``M`` and ``b`` are assembled body by body from point-mass Jacobians (Kane's form of Lagrange's
equations). A body's Jacobian column is (0, 1) for y and perp(s) for each angle it turns with, where the
lever s runs from the joint that coordinate turns to the body's COM (for theta, from the base COM); the
bodies are link 1, link 2 and the payload (main arm), and the compensating link and its tip (bellows).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# ---- parameter array layout ----
P_G = 0
P_MB = 1
P_IB = 2
P_M1 = 3
P_L1 = 4
P_LC1 = 5
P_I1 = 6
P_M2 = 7
P_L2 = 8
P_LC2 = 9
P_I2 = 10
P_MP = 11
P_M3 = 12
P_L3 = 13
P_LC3 = 14
P_I3 = 15
P_MTIP = 16
P_R0 = 17
P_PHI0 = 18
P_RS1 = 19
P_BETA1 = 20
P_K1 = 21
P_K2 = 22
P_C1 = 23
P_C2 = 24
P_H1 = 25
P_H2 = 26
P_TAUMAX = 27
P_Q3MIN = 28
P_Q3MAX = 29
P_KSTOP = 30
P_CSTOP = 31
P_INV = 32
P_MFMAX = 33
P_QMAX = 34
P_TAUV = 35
P_BANG = 36
P_BANGTH = 37
NP = 38

# ---- state layout ----
X_Y = 0
X_TH = 1
X_Q3 = 2
X_YD = 3
X_THD = 4
X_Q3D = 5
X_MF = 6
X_OPEN = 7
NX = 8

# ---- sensor layout ----
S_TARMS = 0   # moment of both arms on the base about its COM, I_b theta'' - (suspension moment) [N m]
S_TMAIN = 1   # main arm's share [N m]
S_TCOMP = 2   # compensating arm's share [N m]
S_FARM = 3    # vertical force of both arms on the base [N]
S_TAU1 = 4    # main-arm servo torque at joint 1 [N m]
S_TAU2 = 5    # main-arm servo torque at joint 2 [N m]
S_TSTOP = 6   # end-stop torque on the compensating joint [N m]
S_YDD = 7     # base vertical acceleration [m/s^2]
S_THDD = 8    # base pitch acceleration [rad/s^2]
S_Q3DD = 9    # compensating joint acceleration [rad/s^2]
S_FLOW = 10   # fluid mass flow into the bellows [kg/s]
S_TAU3 = 11   # compensating joint torque actually applied (after saturation) [N m]
NS = 12

NB = 5   # bodies with mass on the arms: link1, link2, payload, comp link, tip
NQ = 5   # generalised coordinates

# ---- workspace layout (one float64 buffer per kernel call, reused for every system and substep) ----
_W_M = 0                       # mass matrix                        NQ*NQ
_W_B = _W_M + NQ * NQ          # bias forces                        NQ
_W_JX = _W_B + NQ              # Jacobians, x rows                  NB*NQ
_W_JY = _W_JX + NB * NQ        # Jacobians, y rows                  NB*NQ
_W_AX = _W_JY + NB * NQ        # velocity-product accelerations     NB
_W_AY = _W_AX + NB
_W_RX = _W_AY + NB             # COM positions relative to base COM NB
_W_RY = _W_RX + NB
_W_Q = _W_RY + NB              # q, qdot, qddot                     3*NQ
_W_K = _W_Q + 3 * NQ           # RK4 stages and scratch state       6*NX
_W_OUT = _W_K + 6 * NX         # per-evaluation outputs             NS
_W_MASS = _W_OUT + NS          # body masses                        NB
_W_INER = _W_MASS + NB         # body rotational inertias           NB
_W_R = _W_INER + NB            # free-block right-hand side, solution 6
NW = _W_R + 6


@njit(cache=True)
def new_workspace():
    return np.zeros(NW)


@njit(cache=True)
def plan_eval(plan, j, t):
    """Position, velocity and acceleration of main joint ``j`` at time ``t`` (one function for all three)."""
    q = plan[j, 0, 2]
    for k in range(plan.shape[1]):
        t0 = plan[j, k, 0]
        if t <= t0:  # not started yet (unused rows have t0 = inf)
            break
        t1 = plan[j, k, 1]
        q0 = plan[j, k, 2]
        dq = plan[j, k, 3] - q0
        if t >= t1:
            q = q0 + dq
            continue
        T = t1 - t0
        s = (t - t0) / T
        if plan[j, k, 4] == 0.0:  # cycloidal
            w = 2.0 * math.pi
            f = s - math.sin(w * s) / w
            f1 = 1.0 - math.cos(w * s)
            f2 = w * math.sin(w * s)
        else:  # quintic (minimum-jerk)
            s2 = s * s
            s3 = s2 * s
            f = s3 * (10.0 - 15.0 * s + 6.0 * s2)
            f1 = 30.0 * s2 * (1.0 - 2.0 * s + s2)
            f2 = 60.0 * s * (1.0 - 3.0 * s + 2.0 * s2)
        return q0 + dq * f, dq * f1 / T, dq * f2 / (T * T)
    return q, 0.0, 0.0


@njit(cache=True)
def _store_body(W, b, m, inertia, dx, dy, ax, ay, s1x, s1y, s2x, s2y, s3x, s3y):
    """Record body b: mass, rotary inertia, COM position d and velocity-product acceleration A (both
    relative to the base COM), and its Jacobian columns: (0, 1) for y, perp(lever) for each angle, where
    the lever of coordinate j is the vector from the joint that j turns to the COM (d itself for theta)."""
    W[_W_MASS + b] = m
    W[_W_INER + b] = inertia
    W[_W_RX + b] = dx
    W[_W_RY + b] = dy
    W[_W_AX + b] = ax
    W[_W_AY + b] = ay
    o = b * NQ
    W[_W_JX + o + 0] = 0.0
    W[_W_JY + o + 0] = 1.0
    W[_W_JX + o + 1] = -dy
    W[_W_JY + o + 1] = dx
    W[_W_JX + o + 2] = -s1y
    W[_W_JY + o + 2] = s1x
    W[_W_JX + o + 3] = -s2y
    W[_W_JY + o + 3] = s2x
    W[_W_JX + o + 4] = -s3y
    W[_W_JY + o + 4] = s3x


@njit(cache=True)
def mass_bias(q, qd, mf, p, W):
    """Assemble M (into W[_W_M:]) and b (into W[_W_B:]); also body positions, Jacobians, accelerations.

    With every Jacobian column of a body either (0, 1) (for y) or perp(s) for a lever s, the entries are
    M_yy = total mass, M_yj = sum m s_j,x, M_ij = sum m s_i . s_j (+ rotary inertias), and
    b_y = sum m (A_y + g) (+ base weight), b_j = sum s_j x m (A + g y_hat).
    """
    g = p[P_G]
    th = q[1]
    a0 = th + p[P_PHI0]
    a1 = a0 + q[2]
    a2 = a1 + q[3]
    a3 = th + p[P_BETA1]
    a4 = a3 + q[4]
    w0s = qd[1] * qd[1]
    w1 = qd[1] + qd[2]
    w1s = w1 * w1
    w2 = w1 + qd[3]
    w2s = w2 * w2
    w4 = qd[1] + qd[4]
    w4s = w4 * w4
    c0, s0 = math.cos(a0), math.sin(a0)
    c1, s1 = math.cos(a1), math.sin(a1)
    c2, s2 = math.cos(a2), math.sin(a2)
    c3, s3 = math.cos(a3), math.sin(a3)
    c4, s4 = math.cos(a4), math.sin(a4)
    r0, L1, lc1, L2, lc2 = p[P_R0], p[P_L1], p[P_LC1], p[P_L2], p[P_LC2]
    rs1, L3, lc3 = p[P_RS1], p[P_L3], p[P_LC3]
    m1, m2, mpl, m3, mt = p[P_M1], p[P_M2], p[P_MP], p[P_M3], p[P_MTIP] + mf
    I1, I2, I3 = p[P_I1], p[P_I2], p[P_I3]
    # joints and their velocity-product accelerations
    px, py = r0 * c0, r0 * s0
    pax, pay = -r0 * w0s * c0, -r0 * w0s * s0
    ex, ey = px + L1 * c1, py + L1 * s1
    eax, eay = pax - L1 * w1s * c1, pay - L1 * w1s * s1
    sx, sy = rs1 * c3, rs1 * s3
    sax, say = -rs1 * w0s * c3, -rs1 * w0s * s3
    # bodies: link 1, link 2, payload (main arm); compensating link, tip (compensating arm)
    _store_body(W, 0, m1, I1, px + lc1 * c1, py + lc1 * s1, pax - lc1 * w1s * c1, pay - lc1 * w1s * s1,
                lc1 * c1, lc1 * s1, 0.0, 0.0, 0.0, 0.0)
    _store_body(W, 1, m2, I2, ex + lc2 * c2, ey + lc2 * s2, eax - lc2 * w2s * c2, eay - lc2 * w2s * s2,
                ex - px + lc2 * c2, ey - py + lc2 * s2, lc2 * c2, lc2 * s2, 0.0, 0.0)
    _store_body(W, 2, mpl, 0.0, ex + L2 * c2, ey + L2 * s2, eax - L2 * w2s * c2, eay - L2 * w2s * s2,
                ex - px + L2 * c2, ey - py + L2 * s2, L2 * c2, L2 * s2, 0.0, 0.0)
    _store_body(W, 3, m3, I3, sx + lc3 * c4, sy + lc3 * s4, sax - lc3 * w4s * c4, say - lc3 * w4s * s4,
                0.0, 0.0, 0.0, 0.0, lc3 * c4, lc3 * s4)
    _store_body(W, 4, mt, 0.0, sx + L3 * c4, sy + L3 * s4, sax - L3 * w4s * c4, say - L3 * w4s * s4,
                0.0, 0.0, 0.0, 0.0, L3 * c4, L3 * s4)
    # accumulate in registers: J_y = (0, 1) and J_j = perp(s_j) give M_yj = m s_j,x, M_ij = m s_i . s_j and
    # b_j = s_j x F with F = m (A + g y_hat); the levers are read back from the Jacobian columns just stored
    M00 = M01 = M02 = M03 = M04 = 0.0
    M11 = M12 = M13 = M14 = M22 = M23 = M24 = M33 = M34 = M44 = 0.0
    b0 = b1 = b2 = b3 = b4 = 0.0
    for b in range(NB):
        m = W[_W_MASS + b]
        fx = m * W[_W_AX + b]
        fy = m * (W[_W_AY + b] + g)
        o = b * NQ
        dx, dy = W[_W_JY + o + 1], -W[_W_JX + o + 1]
        ax_, ay_ = W[_W_JY + o + 2], -W[_W_JX + o + 2]
        bx_, by_ = W[_W_JY + o + 3], -W[_W_JX + o + 3]
        cx_, cy_ = W[_W_JY + o + 4], -W[_W_JX + o + 4]
        M00 += m
        M01 += m * dx
        M02 += m * ax_
        M03 += m * bx_
        M04 += m * cx_
        M11 += m * (dx * dx + dy * dy)
        M12 += m * (dx * ax_ + dy * ay_)
        M13 += m * (dx * bx_ + dy * by_)
        M14 += m * (dx * cx_ + dy * cy_)
        M22 += m * (ax_ * ax_ + ay_ * ay_)
        M23 += m * (ax_ * bx_ + ay_ * by_)
        M24 += m * (ax_ * cx_ + ay_ * cy_)
        M33 += m * (bx_ * bx_ + by_ * by_)
        M34 += m * (bx_ * cx_ + by_ * cy_)
        M44 += m * (cx_ * cx_ + cy_ * cy_)
        b0 += fy
        b1 += dx * fy - dy * fx
        b2 += ax_ * fy - ay_ * fx
        b3 += bx_ * fy - by_ * fx
        b4 += cx_ * fy - cy_ * fx
    W[_W_M + 0], W[_W_M + 1], W[_W_M + 2], W[_W_M + 3], W[_W_M + 4] = M00, M01, M02, M03, M04
    W[_W_M + 6], W[_W_M + 7], W[_W_M + 8], W[_W_M + 9] = M11, M12, M13, M14
    W[_W_M + 12], W[_W_M + 13], W[_W_M + 14] = M22, M23, M24
    W[_W_M + 18], W[_W_M + 19] = M33, M34
    W[_W_M + 24] = M44
    W[_W_B + 0], W[_W_B + 1], W[_W_B + 2], W[_W_B + 3], W[_W_B + 4] = b0, b1, b2, b3, b4
    # rotary inertias: link 1 turns with theta + q1, link 2 with theta + q1 + q2, the comp link with theta + q3
    W[_W_M + 1 * NQ + 1] += p[P_IB] + I1 + I2 + I3
    W[_W_M + 1 * NQ + 2] += I1 + I2
    W[_W_M + 1 * NQ + 3] += I2
    W[_W_M + 1 * NQ + 4] += I3
    W[_W_M + 2 * NQ + 2] += I1 + I2
    W[_W_M + 2 * NQ + 3] += I2
    W[_W_M + 3 * NQ + 3] += I2
    W[_W_M + 4 * NQ + 4] += I3
    # base: translational mass (dry + sump fluid) on y
    m_base = p[P_MB] + (p[P_INV] - mf)
    W[_W_M + 0] += m_base
    W[_W_B + 0] += m_base * g
    for i in range(NQ):
        for j in range(i + 1, NQ):
            W[_W_M + j * NQ + i] = W[_W_M + i * NQ + j]


@njit(cache=True)
def _link_alpha(b, qdd):
    """Angular acceleration of body b (0 for the point masses)."""
    if b == 0:
        return qdd[1] + qdd[2]
    if b == 1:
        return qdd[1] + qdd[2] + qdd[3]
    if b == 3:
        return qdd[1] + qdd[4]
    return 0.0


@njit(cache=True)
def _stop_torque(q3, q3d, p):
    pen_hi = q3 - p[P_Q3MAX]
    if pen_hi > 0.0:
        return min(0.0, -p[P_KSTOP] * pen_hi - p[P_CSTOP] * q3d)
    pen_lo = p[P_Q3MIN] - q3
    if pen_lo > 0.0:
        return max(0.0, p[P_KSTOP] * pen_lo - p[P_CSTOP] * q3d)
    return 0.0


@njit(cache=True)
def valve_target(u, p):
    """The valve command as the valves see it: proportional, or thresholded to {-1, 0, +1}."""
    if p[P_BANG] != 0.0:
        th = p[P_BANGTH]
        if u > th:
            return 1.0
        if u < -th:
            return -1.0
        return 0.0
    return u


@njit(cache=True)
def _suspension(x, p):
    y = x[X_Y]
    th = x[X_TH]
    yd = x[X_YD]
    thd = x[X_THD]
    h1 = p[P_H1]
    h2 = p[P_H2]
    f1 = p[P_K1] * (y + h1 * th) + p[P_C1] * (yd + h1 * thd)
    f2 = p[P_K2] * (y - h2 * th) + p[P_C2] * (yd - h2 * thd)
    return -(f1 + f2), -(h1 * f1 - h2 * f2)


@njit(cache=True)
def _solve3(W, r0, r1, r2, out):
    """Solve the free-coordinate block M_ff a = r (indices y=0, theta=1, q3=4) by Cholesky."""
    a00 = W[_W_M + 0]
    a01 = W[_W_M + 1]
    a02 = W[_W_M + 4]
    a11 = W[_W_M + 1 * NQ + 1]
    a12 = W[_W_M + 1 * NQ + 4]
    a22 = W[_W_M + 4 * NQ + 4]
    l00 = math.sqrt(a00)
    l10 = a01 / l00
    l20 = a02 / l00
    l11 = math.sqrt(a11 - l10 * l10)
    l21 = (a12 - l20 * l10) / l11
    l22 = math.sqrt(a22 - l20 * l20 - l21 * l21)
    z0 = r0 / l00
    z1 = (r1 - l10 * z0) / l11
    z2 = (r2 - l20 * z0 - l21 * z1) / l22
    out[2] = z2 / l22
    out[1] = (z1 - l21 * out[2]) / l11
    out[0] = (z0 - l10 * out[1] - l20 * out[2]) / l00


@njit(cache=True)
def derivative(t, x, tau3, u, plan, p, W, dx):
    """dx/dt of the simulation state at time t under joint torque tau3 [N m] and valve command u.

    Leaves q, q', q'' (all five coordinates) in the workspace, and the end-stop torque, the flow and the
    applied torque in the workspace's output slots, for the sensors.
    """
    q = W[_W_Q:_W_Q + NQ]
    qd = W[_W_Q + NQ:_W_Q + 2 * NQ]
    qdd = W[_W_Q + 2 * NQ:_W_Q + 3 * NQ]
    q1, q1d, q1dd = plan_eval(plan, 0, t)
    q2, q2d, q2dd = plan_eval(plan, 1, t)
    q[0] = x[X_Y]
    q[1] = x[X_TH]
    q[2] = q1
    q[3] = q2
    q[4] = x[X_Q3]
    qd[0] = x[X_YD]
    qd[1] = x[X_THD]
    qd[2] = q1d
    qd[3] = q2d
    qd[4] = x[X_Q3D]
    qdd[2] = q1dd
    qdd[3] = q2dd
    mf = x[X_MF]
    mass_bias(q, qd, mf, p, W)
    Qy, Qth = _suspension(x, p)
    tmax = p[P_TAUMAX]
    tau = min(max(tau3, -tmax), tmax)
    tstop = _stop_torque(x[X_Q3], x[X_Q3D], p)
    r = W[_W_R:_W_R + 3]
    acc = W[_W_R + 3:_W_R + 6]
    idx = (0, 1, 4)
    Qf = (Qy, Qth, tau + tstop)
    for a in range(3):
        i = idx[a]
        r[a] = Qf[a] - W[_W_B + i] - W[_W_M + i * NQ + 2] * q1dd - W[_W_M + i * NQ + 3] * q2dd
    _solve3(W, r[0], r[1], r[2], acc)
    qdd[0] = acc[0]
    qdd[1] = acc[1]
    qdd[4] = acc[2]
    # hydraulics: first-order valve lag, flow stops at the bellows and sump limits
    target = valve_target(u, p)
    opening = x[X_OPEN]
    tv = p[P_TAUV]
    dopen = (target - opening) / tv if tv > 0.0 else 0.0
    flow = opening * p[P_QMAX]
    if (flow > 0.0 and mf >= p[P_MFMAX]) or (flow < 0.0 and mf <= 0.0):
        flow = 0.0
    dx[X_Y] = x[X_YD]
    dx[X_TH] = x[X_THD]
    dx[X_Q3] = x[X_Q3D]
    dx[X_YD] = acc[0]
    dx[X_THD] = acc[1]
    dx[X_Q3D] = acc[2]
    dx[X_MF] = flow
    dx[X_OPEN] = dopen
    W[_W_OUT + S_TSTOP] = tstop
    W[_W_OUT + S_FLOW] = flow
    W[_W_OUT + S_TAU3] = tau


@njit(cache=True)
def _clamp_fluid(x, p):
    if x[X_MF] < 0.0:
        x[X_MF] = 0.0
    elif x[X_MF] > p[P_MFMAX]:
        x[X_MF] = p[P_MFMAX]


@njit(cache=True)
def rk4_substep(t, x, h, tau3, u, plan, p, W):
    """Advance x in place by one RK4 substep of length h."""
    k1 = W[_W_K:_W_K + NX]
    k2 = W[_W_K + NX:_W_K + 2 * NX]
    k3 = W[_W_K + 2 * NX:_W_K + 3 * NX]
    k4 = W[_W_K + 3 * NX:_W_K + 4 * NX]
    xs = W[_W_K + 4 * NX:_W_K + 5 * NX]
    derivative(t, x, tau3, u, plan, p, W, k1)
    for i in range(NX):
        xs[i] = x[i] + 0.5 * h * k1[i]
    derivative(t + 0.5 * h, xs, tau3, u, plan, p, W, k2)
    for i in range(NX):
        xs[i] = x[i] + 0.5 * h * k2[i]
    derivative(t + 0.5 * h, xs, tau3, u, plan, p, W, k3)
    for i in range(NX):
        xs[i] = x[i] + h * k3[i]
    derivative(t + h, xs, tau3, u, plan, p, W, k4)
    for i in range(NX):
        x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    _clamp_fluid(x, p)


@njit(cache=True)
def arm_loads(qdd, p, W):
    """Moments of the main and compensating arms on the base about its COM, and their vertical force.

    Newton-Euler for every arm body: the base must supply r x m (a + g) + I alpha to each, so the arms
    exert the opposite. Uses the body data left in the workspace by :func:`mass_bias` and the full
    acceleration vector qdd. Returns (T_main, T_comp, F_arm_y).
    """
    g = p[P_G]
    t_main = 0.0
    t_comp = 0.0
    f_arm = 0.0
    for b in range(NB):
        axb = W[_W_AX + b]
        ayb = W[_W_AY + b]
        for j in range(NQ):
            axb += W[_W_JX + b * NQ + j] * qdd[j]
            ayb += W[_W_JY + b * NQ + j] * qdd[j]
        mom = W[_W_MASS + b] * (W[_W_RX + b] * (ayb + g) - W[_W_RY + b] * axb) + W[_W_INER + b] * _link_alpha(b, qdd)
        if b < 3:
            t_main -= mom
        else:
            t_comp -= mom
        f_arm -= W[_W_MASS + b] * (ayb + g)
    return t_main, t_comp, f_arm


@njit(cache=True)
def static_loads(Q, MF, p, out):
    """Static gravity loads of many configurations (rows of Q, bellows fluid MF[i], base at rest):
    out[i] = (T_main, T_comp, holding torque of the compensating joint, servo torque 1, servo torque 2)."""
    W = new_workspace()
    zero = np.zeros(NQ)
    for i in range(Q.shape[0]):
        mass_bias(Q[i], zero, MF[i], p, W)
        t_main, t_comp, _ = arm_loads(zero, p, W)
        out[i, 0] = t_main
        out[i, 1] = t_comp
        out[i, 2] = W[_W_B + 4]
        out[i, 3] = W[_W_B + 2]
        out[i, 4] = W[_W_B + 3]


@njit(cache=True)
def sensors(t, x, tau3, u, plan, p, W, out):
    """Sensor readings at state x (time t) under the held commands; writes the row ``out`` (layout S_*)."""
    dx = W[_W_K + 5 * NX:_W_K + 6 * NX]
    derivative(t, x, tau3, u, plan, p, W, dx)
    qdd = W[_W_Q + 2 * NQ:_W_Q + 3 * NQ]
    t_main, t_comp, f_arm = arm_loads(qdd, p, W)
    Qy, Qth = _suspension(x, p)
    for k in range(NS):
        out[k] = W[_W_OUT + k]
    out[S_TARMS] = p[P_IB] * qdd[1] - Qth
    out[S_TMAIN] = t_main
    out[S_TCOMP] = t_comp
    out[S_FARM] = f_arm
    for a in range(2):
        i = 2 + a
        s = W[_W_B + i]
        for j in range(NQ):
            s += W[_W_M + i * NQ + j] * qdd[j]
        out[S_TAU1 + a] = s
    out[S_YDD] = qdd[0]
    out[S_THDD] = qdd[1]
    out[S_Q3DD] = qdd[4]


@njit(cache=True)
def step_batch(X, T, tau3, u, plans, P, dt, n_sub, S):
    """Advance N independent systems by one control step of length dt (n_sub RK4 substeps each).

    X: (N, NX) states, updated in place; T: (N,) times, advanced by dt; tau3, u: (N,) commands held over
    the step; plans: (N, 2, K, 5); P: (N, NP) or (1, NP) parameters (shared if one row); S: (N, NS)
    sensor rows written at the end of the step. A system whose state turns non-finite stops integrating
    for the rest of the step; the caller checks ``np.isfinite``.
    """
    W = new_workspace()
    h = dt / n_sub
    shared = P.shape[0] == 1
    for i in range(X.shape[0]):
        p = P[0] if shared else P[i]
        x = X[i]
        plan = plans[i]
        t = T[i]
        if p[P_TAUV] == 0.0:   # instantaneous valves: the opening is the command
            x[X_OPEN] = valve_target(u[i], p)
        for s in range(n_sub):
            rk4_substep(t + s * h, x, h, tau3[i], u[i], plan, p, W)
            if not (math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2])
                    and math.isfinite(x[3]) and math.isfinite(x[4]) and math.isfinite(x[5])):
                break
        T[i] = t + dt
        sensors(T[i], x, tau3[i], u[i], plan, p, W, S[i])

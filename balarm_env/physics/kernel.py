"""The one compiled physics kernel of BalArm.

Everything that simulates the system calls into this module: the public model API
(:mod:`balarm_env.physics.model`), the single environment, the vector environment and the baselines.
Nothing else writes the equations of motion. It does one job, the model's equations and their
integration, and it is the one module allowed over 600 lines (tests/test_house.py): splitting it would
put one set of equations in several rooms.

Layouts (all float64, C-contiguous); one table per layout below:

* parameter array ``p`` of length :data:`NP`, built by :meth:`Params.to_array`; indices ``P_*``.
* generalised coordinates ``q = [y, theta, q1, q2, q3]`` (the order of docs/model.md); indices ``Q_*``.
* simulation state ``x`` of length :data:`NX`, indices ``X_*``. The sump holds
  ``fluid_inventory - fluid_mass``: one number stores the fluid, so sump + bellows equals the inventory by
  construction.
* main-arm plan ``plan`` of shape ``(2, K, NSEG)``: for each main joint (q1, q2), K segments with fields
  ``SEG_*`` in time order (shape 0 = cycloidal, 1 = quintic). Before the first segment the joint holds
  ``q_from`` of segment 0, between and after segments it holds the last ``q_to``. Unused rows have
  ``t_start = inf``.
* sensor row of length :data:`NS`, indices ``S_*``.
* disturbance row ``d`` (at least :data:`D_TABLE` long), indices ``D_*``: the ground under the two supports
  (static offsets, a road table, a bump, the travel speed) and the push pulse on the base. All zeros is an
  ideal plant (:data:`NO_DISTURBANCE`), and then every result is the same, bit for bit, as without it.

Model (docs/model.md): Lagrange's equations ``M(q, m_f) q'' + b(q, q', m_f) = Q`` for the base (bounce y,
pitch theta), the main arm driven along its plan by ideal servos, and the compensating joint driven by
the torque tau3. ``b`` collects Coriolis, centrifugal and gravity terms; ``Q`` holds the suspension, the
joint torques and the compensating joint's end stops. The fluid moves with the body that holds it and
its flow momentum is neglected, so a change of m_f changes ``M`` and ``b`` but adds no thrust term.

How ``M`` and ``b`` are built (Kane's form of Lagrange's equations). Every body with mass is a point mass
at its COM (plus, for the links, a rotary inertia). Its Jacobian column is (0, 1) for y and perp(s) for
each angle it turns with, where the *lever* s runs from the joint that the angle turns to the COM (for
theta, from the base COM: the COM's position d itself). With F = m (A + g y_hat), A the COM's
velocity-product acceleration (its acceleration when q'' = 0), that gives

    M_yy = m,  M_yj = m s_j,x,  M_ij = m s_i . s_j,  b_y = F_y,  b_j = s_j x F

per point mass; rotary inertias add to M_ij for every pair of angles the link turns with. Each arm's
share of these sums is one :class:`ArmTerms` (:func:`_main_arm`, :func:`_comp_arm`); the base adds its
own mass, weight and pitch inertia. The same shares serve everything: the free 3 x 3 block of the time
stepper, the full 5 x 5 ``M`` and ``b`` of the API, the servo torques and the arms' loads on the base
(an arm's load on the base is minus its share of the theta and y rows of ``M q'' + b``: Newton-Euler).

Speed (the hot path, :func:`step_batch`): per right-hand-side evaluation only the free block
``[y, theta, q3]`` and its coupling to the prescribed joints is solved, in closed form, with every
quantity a scalar in registers (no work arrays). Angles are split into a base-frame part and the base
pitch: the main arm's base-frame directions depend on the plan only, so they are computed once per
RK4 node time (and reused while the plan holds still); each evaluation then costs two sin/cos pairs
(theta and the compensating link's angle). The plan is evaluated once per distinct stage time
(2 n_sub + 1 per control step), not per evaluation.
"""
from __future__ import annotations

import math
from collections import namedtuple
from functools import partial

import numpy as np
import numpy.typing as npt

from .._jit import JitDecorator, njit

# Annotations are for the type checker only: numba compiles each function for the types it is called with.
Array = npt.NDArray[np.float64]   # every array here is float64 (the layouts below)
State = tuple[float, float, float, float, float, float, float, float]   # a state x as a tuple (layout X_*)

# Compiled helpers called only from compiled code: no Python wrapper (it cuts the cold compile by about a third).
# ``_inlined`` ones are inlined into their callers by numba: used for the right-hand side's pieces, each
# at one or two call sites only, so that an RK4 stage is one straight run of scalar code, and for the thin
# wrappers whose own compilation would only repeat their callees' machine code.
_internal: JitDecorator = partial(njit, cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)
_inlined: JitDecorator = partial(njit, cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True, inline="always")

# ---- parameter array layout (Params.to_array) ----
P_G = 0          # gravitational acceleration g [m/s^2]
P_MB = 1         # dry base mass M_b [kg]
P_IB = 2         # base pitch inertia about its COM I_b [kg m^2]
P_M1 = 3         # link 1 mass [kg]
P_L1 = 4         # link 1 length, main pivot to elbow [m]
P_LC1 = 5        # link 1 COM distance from the main pivot [m]
P_I1 = 6         # link 1 rotary inertia about its COM [kg m^2]
P_M2 = 7         # link 2 (SRM) mass [kg]
P_L2 = 8         # link 2 length, elbow to payload [m]
P_LC2 = 9        # link 2 COM distance from the elbow [m]
P_I2 = 10        # link 2 rotary inertia about its COM [kg m^2]
P_MP = 11        # payload mass (point mass at link 2's tip) [kg]
P_M3 = 12        # compensating link mass [kg]
P_L3 = 13        # compensating link length, pivot to tip [m]
P_LC3 = 14       # compensating link COM distance from its pivot [m]
P_I3 = 15        # compensating link rotary inertia about its COM [kg m^2]
P_MTIP = 16      # dry bellows mass at the compensating tip (the fluid adds to it) [kg]
P_R0 = 17        # main pivot's distance from the base COM, base frame [m]
P_PHI0 = 18      # main pivot's angle in the base frame; link 1's absolute angle is theta + phi0 + q1 [rad]
P_RS1 = 19       # compensating pivot's distance from the base COM [m]
P_BETA1 = 20     # compensating pivot's angle; the link's absolute angle is theta + beta1 + q3 [rad]
P_K1 = 21        # spring stiffness at x = +h1 (main-arm side) [N/m]
P_K2 = 22        # spring stiffness at x = -h2 [N/m]
P_C1 = 23        # damper at x = +h1 [N s/m]
P_C2 = 24        # damper at x = -h2 [N s/m]
P_H1 = 25        # spring/damper 1 distance from the base COM [m]
P_H2 = 26        # spring/damper 2 distance from the base COM [m]
P_TAUMAX = 27    # compensating-joint torque limit |tau3| <= tau_max [N m]
P_Q3MIN = 28     # compensating joint's lower end stop [rad]
P_Q3MAX = 29     # compensating joint's upper end stop [rad]
P_KSTOP = 30     # end-stop stiffness [N m/rad]
P_CSTOP = 31     # end-stop damping (acts only while in contact, never pulls) [N m s/rad]
P_INV = 32       # fluid inventory, sump + bellows [kg]
P_MFMAX = 33     # most fluid the bellows holds: min(capacity, inventory) [kg]
P_QMAX = 34      # mass flow at full valve opening [kg/s]
P_TAUV = 35      # valve opening time constant (0: the opening is the command) [s]
P_BANG = 36      # 1.0: bang-bang valves (command thresholded to -1, 0, +1); 0.0: proportional
P_BANGTH = 37    # bang-bang threshold on |u|
NP = 38

# ---- generalised coordinates q ----
Q_Y = 0          # base bounce from the springs' unstretched position [m]
Q_TH = 1         # base pitch [rad]
Q_1 = 2          # main joint 1 (prescribed) [rad]
Q_2 = 3          # main joint 2 (prescribed) [rad]
Q_3 = 4          # compensating joint [rad]
NQ = 5

# ---- simulation state x ----
X_Y = 0          # base bounce y [m]
X_TH = 1         # base pitch theta [rad]
X_Q3 = 2         # compensating joint q3 [rad]
X_YD = 3         # y' [m/s]
X_THD = 4        # theta' [rad/s]
X_Q3D = 5        # q3' [rad/s]
X_MF = 6         # fluid mass in the bellows m_f [kg]
X_OPEN = 7       # valve opening in [-1, 1] (> 0 charges the bellows)
NX = 8

# ---- plan segment fields (plan[joint, k, SEG_*]) ----
SEG_T0 = 0       # start time [s]
SEG_T1 = 1       # end time [s]
SEG_QFROM = 2    # angle at the start [rad]
SEG_QTO = 3      # angle at the end [rad]
SEG_SHAPE = 4    # 0 cycloidal, 1 quintic (minimum jerk)
NSEG = 5

# ---- sensor row ----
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

# ---- disturbance row layout (one per system: moving ground and pushes; all zeros is an ideal plant) ----
D_ROAD = 0        # 1.0 if the road table below is in use
D_SPEED = 1       # travel speed v [m/s]: the front support (x = +h1) is at road coordinate s = v t, the rear
                  # one at s - (h1 + h2), so the rear sees the front's ground (h1 + h2) / v later
D_FADE = 2        # the road's fade-in length [m]: zero ground for s <= 0, a smoothstep up to the full road
D_DS = 3          # road table spacing [m]
D_NT = 4          # road table samples (the road repeats after D_NT * D_DS)
D_BUMP_S = 5      # road coordinate where the half-sine bump starts [m]
D_BUMP_H = 6      # its height [m] (0: no bump)
D_BUMP_L = 7      # its length [m]
D_PUSH_T0 = 8     # start time of the current push pulse [s]
D_PUSH_A = 9      # its peak torque on the base [N m] (0: none)
D_PUSH_W = 10     # its width [s] (a half-sine pulse)
D_PUSH_SIG = 11   # the env's push level: standard deviation of a pulse's peak [N m] (read by the env)
D_PUSH_RATE = 12  # the env's pulse rate [1/s] (read by the env)
D_OFF1 = 13       # static ground offset under the front support [m]
D_OFF2 = 14       # under the rear support [m]
D_EDGES = 15      # 1.0: a substep that a bump's edge falls in is split there (the ground's rate jumps: _split_substep)
D_TABLE = 16      # then the road: D_NT pairs (height R(s_j) [m], slope R'(s_j)), interleaved (one cache line
                  # serves both of a sample)

_RK4_WEIGHT = (1.0, 2.0, 2.0, 1.0)   # RK4: x + h/6 (k1 + 2 k2 + 2 k3 + k4)
_RK4_NEXT = (0.5, 0.5, 1.0, 0.0)     # stage i+1 is evaluated at x + c_i h k_i

NB = 5   # bodies with mass on the arms: link 1, link 2, payload (main arm); comp link, tip (comp arm)

ArmTerms = namedtuple("ArmTerms", [
    # One arm's share of M q'' + b. The arm turns with theta and its own joints a and b (main arm: a = q1,
    # b = q2; compensating arm: a = q3, no b, whose entries are 0).
    "m",                                  # M_yy share: the arm's mass [kg]
    "m_yth", "m_ya", "m_yb",              # M_y,theta  M_y,a  M_y,b [kg m]
    "m_thth", "m_tha", "m_thb",           # M_theta,theta  M_theta,a  M_theta,b [kg m^2]
    "m_aa", "m_ab", "m_bb",               # M_a,a  M_a,b  M_b,b [kg m^2]
    "b_y", "b_th", "b_a", "b_b",          # bias forces: weight and velocity products [N, N m]
    "m_height",                           # sum of m * (COM height above the base COM) [kg m]
])

PlanPoint = namedtuple("PlanPoint", [
    "q1", "q1d", "q1dd", "q2", "q2d", "q2dd",   # the main joints' planned motion at one time
    "c1", "s1", "c2", "s2",                      # cos, sin of link 1's and link 2's base-frame angles
])

Ground = namedtuple("Ground", [
    "g1", "g1d", "g2", "g2d",   # ground height [m] and rate [m/s] under the front (x = +h1) and rear support
    "push",                     # external torque on the base [N m] (CCW positive)
])

Frame = namedtuple("Frame", [
    "c_main", "s_main",   # cos, sin of the main pivot's base-frame angle phi0
    "c_comp", "s_comp",   # cos, sin of the compensating pivot's base-frame angle beta1
])


# ---------------- the prescribed main-arm motion ----------------

@njit(cache=True)
def plan_eval(plan: Array, j: int | np.int64, t: float) -> tuple[float, float, float]:
    """Position, velocity and acceleration of main joint ``j`` at time ``t`` (one function for all three)."""
    q = plan[j, 0, SEG_QFROM]
    for k in range(plan.shape[1]):
        t0 = plan[j, k, SEG_T0]
        if t <= t0:  # not started yet (unused rows have t0 = inf)
            break
        t1 = plan[j, k, SEG_T1]
        q0 = plan[j, k, SEG_QFROM]
        dq = plan[j, k, SEG_QTO] - q0
        if t >= t1:
            q = q0 + dq
            continue
        T = t1 - t0
        s = (t - t0) / T
        if plan[j, k, SEG_SHAPE] == 0.0:  # cycloidal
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


@_internal
def _main_directions(q1: float, q2: float, p: Array) -> tuple[float, float, float, float]:
    """cos, sin of link 1's and link 2's angles in the base frame (phi0 + q1, phi0 + q1 + q2)."""
    a1 = p[P_PHI0] + q1
    a2 = a1 + q2
    return math.cos(a1), math.sin(a1), math.cos(a2), math.sin(a2)


@_internal
def _joint_point(q1: float, q1d: float, q1dd: float, q2: float, q2d: float, q2dd: float,
                 p: Array) -> PlanPoint:
    c1, s1, c2, s2 = _main_directions(q1, q2, p)
    return PlanPoint(q1, q1d, q1dd, q2, q2d, q2dd, c1, s1, c2, s2)


@_internal
def _plan_point(plan: Array, t: float, p: Array) -> PlanPoint:
    """The main arm's planned motion and base-frame directions at time t."""
    q1, q1d, q1dd = plan_eval(plan, np.int64(0), t)
    q2, q2d, q2dd = plan_eval(plan, np.int64(1), t)
    return _joint_point(q1, q1d, q1dd, q2, q2d, q2dd, p)


@_internal
def _next_plan_point(plan: Array, t: float, prev: PlanPoint, p: Array) -> PlanPoint:
    """As :func:`_plan_point`, reusing ``prev``'s directions when the joints have not moved since."""
    q1, q1d, q1dd = plan_eval(plan, np.int64(0), t)
    q2, q2d, q2dd = plan_eval(plan, np.int64(1), t)
    if q1 == prev.q1 and q2 == prev.q2:   # the same angles give the same cos and sin, bit for bit
        return PlanPoint(q1, q1d, q1dd, q2, q2d, q2dd, prev.c1, prev.s1, prev.c2, prev.s2)
    return _joint_point(q1, q1d, q1dd, q2, q2d, q2dd, p)


@_internal
def _frame(p: Array) -> Frame:
    return Frame(math.cos(p[P_PHI0]), math.sin(p[P_PHI0]), math.cos(p[P_BETA1]), math.sin(p[P_BETA1]))


@_internal
def _rotate(c: float, s: float, cb: float, sb: float) -> tuple[float, float]:
    """cos, sin of (angle + base-frame angle) from both pairs: the base-frame direction turned by theta."""
    return c * cb - s * sb, s * cb + c * sb


# ---------------- each arm's share of M q'' + b ----------------

@_internal
def _point_mass(m: float, dx: float, dy: float, ax: float, ay: float, ux: float, uy: float, vx: float, vy: float,
                g: float) -> ArmTerms:
    """One point mass's :class:`ArmTerms`: COM d and velocity-product acceleration A relative to the base
    COM; levers u (from the arm's joint a to the COM) and v (from joint b; 0 if it does not turn with b)."""
    fx = m * ax
    fy = m * (ay + g)
    return ArmTerms(m, m * dx, m * ux, m * vx,
                    m * (dx * dx + dy * dy), m * (dx * ux + dy * uy), m * (dx * vx + dy * vy),
                    m * (ux * ux + uy * uy), m * (ux * vx + uy * vy), m * (vx * vx + vy * vy),
                    fy, dx * fy - dy * fx, ux * fy - uy * fx, vx * fy - vy * fx, m * dy)


@_internal
def _add3(a: ArmTerms, b: ArmTerms, c: ArmTerms) -> ArmTerms:
    return ArmTerms(a.m + b.m + c.m, a.m_yth + b.m_yth + c.m_yth, a.m_ya + b.m_ya + c.m_ya,
                    a.m_yb + b.m_yb + c.m_yb, a.m_thth + b.m_thth + c.m_thth, a.m_tha + b.m_tha + c.m_tha,
                    a.m_thb + b.m_thb + c.m_thb, a.m_aa + b.m_aa + c.m_aa, a.m_ab + b.m_ab + c.m_ab,
                    a.m_bb + b.m_bb + c.m_bb, a.b_y + b.b_y + c.b_y, a.b_th + b.b_th + c.b_th,
                    a.b_a + b.b_a + c.b_a, a.b_b + b.b_b + c.b_b, a.m_height + b.m_height + c.m_height)


@_inlined
def _arms(th: float, q3: float, thd: float, q3d: float, mf: float, pp: PlanPoint, fr: Frame,
          p: Array) -> tuple[ArmTerms, ArmTerms]:
    """Both arms' :class:`ArmTerms` (main arm: link 1, link 2, payload, joints a = q1, b = q2; compensating
    arm: its link and the bellows tip, joint a = q3) at pitch theta (rate thd), compensating joint q3 (rate
    q3d), bellows fluid mf and the main arm's plan point pp; fr: the pivots' base-frame directions.

    World directions are the base-frame ones turned by theta; w0, w1, w2, w4 are the absolute angular rates
    of the base, link 1, link 2 and the compensating link.
    """
    g = p[P_G]
    ct, st = math.cos(th), math.sin(th)
    w0 = thd
    w1 = thd + pp.q1d
    w2 = w1 + pp.q2d
    w4 = thd + q3d
    w0s, w1s, w2s, w4s = w0 * w0, w1 * w1, w2 * w2, w4 * w4
    # -- main arm --
    c0, s0 = _rotate(ct, st, fr.c_main, fr.s_main)
    c1, s1 = _rotate(ct, st, pp.c1, pp.s1)
    c2, s2 = _rotate(ct, st, pp.c2, pp.s2)
    r0, L1, lc1, L2, lc2 = p[P_R0], p[P_L1], p[P_LC1], p[P_L2], p[P_LC2]
    # main pivot P and elbow E relative to the base COM, and their velocity-product accelerations
    px, py = r0 * c0, r0 * s0
    pax, pay = -w0s * px, -w0s * py
    ex, ey = px + L1 * c1, py + L1 * s1
    eax, eay = pax - w1s * L1 * c1, pay - w1s * L1 * s1
    # link 1: COM on link 1, turns with q1 only (lever from P)
    u1x, u1y = lc1 * c1, lc1 * s1
    link1 = _point_mass(p[P_M1], px + u1x, py + u1y, pax - w1s * u1x, pay - w1s * u1y,
                        u1x, u1y, 0.0, 0.0, g)
    # link 2 and the payload: on link 2, levers from P (q1) and from E (q2)
    v2x, v2y = lc2 * c2, lc2 * s2
    link2 = _point_mass(p[P_M2], ex + v2x, ey + v2y, eax - w2s * v2x, eay - w2s * v2y,
                        ex - px + v2x, ey - py + v2y, v2x, v2y, g)
    vpx, vpy = L2 * c2, L2 * s2
    payload = _point_mass(p[P_MP], ex + vpx, ey + vpy, eax - w2s * vpx, eay - w2s * vpy,
                          ex - px + vpx, ey - py + vpy, vpx, vpy, g)
    t = _add3(link1, link2, payload)
    # rotary inertias: link 1 turns with theta + q1, link 2 with theta + q1 + q2
    I1, I2 = p[P_I1], p[P_I2]
    main = ArmTerms(t.m, t.m_yth, t.m_ya, t.m_yb,
                    t.m_thth + (I1 + I2), t.m_tha + (I1 + I2), t.m_thb + I2,
                    t.m_aa + (I1 + I2), t.m_ab + I2, t.m_bb + I2,
                    t.b_y, t.b_th, t.b_a, t.b_b, t.m_height)
    # -- compensating arm --
    c3, s3 = _rotate(ct, st, fr.c_comp, fr.s_comp)
    a4 = th + p[P_BETA1] + q3
    c4, s4 = math.cos(a4), math.sin(a4)
    rs1, L3, lc3 = p[P_RS1], p[P_L3], p[P_LC3]
    sx, sy = rs1 * c3, rs1 * s3                       # compensating pivot S
    sax, say = -w0s * sx, -w0s * sy
    ux, uy = lc3 * c4, lc3 * s4                       # lever of q3 to the link's COM
    link = _point_mass(p[P_M3], sx + ux, sy + uy, sax - w4s * ux, say - w4s * uy, ux, uy, 0.0, 0.0, g)
    tx, ty = L3 * c4, L3 * s4                         # lever of q3 to the tip
    tip = _point_mass(p[P_MTIP] + mf, sx + tx, sy + ty, sax - w4s * tx, say - w4s * ty, tx, ty, 0.0, 0.0, g)
    I3 = p[P_I3]   # the link turns with theta + q3
    comp = ArmTerms(link.m + tip.m, link.m_yth + tip.m_yth, link.m_ya + tip.m_ya, 0.0,
                    link.m_thth + tip.m_thth + I3, link.m_tha + tip.m_tha + I3, 0.0,
                    link.m_aa + tip.m_aa + I3, 0.0, 0.0,
                    link.b_y + tip.b_y, link.b_th + tip.b_th, link.b_a + tip.b_a, 0.0,
                    link.m_height + tip.m_height)
    return main, comp


@_internal
def _arms_shared(th: float, q3: float, thd: float, q3d: float, mf: float, pp: PlanPoint, fr: Frame,
                 p: Array) -> tuple[ArmTerms, ArmTerms]:
    """:func:`_arms` as one compiled function shared by the callers off the RK4 hot path (sensors, M and
    b, statics): the arm terms are compiled twice in all (here and inlined in the stepper's stages), which
    keeps the cold compile short. (Every compiled function also emits machine code for whatever it calls,
    so the env's cold start compiles as few functions as possible: :func:`statics` for the reset, and the
    env's one step function, into which :func:`step_system` and the sensors are inlined.)"""
    return _arms(th, q3, thd, q3d, mf, pp, fr, p)


@_internal
def _base_mass(mf: float, p: Array) -> float:
    """Translational mass of the base: dry plate + the sump's fluid [kg]."""
    return p[P_MB] + (p[P_INV] - mf)


@_internal
def _theta_row(arm: ArmTerms, ydd: float, thdd: float, qadd: float, qbdd: float) -> float:
    """The arm's share of the theta row of M q'' + b: minus its moment on the base about the base COM."""
    return arm.m_yth * ydd + arm.m_thth * thdd + arm.m_tha * qadd + arm.m_thb * qbdd + arm.b_th


@_internal
def _y_row(arm: ArmTerms, ydd: float, thdd: float, qadd: float, qbdd: float) -> float:
    """The arm's share of the y row of M q'' + b: minus its vertical force on the base."""
    return arm.m * ydd + arm.m_yth * thdd + arm.m_ya * qadd + arm.m_yb * qbdd + arm.b_y


# ---------------- generalised forces ----------------

@_internal
def _stop_torque(q3: float, q3d: float, p: Array) -> float:
    """End-stop torque on the compensating joint (stiff spring-damper, pushes only while in contact)."""
    pen_hi = q3 - p[P_Q3MAX]
    if pen_hi > 0.0:
        return min(0.0, -p[P_KSTOP] * pen_hi - p[P_CSTOP] * q3d)
    pen_lo = p[P_Q3MIN] - q3
    if pen_lo > 0.0:
        return max(0.0, p[P_KSTOP] * pen_lo - p[P_CSTOP] * q3d)
    return 0.0


@njit(cache=True)
def valve_target(u: float, p: Array) -> float:
    """The valve command as the valves see it: proportional, or thresholded to {-1, 0, +1}."""
    if p[P_BANG] != 0.0:
        th = p[P_BANGTH]
        if u > th:
            return 1.0
        if u < -th:
            return -1.0
        return 0.0
    return u


@_internal
def _suspension_forces(y: float, th: float, yd: float, thd: float, p: Array, gr: Ground) -> tuple[float, float]:
    """(Q_y, Q_theta) of the half-car springs and dampers: linearised deflections y + h1 theta - g1 and
    y - h2 theta - g2 over the ground heights g1, g2 (and their rates). (Subtracting a flat ground's +0.0
    changes no bit: x - 0.0 is x for every x.)"""
    h1 = p[P_H1]
    h2 = p[P_H2]
    f1 = p[P_K1] * (y + h1 * th - gr.g1) + p[P_C1] * (yd + h1 * thd - gr.g1d)
    f2 = p[P_K2] * (y - h2 * th - gr.g2) + p[P_C2] * (yd - h2 * thd - gr.g2d)
    return -(f1 + f2), -(h1 * f1 - h2 * f2)


@_inlined
def _flat() -> Ground:
    """An ideal plant's ground: flat and still, no push."""
    return Ground(0.0, 0.0, 0.0, 0.0, 0.0)


@_inlined
def _road(d: Array, s: float) -> tuple[float, float]:
    """(height [m], slope dg/ds) of the ground at road coordinate s [m]: the faded road table (cubic
    Hermite between its samples) plus the half-sine bump."""
    g = 0.0
    gs = 0.0
    if d[D_ROAD] != 0.0 and s > 0.0:
        ds = d[D_DS]
        nt = d[D_NT]
        u = s / ds
        if u >= nt:   # (the road repeats: wrap in floats, cheaper than integer modulo in the hot loop)
            u -= nt * math.floor(u / nt)
        j0 = math.floor(u)
        f = u - j0
        n = int(nt)
        j = min(int(j0), n - 1)
        j1 = j + 1 if j + 1 < n else 0
        v0 = d[D_TABLE + 2 * j]
        v1 = d[D_TABLE + 2 * j1]
        m0 = d[D_TABLE + 2 * j + 1] * ds
        m1 = d[D_TABLE + 2 * j1 + 1] * ds
        f2 = f * f
        f3 = f2 * f
        r = (2.0 * f3 - 3.0 * f2 + 1.0) * v0 + (f3 - 2.0 * f2 + f) * m0 + (3.0 * f2 - 2.0 * f3) * v1 + (f3 - f2) * m1
        dr = ((6.0 * f2 - 6.0 * f) * (v0 - v1) + (3.0 * f2 - 4.0 * f + 1.0) * m0 + (3.0 * f2 - 2.0 * f) * m1) / ds
        fade = d[D_FADE]
        if s < fade:
            x = s / fade
            w = x * x * (3.0 - 2.0 * x)
            g = w * r
            gs = 6.0 * x * (1.0 - x) / fade * r + w * dr
        else:
            g = r
            gs = dr
    bh = d[D_BUMP_H]
    if bh != 0.0:
        sb = s - d[D_BUMP_S]
        bl = d[D_BUMP_L]
        if 0.0 <= sb <= bl:
            a = math.pi / bl
            g += bh * math.sin(a * sb)
            gs += bh * a * math.cos(a * sb)
    return g, gs


@_inlined
def _ground(d: Array, t: float, p: Array) -> Ground:
    """The disturbances at time t from the system's disturbance row d (layout D_*): the ground under each
    support (static offsets, the road and the bump, the rear seeing the front's ground (h1 + h2) / v later)
    and the push torque (a half-sine pulse)."""
    push = 0.0
    a = d[D_PUSH_A]
    if a != 0.0:
        tp = t - d[D_PUSH_T0]
        w = d[D_PUSH_W]
        if 0.0 <= tp <= w:
            push = a * math.sin(math.pi * tp / w)
    v = d[D_SPEED]
    if v == 0.0:
        return Ground(d[D_OFF1], 0.0, d[D_OFF2], 0.0, push)
    s1 = v * t
    g1, g1s = _road(d, s1)
    g2, g2s = _road(d, s1 - (p[P_H1] + p[P_H2]))
    return Ground(g1 + d[D_OFF1], v * g1s, g2 + d[D_OFF2], v * g2s, push)


@_internal
def _hydraulics(mf: float, opening: float, target: float, p: Array) -> tuple[float, float]:
    """(fluid flow into the bellows, rate of the valve opening): first-order valve lag; the flow stops at
    the bellows' and the sump's limits."""
    tv = p[P_TAUV]
    dopen = (target - opening) / tv if tv > 0.0 else 0.0
    flow = opening * p[P_QMAX]
    if (flow > 0.0 and mf >= p[P_MFMAX]) or (flow < 0.0 and mf <= 0.0):
        flow = 0.0
    return flow, dopen


@_internal
def _solve_spd3(a00: float, a01: float, a02: float, a11: float, a12: float, a22: float, r0: float, r1: float,
                r2: float) -> tuple[float, float, float]:
    """Solve the symmetric positive-definite 3 x 3 system A z = r in closed form (adjugate / det)."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    inv = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    return ((c00 * r0 + c01 * r1 + c02 * r2) * inv, (c01 * r0 + c11 * r1 + c12 * r2) * inv,
            (c02 * r0 + c12 * r1 + c22 * r2) * inv)


@_inlined
def _dynamics(y: float, th: float, q3: float, yd: float, thd: float, q3d: float, mf: float, pp: PlanPoint,
              main: ArmTerms, comp: ArmTerms, tau3: float, p: Array,
              gr: Ground) -> tuple[float, float, float, float, float, float]:
    """The free coordinates' accelerations from the y, theta and q3 rows of M q'' + b = Q, the main joints
    following their plan point pp, the arms' terms being main and comp (:func:`_arms`), the ground and the
    push being gr.

    Returns (y'', theta'', q3'', end-stop torque, applied torque, Q_theta of the suspension and the push).
    """
    Qy, Qth = _suspension_forces(y, th, yd, thd, p, gr)
    if gr.push != 0.0:
        Qth += gr.push
    tmax = p[P_TAUMAX]
    tau = min(max(tau3, -tmax), tmax)
    tstop = _stop_torque(q3, q3d, p)
    mb = _base_mass(mf, p)
    # right-hand sides: Q - b - (coupling to the prescribed accelerations q1'', q2'')
    r0 = Qy - (mb * p[P_G] + main.b_y + comp.b_y) - main.m_ya * pp.q1dd - main.m_yb * pp.q2dd
    r1 = Qth - (main.b_th + comp.b_th) - main.m_tha * pp.q1dd - main.m_thb * pp.q2dd
    r2 = tau + tstop - comp.b_a
    ydd, thdd, q3dd = _solve_spd3(mb + main.m + comp.m, main.m_yth + comp.m_yth, comp.m_ya,
                                  p[P_IB] + main.m_thth + comp.m_thth, comp.m_tha, comp.m_aa, r0, r1, r2)
    return ydd, thdd, q3dd, tstop, tau, Qth


@_inlined
def _rhs(x: State, pp: PlanPoint, fr: Frame, tau3: float, target: float, p: Array, gr: Ground) -> State:
    """dx/dt of the state tuple x (layout X_*) with the main arm at plan point pp, the ground at gr."""
    main, comp = _arms(x[X_TH], x[X_Q3], x[X_THD], x[X_Q3D], x[X_MF], pp, fr, p)
    ydd, thdd, q3dd, _, _, _ = _dynamics(x[X_Y], x[X_TH], x[X_Q3], x[X_YD], x[X_THD], x[X_Q3D],
                                         x[X_MF], pp, main, comp, tau3, p, gr)
    flow, dopen = _hydraulics(x[X_MF], x[X_OPEN], target, p)
    return (x[X_YD], x[X_THD], x[X_Q3D], ydd, thdd, q3dd, flow, dopen)


@_internal
def _axpy(x: State, c: float, k: State) -> State:
    """x + c k for state tuples."""
    return (x[0] + c * k[0], x[1] + c * k[1], x[2] + c * k[2], x[3] + c * k[3],
            x[4] + c * k[4], x[5] + c * k[5], x[6] + c * k[6], x[7] + c * k[7])


@_internal
def _state(x: Array) -> State:
    return (x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7])


@_internal
def _clamped_fluid(mf: float, p: Array) -> float:
    return min(max(mf, 0.0), p[P_MFMAX])


@_internal
def _write_sensors(xs: State, pp: PlanPoint, fr: Frame, tau3: float, p: Array, out: Array, gr: Ground) -> None:
    """The sensor row (layout S_*) at state tuple xs with the main arm at plan point pp, the ground at gr
    (T_arms is the arms' moment: I_b theta'' minus the suspension's and the push's)."""
    y, th, q3, yd, thd, q3d, mf, opening = xs
    main, comp = _arms_shared(th, q3, thd, q3d, mf, pp, fr, p)
    ydd, thdd, q3dd, tstop, tau, Qth = _dynamics(y, th, q3, yd, thd, q3d, mf, pp, main, comp, tau3, p, gr)
    flow, _ = _hydraulics(mf, opening, 0.0, p)
    t_main = -_theta_row(main, ydd, thdd, pp.q1dd, pp.q2dd)
    t_comp = -_theta_row(comp, ydd, thdd, q3dd, 0.0)
    out[S_TARMS] = p[P_IB] * thdd - Qth
    out[S_TMAIN] = t_main
    out[S_TCOMP] = t_comp
    out[S_FARM] = -(_y_row(main, ydd, thdd, pp.q1dd, pp.q2dd) + _y_row(comp, ydd, thdd, q3dd, 0.0))
    out[S_TAU1] = main.m_ya * ydd + main.m_tha * thdd + main.m_aa * pp.q1dd + main.m_ab * pp.q2dd + main.b_a
    out[S_TAU2] = main.m_yb * ydd + main.m_thb * thdd + main.m_ab * pp.q1dd + main.m_bb * pp.q2dd + main.b_b
    out[S_TSTOP] = tstop
    out[S_YDD] = ydd
    out[S_THDD] = thdd
    out[S_Q3DD] = q3dd
    out[S_FLOW] = flow
    out[S_TAU3] = tau


# ---------------- public kernel functions ----------------

NO_DISTURBANCE = np.zeros((1, D_TABLE))   # the disturbance row of an ideal plant (flat, still ground; no push)


@njit(cache=True)
def derivative_disturbed(t: float, x: Array, tau3: float, u: float, plan: Array, p: Array, d: Array,
                         dx: Array) -> None:
    """dx/dt of the simulation state x at time t under joint torque tau3 [N m] and valve command u, with
    the disturbance row d (layout D_*: the ground and the push)."""
    pp = _plan_point(plan, t, p)
    f = _rhs(_state(x), pp, _frame(p), tau3, valve_target(u, p), p, _ground(d, t, p))
    for i in range(NX):
        dx[i] = f[i]


@njit(cache=True)
def ground_at(d: Array, t: float, p: Array) -> tuple[float, float, float, float, float]:
    """(g1, g1', g2, g2', push) at time t from the disturbance row d: the ground height [m] and rate [m/s]
    under the front and the rear support, and the push torque on the base [N m] (what the stepper sees)."""
    g = _ground(d, t, p)
    return g.g1, g.g1d, g.g2, g.g2d, g.push


@_inlined
def between_supports(g1: float, g2: float, p: Array) -> float:
    """The ground's height [m] under the base COM from the heights g1, g2 under the front and the rear
    support: (h2 g1 + h1 g2) / (h1 + h2) (compiled code only; inlined where it is called)."""
    return (p[P_H2] * g1 + p[P_H1] * g2) / (p[P_H1] + p[P_H2])


@njit(cache=True)
def ground_under(d: Array, t: float, p: Array) -> float:
    """The ground's height [m] under the base COM at time t, interpolated between the supports
    (:func:`between_supports`): what the env's bounce is measured from. 0.0 on a still, flat ground."""
    if d[D_SPEED] == 0.0 and d[D_OFF1] == 0.0 and d[D_OFF2] == 0.0:
        return 0.0
    g = _ground(d, t, p)
    return between_supports(g.g1, g.g2, p)


@njit(cache=True)
def derivative(t: float, x: Array, tau3: float, u: float, plan: Array, p: Array, dx: Array) -> None:
    """dx/dt of the simulation state x at time t under joint torque tau3 [N m] and valve command u."""
    pp = _plan_point(plan, t, p)
    f = _rhs(_state(x), pp, _frame(p), tau3, valve_target(u, p), p, _flat())
    for i in range(NX):
        dx[i] = f[i]


@njit(cache=True)
def sensors(t: float, x: Array, tau3: float, u: float, plan: Array, p: Array, out: Array) -> None:
    """Sensor readings at state x (time t) under the held commands; writes the row ``out`` (layout S_*).

    ``u`` (the valve command) changes no reading: the flow follows the valve opening, which is state.
    """
    _write_sensors(_state(x), _plan_point(plan, t, p), _frame(p), tau3, p, out, _flat())


@_inlined
def _arms_at(q: Array, qd: Array, mf: float, p: Array) -> tuple[ArmTerms, ArmTerms]:
    pp = _joint_point(q[Q_1], qd[Q_1], 0.0, q[Q_2], qd[Q_2], 0.0, p)
    return _arms_shared(q[Q_TH], q[Q_3], qd[Q_TH], qd[Q_3], mf, pp, _frame(p), p)


@njit(cache=True)
def mass_bias(q: Array, qd: Array, mf: float, p: Array, M: Array, b: Array) -> None:
    """The full 5 x 5 mass matrix M and the bias b (Coriolis, centrifugal, gravity) at q, q', m_f, from
    the same arm terms as the time stepper (not on its hot path). Writes into M (5, 5) and b (5,)."""
    main, comp = _arms_at(q, qd, mf, p)
    mb = _base_mass(mf, p)
    M[:, :] = 0.0
    M[Q_Y, Q_Y] = mb + main.m + comp.m
    M[Q_Y, Q_TH] = main.m_yth + comp.m_yth
    M[Q_Y, Q_1] = main.m_ya
    M[Q_Y, Q_2] = main.m_yb
    M[Q_Y, Q_3] = comp.m_ya
    M[Q_TH, Q_TH] = p[P_IB] + main.m_thth + comp.m_thth
    M[Q_TH, Q_1] = main.m_tha
    M[Q_TH, Q_2] = main.m_thb
    M[Q_TH, Q_3] = comp.m_tha
    M[Q_1, Q_1] = main.m_aa
    M[Q_1, Q_2] = main.m_ab
    M[Q_2, Q_2] = main.m_bb
    M[Q_3, Q_3] = comp.m_aa     # the main joints and q3 move no common body: M_13 = M_23 = 0
    for i in range(NQ):
        for j in range(i + 1, NQ):
            M[j, i] = M[i, j]
    b[Q_Y] = mb * p[P_G] + main.b_y + comp.b_y
    b[Q_TH] = main.b_th + comp.b_th
    b[Q_1] = main.b_a
    b[Q_2] = main.b_b
    b[Q_3] = comp.b_a


@njit(cache=True)
def arm_loads(q: Array, qd: Array, qdd: Array, mf: float, p: Array) -> tuple[float, float, float]:
    """Moments of the main and compensating arms on the base about its COM, and their vertical force.

    Newton-Euler: the base supplies each arm body's m (a + g) and its moment, so an arm exerts minus its
    share of the theta and y rows of M q'' + b. Returns (T_main, T_comp, F_arm_y).
    """
    main, comp = _arms_at(q, qd, mf, p)
    ydd, thdd = qdd[Q_Y], qdd[Q_TH]
    t_main = -_theta_row(main, ydd, thdd, qdd[Q_1], qdd[Q_2])
    t_comp = -_theta_row(comp, ydd, thdd, qdd[Q_3], 0.0)
    f_arm = -(_y_row(main, ydd, thdd, qdd[Q_1], qdd[Q_2]) + _y_row(comp, ydd, thdd, qdd[Q_3], 0.0))
    return t_main, t_comp, f_arm


@njit(cache=True)
def gravity_potential(q: Array, mf: float, p: Array) -> float:
    """Gravitational potential energy of the whole system, zero with every COM at the base COM's y = 0."""
    zero = np.zeros(NQ)
    main, comp = _arms_at(q, zero, mf, p)
    g = p[P_G]
    return g * ((_base_mass(mf, p) + main.m + comp.m) * q[Q_Y] + main.m_height + comp.m_height)


# ---- statics row layout (:func:`statics`): the system at rest in one configuration ----
ST_TMAIN = 0     # main arm's moment on the base about its COM (gravity only) [N m]
ST_TCOMP = 1     # compensating arm's moment on the base [N m]
ST_HOLD = 2      # the compensating arm's gravity torque about its joint (its row of b) [N m]
ST_TAU1 = 3      # main-arm servo torque that holds joint 1 [N m]
ST_TAU2 = 4      # main-arm servo torque that holds joint 2 [N m]
ST_STOP = 5      # end-stop torque on the compensating joint at rest (0 within its travel) [N m]
ST_RY = 6        # y row of Q_springs - b: zero at the static equilibrium [N]
ST_RTH = 7       # theta row of Q_springs - b [N m]
ST_MYY = 8       # the free (y, theta, q3) block of M: M_yy [kg]
ST_MYTH = 9      # M_y,theta [kg m]
ST_MY3 = 10      # M_y,q3 [kg m]
ST_MTHTH = 11    # M_theta,theta [kg m^2]
ST_MTH3 = 12     # M_theta,q3 [kg m^2]
ST_M33 = 13      # M_q3,q3 [kg m^2]
NST = 14


@njit(cache=True)
def statics(Q: Array, MF: Array, p: Array, out: Array) -> None:
    """The system at rest (q' = 0) in many configurations: row i of ``out`` (layout ``ST_*``) for
    configuration ``Q[i]`` = (y, theta, q1, q2, q3) with ``MF[i]`` in the bellows. One compiled call
    serves the static equilibrium (its residual and holding torques), the RK4 stability check (the free
    block of M) and the baselines' gravity feed-forward."""
    fr = _frame(p)
    for i in range(Q.shape[0]):
        q = Q[i]
        mf = MF[i]
        pp = _joint_point(q[Q_1], 0.0, 0.0, q[Q_2], 0.0, 0.0, p)
        main, comp = _arms_shared(q[Q_TH], q[Q_3], 0.0, 0.0, mf, pp, fr, p)
        mb = _base_mass(mf, p)
        Qy, Qth = _suspension_forces(q[Q_Y], q[Q_TH], 0.0, 0.0, p, _flat())
        o = out[i]
        o[ST_TMAIN] = -main.b_th
        o[ST_TCOMP] = -comp.b_th
        o[ST_HOLD] = comp.b_a
        o[ST_TAU1] = main.b_a
        o[ST_TAU2] = main.b_b
        o[ST_STOP] = _stop_torque(q[Q_3], 0.0, p)
        o[ST_RY] = Qy - (mb * p[P_G] + main.b_y + comp.b_y)
        o[ST_RTH] = Qth - (main.b_th + comp.b_th)
        o[ST_MYY] = mb + main.m + comp.m
        o[ST_MYTH] = main.m_yth + comp.m_yth
        o[ST_MY3] = comp.m_ya
        o[ST_MTHTH] = p[P_IB] + main.m_thth + comp.m_thth
        o[ST_MTH3] = comp.m_tha
        o[ST_M33] = comp.m_aa


@njit(cache=True, inline="always")
def step_system(x: Array, t: float, tau3: float, u: float, plan: Array, p: Array, dt: float, n_sub: int,
                s: Array, tau3_start: float, lag: float, d: Array) -> float:
    """Advance one system by one control step of length dt (n_sub RK4 substeps) from time t.

    x: its state (NX,), updated in place; s: its sensor row (NS,), written at the end. tau3 is the
    commanded torque, held over the step. With ``lag = 0`` it is the applied torque; with ``lag > 0`` the
    applied torque follows it through a first-order lag of time constant ``lag`` [s] from ``tau3_start``
    (its value at time t): ``tau(t + s) = tau3 + (tau3_start - tau3) exp(-s / lag)``, the exact solution of
    ``d tau / dt = (tau3 - tau) / lag`` for a command held over the step, evaluated at each RK4 stage time
    (the sensors at the end of the step read ``tau(t + dt)``). d is the system's disturbance row (layout
    D_*: the ground under the supports and the push), evaluated at each stage time. The plan is
    evaluated once per distinct stage time; a state that turns non-finite stops integrating for the rest
    of the step. Returns the new time t + dt. With n_sub = 0 nothing moves: only the sensor row at time t
    is written (what :func:`sensors` does; the env's reset uses it so that its one compiled call serves both).
    Inlined by numba into its callers (:func:`step_batch_disturbed`, the env's step), which it has one call
    site in each: compiled on its own and then linked, its machine code would be emitted twice.
    """
    fr = _frame(p)
    target = valve_target(u, p)
    if p[P_TAUV] == 0.0 and n_sub > 0:   # instantaneous valves: the opening is the command
        x[X_OPEN] = target
    # The ideal plant (no lag; a flat, still ground; no push acting) runs its own compiled copy of the
    # substeps, with no ground, push or lag work in it: the same bits (x - 0.0 is x), about a fifth faster.
    ideal = (lag == 0.0 and d[D_SPEED] == 0.0 and d[D_PUSH_A] == 0.0 and d[D_OFF1] == 0.0
             and d[D_OFF2] == 0.0)
    t_end = t + dt if n_sub > 0 else t
    if ideal:
        xs, finite, tau_end, pp, gr = _substeps(_state(x), t, t_end, tau3, target, plan, p, fr, dt, n_sub, tau3_start,
                                                lag, d, False)
    else:
        xs, finite, tau_end, pp, gr = _substeps(_state(x), t, t_end, tau3, target, plan, p, fr, dt, n_sub, tau3_start,
                                                lag, d, True)
    for i in range(NX):
        x[i] = xs[i]
    if not finite:
        pp = _plan_point(plan, t_end, p)
        gr = _ground(d, t_end, p)
    _write_sensors(xs, pp, fr, tau_end, p, s, gr)   # (one call site: each is a copy of the arm terms)
    return t_end


@_internal
def _bump_edge_after(d: Array, p: Array, ta: float, tb: float) -> float:
    """The first instant in (ta, tb) at which a support reaches or leaves the bump (the ground's rate jumps
    there: the half-sine's slope at its ends), else tb. The front support meets it at v t = s_b and leaves
    at v t = s_b + L; the rear one (h1 + h2) / v later."""
    v = d[D_SPEED]
    sb = d[D_BUMP_S]
    ln = d[D_BUMP_L]
    w = p[P_H1] + p[P_H2]
    out = tb
    for s_edge in (sb, sb + ln, sb + w, sb + ln + w):
        te = s_edge / v
        if ta < te < out:
            out = te
    return out


@_internal   # (called, not inlined: only a substep with a bump's edge in it runs it, and one compiled copy of its
             # RK4 loop serves every caller, which keeps the cold compile shorter)
def _split_substep(xs: State, t0: float, t1: float, tau3: float, dtau0: float, lag: float, target: float,
                   plan: Array, p: Array, fr: Frame, d: Array, pp0: PlanPoint) -> State:
    """One RK4 substep from t0 to t1 that a bump's edge falls in, as RK4 steps between its edges (each piece
    smooth). The ground's rate is one-sided at a piece's ends (evaluated 1e-9 of the piece inside), so that
    no stage reads the other side of a jump; the lag's torque is exact at each stage time,
    tau3 + dtau0 exp(-(t - t0) / lag)."""
    ta = t0
    ppa = pp0
    while ta < t1:
        tb = _bump_edge_after(d, p, ta, t1)
        hp = tb - ta
        tm = ta + 0.5 * hp
        ppm = _next_plan_point(plan, tm, ppa, p)
        ppb = _next_plan_point(plan, tb, ppm, p)
        eps = 1e-9 * hp
        gra = _ground(d, ta + eps, p)
        grm = _ground(d, tm, p)
        grb = _ground(d, tb - eps, p)
        if lag > 0.0:
            taua = tau3 + dtau0 * math.exp(-(ta - t0) / lag)
            taum = tau3 + dtau0 * math.exp(-(tm - t0) / lag)
            taub = tau3 + dtau0 * math.exp(-(tb - t0) / lag)
        else:
            taua = taum = taub = tau3
        stage_pp = (ppa, ppm, ppm, ppb)
        stage_gr = (gra, grm, grm, grb)
        stage_tau = (taua, taum, taum, taub)
        ksum = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        xi = xs
        for stage in range(4):
            slope = _rhs(xi, stage_pp[stage], fr, stage_tau[stage], target, p, stage_gr[stage])
            ksum = _axpy(ksum, _RK4_WEIGHT[stage], slope)
            xi = _axpy(xs, _RK4_NEXT[stage] * hp, slope)
        xs = _axpy(xs, hp / 6.0, ksum)
        xs = (xs[0], xs[1], xs[2], xs[3], xs[4], xs[5], _clamped_fluid(xs[6], p), xs[7])
        ta = tb
        ppa = ppb
    return xs


@_inlined
def _substeps(xs: State, t: float, t_end: float, tau3: float, target: float, plan: Array, p: Array, fr: Frame,
              dt: float, n_sub: int, tau3_start: float, lag: float, d: Array,
              disturbed: bool) -> tuple[State, bool, float, PlanPoint, Ground]:
    """The n_sub RK4 substeps of :func:`step_system` from state tuple xs at time t to t_end: (the state at
    the end, whether it stayed finite, the applied torque, the plan point and the ground at the end).
    ``disturbed`` is a constant at each call site: False compiles the ideal plant's copy (flat ground, no
    push, no lag), True the general one."""
    h = dt / n_sub if n_sub > 0 else 0.0
    hh = 0.5 * h
    h6 = h / 6.0
    pp0 = _plan_point(plan, t, p)
    gr0 = _ground(d, t, p) if disturbed else _flat()
    finite = True
    lagged = disturbed and lag > 0.0
    dtau = tau3_start - tau3
    # the lag's decay over half a substep; its powers give the applied torque at every stage time
    decay = math.exp(-hh / lag) if lagged else 0.0
    tau_a = tau_m = tau_e = tau3   # the applied torque at the substep's start, middle and end
    for k in range(n_sub):
        t0 = t + k * h
        t_mid = t0 + hh
        t1 = t_end if k == n_sub - 1 else t0 + h
        pp_mid = _next_plan_point(plan, t_mid, pp0, p)
        pp_end = _next_plan_point(plan, t1, pp_mid, p)
        stage_pp = (pp0, pp_mid, pp_mid, pp_end)
        ksum = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        xi = xs
        split = False
        if disturbed:
            gr_mid = _ground(d, t_mid, p)
            gr_end = _ground(d, t1, p)
            dtau0 = dtau
            split = d[D_EDGES] != 0.0 and d[D_BUMP_H] != 0.0 and _bump_edge_after(d, p, t0, t1) < t1
            if lagged:
                tau_a = tau3 + dtau
                dtau *= decay
                tau_m = tau3 + dtau
                dtau *= decay
                tau_e = tau3 + dtau
            # the four RK4 stages: one call site of the right-hand side, so it is compiled into this loop once
            stage_gr = (gr0, gr_mid, gr_mid, gr_end)
            stage_tau = (tau_a, tau_m, tau_m, tau_e)
            if split:   # (a bump's edge inside: RK4 between the edges; the lag's chain above goes on as before)
                xs = _split_substep(xs, t0, t1, tau3, dtau0, lag if lagged else 0.0, target, plan, p, fr, d, pp0)
            else:
                for stage in range(4):
                    slope = _rhs(xi, stage_pp[stage], fr, stage_tau[stage], target, p, stage_gr[stage])   # (not k)
                    ksum = _axpy(ksum, _RK4_WEIGHT[stage], slope)
                    xi = _axpy(xs, _RK4_NEXT[stage] * h, slope)
            gr0 = gr_end
        else:
            for stage in range(4):
                slope = _rhs(xi, stage_pp[stage], fr, tau3, target, p, _flat())
                ksum = _axpy(ksum, _RK4_WEIGHT[stage], slope)
                xi = _axpy(xs, _RK4_NEXT[stage] * h, slope)
        if not split:
            xs = _axpy(xs, h6, ksum)
            xs = (xs[0], xs[1], xs[2], xs[3], xs[4], xs[5], _clamped_fluid(xs[6], p), xs[7])
        pp0 = pp_end
        if not (math.isfinite(xs[0]) and math.isfinite(xs[1]) and math.isfinite(xs[2])
                and math.isfinite(xs[3]) and math.isfinite(xs[4]) and math.isfinite(xs[5])):
            finite = False
            break
    tau_end = tau_e if lagged and n_sub > 0 else tau3_start   # (the caller's carry reads it from the sensors)
    return xs, finite, tau_end, pp0, gr0


@njit(cache=True)
def step_batch_disturbed(X: Array, T: Array, tau3: Array, u: Array, plans: Array, P: Array, D: Array, dt: float,
                         n_sub: int, S: Array) -> None:
    """:func:`step_batch` with a disturbance row per system: D is (N, >= D_TABLE) or (1, >= D_TABLE)
    (shared if one row), layout D_* (the ground under the supports and the push)."""
    shared = P.shape[0] == 1
    shared_d = D.shape[0] == 1
    for i in range(X.shape[0]):
        T[i] = step_system(X[i], T[i], tau3[i], u[i], plans[i], P[0] if shared else P[i], dt, n_sub, S[i],
                           tau3[i], 0.0, D[0] if shared_d else D[i])


@njit(cache=True)
def step_batch(X: Array, T: Array, tau3: Array, u: Array, plans: Array, P: Array, dt: float, n_sub: int,
               S: Array) -> None:
    """Advance N independent systems by one control step of length dt (n_sub RK4 substeps each).

    X: (N, NX) states, updated in place; T: (N,) times, advanced by dt; tau3, u: (N,) commands held over
    the step; plans: (N, 2, K, NSEG); P: (N, NP) or (1, NP) parameters (shared if one row); S: (N, NS)
    sensor rows written at the end of the step. A system whose state turns non-finite stops integrating
    for the rest of the step; the caller checks ``np.isfinite``. An ideal plant: flat, still ground.
    """
    step_batch_disturbed(X, T, tau3, u, plans, P, NO_DISTURBANCE, dt, n_sub, S)

"""Public model API: mass matrix, bias forces, energy, sensors, static equilibrium and the simulator.

Every function here is a thin, validating wrapper around the compiled kernel
(:mod:`balarm_env.physics.kernel`); none of them re-derives the physics.

Coordinates are the model's (docs/model.md) ``q = [y, theta, q1, q2, q3]``: base bounce from the springs' unstretched
position [m], base pitch [rad], the main arm's two joint angles and the compensating joint angle [rad].
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from . import kernel as K
from .motion import MotionPlan, paper_motion
from .params import Params

__all__ = [
    "mass_matrix", "bias_forces", "arm_moments", "mechanical_energy", "body_points", "static_equilibrium",
    "Equilibrium", "Sensors", "Simulator", "as_vector", "as_scalar", "DEFAULT_DT", "DEFAULT_SUBSTEP", "stiffest_modes",
    "check_substep",
]

DEFAULT_DT = 0.01         # control period [s] (100 Hz)
DEFAULT_SUBSTEP = 0.0025  # RK4 substep [s]; chosen by measurement, see tests/test_integration_accuracy.py


def _check_params(params: Params | None) -> np.ndarray:
    if params is None:
        params = Params()
    if not isinstance(params, Params):
        raise TypeError(f"params must be a balarm_env.physics.Params, got {type(params).__name__}")
    return params.to_array()


def as_vector(name: str, value: npt.ArrayLike, size: int) -> np.ndarray:
    """``value`` as a finite float64 vector of length ``size``, or a ValueError that says what is wrong."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a numeric array of shape ({size},): {e}") from None
    if a.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinite entries: {a.tolist()}")
    return np.ascontiguousarray(a)


def as_scalar(name: str, value: Any) -> float:
    """``value`` as a finite float, or a ValueError that names it and says what is wrong. A string is refused
    (``'3'`` is not read as 3: a number given as text is more often a mistake than a convenience)."""
    if isinstance(value, (str, bytes)):
        raise ValueError(f"{name} must be a real number, got the string {value!r}; pass a number")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return v


def _fluid(fluid_mass: float, params_array: np.ndarray) -> float:
    mf = as_scalar("fluid_mass", fluid_mass)
    if not 0.0 <= mf <= params_array[K.P_MFMAX]:
        raise ValueError(f"fluid_mass must lie in [0, {params_array[K.P_MFMAX]}] kg (bellows capacity and "
                         f"inventory), got {mf}")
    return mf


def _inputs(q: npt.ArrayLike, qdot: npt.ArrayLike | None, fluid_mass: float,
            params: Params | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    p = _check_params(params)
    q = as_vector("q", q, 5)
    qd = np.zeros(5) if qdot is None else as_vector("qdot", qdot, 5)
    mf = _fluid(fluid_mass, p)
    return p, q, qd, mf


def _mass_bias(q: npt.ArrayLike, qdot: npt.ArrayLike | None, fluid_mass: float,
               params: Params | None) -> tuple[np.ndarray, np.ndarray]:
    p, q, qd, mf = _inputs(q, qdot, fluid_mass, params)
    M = np.empty((5, 5))
    b = np.empty(5)
    K.mass_bias(q, qd, mf, p, M, b)
    return M, b


def mass_matrix(q: npt.ArrayLike, fluid_mass: float, params: Params | None = None) -> np.ndarray:
    """The 5x5 mass matrix M(q, m_f) for q = [y, theta, q1, q2, q3] with fluid_mass in the bellows."""
    return _mass_bias(q, None, fluid_mass, params)[0]


def bias_forces(q: npt.ArrayLike, qdot: npt.ArrayLike, fluid_mass: float, params: Params | None = None) -> np.ndarray:
    """Coriolis, centrifugal and gravity forces b(q, q', m_f), so that M q'' + b = Q."""
    return _mass_bias(q, qdot, fluid_mass, params)[1]


def body_points(q: npt.ArrayLike, params: Params | None = None) -> dict[str, np.ndarray]:
    """World (x, y) positions of the base COM, both pivots, the elbow, the payload and the bellows tip."""
    p = _check_params(params)
    q = as_vector("q", q, 5)
    y, th, q1, q2, q3 = q
    base = np.array([0.0, y])

    def e(a: float) -> np.ndarray:
        return np.array([math.cos(a), math.sin(a)])

    main_pivot = base + p[K.P_R0] * e(th + p[K.P_PHI0])
    elbow = main_pivot + p[K.P_L1] * e(th + p[K.P_PHI0] + q1)
    payload = elbow + p[K.P_L2] * e(th + p[K.P_PHI0] + q1 + q2)
    comp_pivot = base + p[K.P_RS1] * e(th + p[K.P_BETA1])
    tip = comp_pivot + p[K.P_L3] * e(th + p[K.P_BETA1] + q3)
    return {"base": base, "main_pivot": main_pivot, "elbow": elbow, "payload": payload,
            "comp_pivot": comp_pivot, "tip": tip}


def arm_moments(q: npt.ArrayLike, qdot: npt.ArrayLike | None = None, qddot: npt.ArrayLike | None = None,
                fluid_mass: float = 5.0,
                params: Params | None = None) -> tuple[float, float, float]:
    """(T_main, T_comp, F_arm_y): the arms' moments on the base about its COM and their vertical force.

    With ``qdot`` and ``qddot`` omitted (zero) these are the static gravity loads of the configuration q.
    """
    p, q, qd, mf = _inputs(q, qdot, fluid_mass, params)
    qdd = np.zeros(5) if qddot is None else as_vector("qddot", qddot, 5)
    t_main, t_comp, f_arm = K.arm_loads(q, qd, qdd, mf, p)
    return float(t_main), float(t_comp), float(f_arm)


def mechanical_energy(q: npt.ArrayLike, qdot: npt.ArrayLike, fluid_mass: float, params: Params | None = None) -> float:
    """Kinetic + gravitational + suspension-spring + end-stop-spring energy [J]."""
    p, q, qd, mf = _inputs(q, qdot, fluid_mass, params)
    M = np.empty((5, 5))
    K.mass_bias(q, qd, mf, p, M, np.empty(5))
    kinetic = 0.5 * qd @ M @ qd
    grav = K.gravity_potential(q, mf, p)
    y, th = q[0], q[1]
    d1 = y + p[K.P_H1] * th
    d2 = y - p[K.P_H2] * th
    springs = 0.5 * p[K.P_K1] * d1 * d1 + 0.5 * p[K.P_K2] * d2 * d2
    pen = max(q[4] - p[K.P_Q3MAX], p[K.P_Q3MIN] - q[4], 0.0)
    stops = 0.5 * p[K.P_KSTOP] * pen * pen
    return float(kinetic + grav + springs + stops)


class Equilibrium(NamedTuple):
    """Static equilibrium of a configuration: base bounce and pitch, and the torques that hold it."""

    y: float          # base bounce from the springs' unstretched position [m]
    theta: float      # base pitch [rad]
    tau3: float       # compensating-joint holding torque [N m]
    tau1: float       # main-arm servo torque, joint 1 [N m]
    tau2: float       # main-arm servo torque, joint 2 [N m]
    t_main: float     # main arm's moment on the base about its COM [N m]
    t_comp: float     # compensating arm's moment on the base about its COM [N m]


def static_equilibrium(q1: float, q2: float, q3: float, fluid_mass: float,
                       params: Params | None = None, ground: tuple[float, float] = (0.0, 0.0)) -> Equilibrium:
    """Rest position of the base on its springs for fixed joint angles, and the torques that hold it.

    Solves the y and theta rows of ``b_gravity(q) = Q_springs(q)`` by Newton's method to machine precision.
    ``ground``: static ground heights (g1, g2) [m] under the front and the rear support (a machine parked on
    uneven ground): the springs then push k1 g1 + k2 g2 more on the y row and h1 k1 g1 - h2 k2 g2 on the
    theta row (kernel._suspension_forces with the ground still).
    """
    p = _check_params(params)
    q1, q2, q3 = (as_scalar(n, v) for n, v in (("q1", q1), ("q2", q2), ("q3", q3)))
    mf = _fluid(fluid_mass, p)

    # one compiled call per Newton iteration: the residual at x and at x +- d along y and theta
    Q = np.zeros((5, 5))
    Q[:, K.Q_1], Q[:, K.Q_2], Q[:, K.Q_3] = q1, q2, q3
    MF = np.full(5, mf)
    out = np.empty((5, K.NST))
    step = 1e-6 * np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    res = [K.ST_RY, K.ST_RTH]
    g1, g2 = (as_scalar(n, v) for n, v in (("ground[0]", ground[0]), ("ground[1]", ground[1])))
    k1, k2, h1, h2 = p[K.P_K1], p[K.P_K2], p[K.P_H1], p[K.P_H2]
    lift = np.array([k1 * g1 + k2 * g2, h1 * k1 * g1 - h2 * k2 * g2])
    x = np.zeros(2)
    for _ in range(50):
        Q[:, :2] = x + step
        K.statics(Q, MF, p, out)
        r = out[0, res] + lift
        J = np.column_stack([(out[1, res] - out[2, res]) / 2e-6, (out[3, res] - out[4, res]) / 2e-6])
        dx = np.linalg.solve(J, -r)
        x = x + dx
        if np.max(np.abs(dx)) < 1e-15 or np.all(np.abs(dx) <= 1e-13 * np.abs(x)):   # (relative: huge loads)
            break
    else:
        raise ValueError(f"no static equilibrium found for q = ({q1:.4g}, {q2:.4g}, {q3:.4g}) rad with "
                         f"{mf:.4g} kg in the bellows (last y = {x[0]:.4g} m, pitch = {x[1]:.4g} rad): check that the "
                         "springs (spring_k1, spring_k2) can carry the masses")
    Q[0, :2] = x
    K.statics(Q[:1], MF[:1], p, out[:1])
    s = out[0]
    # Holding torque: the compensating joint's gravity torque, less the end stops' if q3 is outside its travel.
    return Equilibrium(float(x[0]), float(x[1]), float(s[K.ST_HOLD] - s[K.ST_STOP]), float(s[K.ST_TAU1]),
                       float(s[K.ST_TAU2]), float(s[K.ST_TMAIN]), float(s[K.ST_TCOMP]))


class Sensors(NamedTuple):
    """What the rig's sensors read after a step (see the kernel's S_* layout)."""

    t_arms: float       # moment of both arms on the base about its COM (the paper's error torque) [N m]
    t_main: float       # main arm's share [N m]
    t_comp: float       # compensating arm's share [N m]
    f_arm: float        # vertical force of both arms on the base [N]
    tau1: float         # main-arm servo torque, joint 1 [N m]
    tau2: float         # main-arm servo torque, joint 2 [N m]
    tau_stop: float     # end-stop torque on the compensating joint [N m]
    ydd: float          # base vertical acceleration [m/s²]
    thetadd: float      # base pitch acceleration [rad/s²]
    q3dd: float         # compensating joint acceleration [rad/s²]
    flow: float         # fluid flow into the bellows [kg/s]
    tau3: float         # compensating joint torque applied [N m]

    @classmethod
    def from_row(cls, row: np.ndarray) -> Sensors:
        return cls(*(float(v) for v in row))


@dataclass
class _Batch:
    X: np.ndarray
    T: np.ndarray
    tau3: np.ndarray
    u: np.ndarray
    plans: np.ndarray
    P: np.ndarray
    S: np.ndarray


class Simulator:
    """One BalArm system, advanced by control steps of ``dt`` with fixed-step RK4 substeps.

    The free coordinates [y, theta, q3], the valve opening and the bellows fluid are integrated; the main
    arm follows its :class:`MotionPlan` exactly. Internally this is a batch of one for the compiled
    :func:`kernel.step_batch`, exactly as the vector environment's batch of N.
    """

    def __init__(self, params: Params | None = None, dt: float = DEFAULT_DT,
                 substep: float = DEFAULT_SUBSTEP) -> None:
        self.params = Params() if params is None else params
        p = _check_params(self.params)
        dt = as_scalar("dt", dt)
        substep = as_scalar("substep", substep)
        if dt <= 0 or substep <= 0:
            raise ValueError(f"dt and substep must be > 0, got dt={dt}, substep={substep}")
        n = round(dt / substep)
        if n < 1 or abs(n * substep - dt) > 1e-9 * dt:
            raise ValueError(f"dt={dt} must be an integer multiple of substep={substep}")
        self.dt = dt
        self.n_substeps = int(n)
        self.plan = paper_motion()
        self._b = _Batch(X=np.zeros((1, K.NX)), T=np.zeros(1), tau3=np.zeros(1), u=np.zeros(1),
                         plans=self.plan.array[None].copy(), P=p[None].copy(), S=np.zeros((1, K.NS)))

    # ---- state accessors ----
    @property
    def state(self) -> np.ndarray:
        """Copy of [y, theta, q3, y', theta', q3', fluid_mass, valve_opening]."""
        return self._b.X[0, :].copy()

    @property
    def t(self) -> float:
        return float(self._b.T[0])

    @property
    def q(self) -> np.ndarray:
        """Generalised coordinates [y, theta, q1, q2, q3] now."""
        x = self._b.X[0]
        qm, _, _ = self.plan.evaluate(self.t)
        return np.array([x[K.X_Y], x[K.X_TH], qm[0], qm[1], x[K.X_Q3]])

    @property
    def qdot(self) -> np.ndarray:
        x = self._b.X[0]
        _, qmd, _ = self.plan.evaluate(self.t)
        return np.array([x[K.X_YD], x[K.X_THD], qmd[0], qmd[1], x[K.X_Q3D]])

    @property
    def fluid_mass(self) -> float:
        return float(self._b.X[0, K.X_MF])

    @property
    def sump_mass(self) -> float:
        return float(self.params.fluid_inventory - self._b.X[0, K.X_MF])

    @property
    def valve_opening(self) -> float:
        return float(self._b.X[0, K.X_OPEN])

    @property
    def sensors(self) -> Sensors:
        return Sensors.from_row(self._b.S[0])

    def energy(self) -> float:
        return mechanical_energy(self.q, self.qdot, self.fluid_mass, self.params)

    # ---- simulation ----
    def reset(self, plan: MotionPlan | None = None, q3: float = 0.0, fluid_mass: float = 5.0,
              valve_opening: float = 0.0, t: float = 0.0) -> Equilibrium:
        """Base at rest at the static equilibrium of the plan's start; returns that equilibrium."""
        if plan is not None:
            if not isinstance(plan, MotionPlan):
                raise TypeError(f"plan must be a MotionPlan, got {type(plan).__name__}")
            self.plan = plan
        valve_opening = as_scalar("valve_opening", valve_opening)
        if abs(valve_opening) > 1.0:
            raise ValueError(f"valve_opening must lie in [-1, 1], got {valve_opening}")
        t = as_scalar("t", t)
        qm, _, _ = self.plan.evaluate(t)
        eq = static_equilibrium(qm[0], qm[1], q3, fluid_mass, self.params)
        check_substep([eq.y, eq.theta, qm[0], qm[1], q3], fluid_mass, self.params, self.dt / self.n_substeps,
                      self.dt)
        self._b.plans = self.plan.array[None].copy()
        self._b.X[0] = (eq.y, eq.theta, float(q3), 0.0, 0.0, 0.0, float(fluid_mass), valve_opening)
        self._b.T[0] = t
        self._b.tau3[0] = eq.tau3
        self._b.u[0] = 0.0
        p = self._b.P[0]
        K.sensors(t, self._b.X[0], eq.tau3, 0.0, self._b.plans[0], p, self._b.S[0])
        return eq

    def set_state(self, x: npt.ArrayLike, t: float | None = None) -> None:
        """Overwrite the state vector (layout of :attr:`state`)."""
        x = as_vector("state", x, K.NX)
        if not 0.0 <= x[K.X_MF] <= self.params.fluid_max:
            raise ValueError(f"state fluid_mass must lie in [0, {self.params.fluid_max}], got {x[K.X_MF]}")
        if abs(x[K.X_OPEN]) > 1.0:
            raise ValueError(f"state valve_opening must lie in [-1, 1], got {x[K.X_OPEN]}")
        self._b.X[0] = x
        if t is not None:
            self._b.T[0] = as_scalar("t", t)

    def step(self, tau3: float, valve: float = 0.0) -> Sensors:
        """Advance one control step holding joint torque ``tau3`` [N m] and valve command ``valve``."""
        tau3 = as_scalar("tau3", tau3)
        valve = as_scalar("valve", valve)
        if abs(tau3) > self.params.tau_max:
            raise ValueError(f"tau3={tau3} N m exceeds tau_max={self.params.tau_max} N m; "
                             "saturate the command before stepping")
        if abs(valve) > 1.0:
            raise ValueError(f"valve command must lie in [-1, 1], got {valve}")
        b = self._b
        b.tau3[0] = tau3
        b.u[0] = valve
        K.step_batch(b.X, b.T, b.tau3, b.u, b.plans, b.P, self.dt, self.n_substeps, b.S)
        return Sensors.from_row(b.S[0])

    def derivative(self, t: float, x: npt.ArrayLike, tau3: float, valve: float = 0.0) -> np.ndarray:
        """dx/dt of a state vector: the kernel's own right-hand side (for reference integrators)."""
        dx = np.empty(K.NX)
        K.derivative(float(t), as_vector("state", x, K.NX), float(tau3), float(valve), self._b.plans[0],
                     self._b.P[0], dx)
        return dx


# RK4's amplification factor R(z) = 1 + z + z²/2 + z³/6 + z⁴/24: a mode with eigenvalue λ is integrated
# stably at step h only if |R(λh)| <= 1 (on the imaginary axis up to |λh| = 2.83, on the real axis 2.79).
def _rk4_growth(z: np.ndarray) -> np.ndarray:
    return np.asarray(np.abs(1 + z + z ** 2 / 2 + z ** 3 / 6 + z ** 4 / 24))


def stiffest_modes(q: npt.ArrayLike, fluid_mass: float, params: Params | None = None) -> np.ndarray:
    """Eigenvalues [1/s] of the free coordinates' (y, theta, q3) linearised dynamics at configuration q:
    the mass matrix's free block against the suspension's springs and dampers and the end stops' (taken as
    engaged, the stiffest case). Gravity's small geometric stiffness is left out."""
    params = Params() if params is None else params
    p = _check_params(params)
    out = np.empty((1, K.NST))
    K.statics(as_vector("q", q, 5)[None].copy(), np.array([_fluid(fluid_mass, p)]), p, out)
    s = out[0]
    M = np.array([[s[K.ST_MYY], s[K.ST_MYTH], s[K.ST_MY3]],
                  [s[K.ST_MYTH], s[K.ST_MTHTH], s[K.ST_MTH3]],
                  [s[K.ST_MY3], s[K.ST_MTH3], s[K.ST_M33]]])   # M's free block, as the stepper solves it
    k1, k2, c1, c2 = params.spring_k1, params.spring_k2, params.damper_c1, params.damper_c2
    h1, h2 = params.spring_h1, params.spring_h2
    Kf = np.array([[k1 + k2, k1 * h1 - k2 * h2, 0.0],
                   [k1 * h1 - k2 * h2, k1 * h1 ** 2 + k2 * h2 ** 2, 0.0],
                   [0.0, 0.0, params.stop_stiffness]])
    Cf = np.array([[c1 + c2, c1 * h1 - c2 * h2, 0.0],
                   [c1 * h1 - c2 * h2, c1 * h1 ** 2 + c2 * h2 ** 2, 0.0],
                   [0.0, 0.0, params.stop_damping]])
    # det(λ² M + λ C + K) = 0. M = L L^T (symmetric positive definite): with z = L^T x the problem is the
    # standard one of the companion matrix of (L^-1 K L^-T, L^-1 C L^-T), no inverse of M itself.
    try:
        Li = np.linalg.inv(np.linalg.cholesky(M))
    except np.linalg.LinAlgError:   # not positive definite (degenerate masses): the generalised problem
        from scipy.linalg import eigvals
        lam: np.ndarray = eigvals(np.block([[np.zeros((3, 3)), np.eye(3)], [-Kf, -Cf]]),
                                  np.block([[np.eye(3), np.zeros((3, 3))], [np.zeros((3, 3)), M]]))
    else:
        A = np.block([[np.zeros((3, 3)), np.eye(3)], [-(Li @ Kf @ Li.T), -(Li @ Cf @ Li.T)]])
        lam = np.linalg.eigvals(A)
    finite: np.ndarray = lam[np.isfinite(lam)]
    return finite


def check_substep(q: npt.ArrayLike, fluid_mass: float, params: Params, substep: float, dt: float = DEFAULT_DT) -> None:
    """ValueError unless RK4 at ``substep`` integrates every mode of :func:`stiffest_modes` stably; the
    message names the largest stable substep that divides the control period ``dt``."""
    lam = stiffest_modes(q, fluid_mass, params)
    lam = lam[lam.real <= 0.0]   # a growing mode is the physics', not the integrator's: RK4 follows it
    if len(lam) == 0 or np.max(_rk4_growth(lam * substep)) <= 1.0 + 1e-12:
        return
    fastest = float(np.max(np.abs(lam)))
    us = round(dt * 1e6)   # candidate substeps: whole microseconds that divide the control period
    for n in (n for n in range(round(dt / substep) + 1, us + 1) if us % n == 0):
        h = us // n * 1e-6
        if np.max(_rk4_growth(lam * h)) <= 1.0 + 1e-12:
            break
    raise ValueError(
        f"RK4 with substep={substep} s is unstable for these parameters: their stiffest mode is "
        f"{fastest:.4g} rad/s (spring_k1={params.spring_k1:.4g}, spring_k2={params.spring_k2:.4g} N/m, "
        f"stop_stiffness={params.stop_stiffness:.4g} N m/rad); the simulation would diverge. Use substep={h:g} "
        f"(it divides the {dt} s control period and is stable), or softer springs")

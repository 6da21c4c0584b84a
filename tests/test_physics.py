"""Physics validation: every property docs/model.md asks of the model, each computed here."""
from __future__ import annotations

import math

import numpy as np
import pytest

import independent as ind
from balarm_env.physics import (
    MotionPlan,
    Params,
    Segment,
    Simulator,
    arm_moments,
    bias_forces,
    mass_matrix,
    mechanical_energy,
    paper_motion,
    static_equilibrium,
)
from balarm_env.physics import kernel as K
from balarm_env.physics.constraint import comp_arm_constraint, main_arm_constraint

DEG = math.pi / 180
P = Params()


def random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.3, 0.3), rng.uniform(-3, 3),
                      rng.uniform(-3, 3), rng.uniform(-1.2, 1.4)])
        qd = rng.uniform(-3, 3, 5)
        yield q, qd, rng.uniform(0, 6)


# ---------------- mass matrix and bias forces ----------------

def test_mass_matrix_symmetric_positive_definite():
    for q, _qd, mf in random_states(200):
        M = mass_matrix(q, mf, P)
        assert np.array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 1e-6


def test_mass_matrix_matches_complex_step_jacobians():
    worst = 0.0
    for q, _qd, mf in random_states(100, seed=1):
        M = mass_matrix(q, mf, P)
        R = ind.mass_matrix_ref(q, mf, P)
        worst = max(worst, np.abs(M - R).max() / np.abs(R).max())
    assert worst < 1e-9, worst


def test_bias_forces_match_independent_formulation():
    worst = 0.0
    for q, qd, mf in random_states(100, seed=2):
        b = bias_forces(q, qd, mf, P)
        R = ind.bias_ref(q, qd, mf, P)
        worst = max(worst, np.abs(b - R).max() / np.abs(R).max())
    assert worst < 1e-9, worst


def test_bias_velocity_terms_are_quadratic_and_gravity_is_static():
    q, qd, mf = next(random_states(1, seed=3))
    b0 = bias_forces(q, np.zeros(5), mf, P)
    b1 = bias_forces(q, qd, mf, P)
    b2 = bias_forces(q, 2 * qd, mf, P)
    np.testing.assert_allclose(b2 - b0, 4 * (b1 - b0), rtol=1e-10, atol=1e-10)
    # y row of the gravity part is the total weight
    assert b0[0] == pytest.approx(P.total_mass * P.gravity, rel=1e-12)


def test_total_mass_in_the_y_row():
    for q, _qd, mf in random_states(20, seed=4):
        assert mass_matrix(q, mf, P)[0, 0] == pytest.approx(P.total_mass, rel=1e-14)


# ---------------- the paper's constraint method ----------------

def test_constraint_method_matches_model_for_clamped_base_along_trajectory():
    plan = paper_motion()
    theta = -0.002
    worst = {"tau": 0.0, "T": 0.0, "F": 0.0}
    for t in np.linspace(0.0, 4.0, 81):
        qm, qmd, qmdd = plan.evaluate(t)
        # compensating arm on its own smooth trajectory, fluid mass varying
        q3, q3d, q3dd = 0.3 * math.sin(2 * t), 0.6 * math.cos(2 * t), -1.2 * math.sin(2 * t)
        mf = 3.0 + math.sin(t)
        q = np.array([-0.0036, theta, qm[0], qm[1], q3])
        qd = np.array([0, 0, qmd[0], qmd[1], q3d])
        qdd = np.array([0, 0, qmdd[0], qmdd[1], q3dd])
        gen = mass_matrix(q, mf, P) @ qdd + bias_forces(q, qd, mf, P)
        ms = main_arm_constraint(theta, qm, qmd, qmdd, P)
        cs = comp_arm_constraint(theta, q3, q3d, q3dd, mf, P)
        taus = np.array([ms["tau1"], ms["tau2"], cs["tau3"]])
        worst["tau"] = max(worst["tau"], np.abs(gen[2:] - taus).max() / np.abs(taus).max())
        # clamped base: the arms' moment on the base is minus the pitch row of the arms' terms
        T_ref = ms["T_main"] + cs["T_comp"]
        worst["T"] = max(worst["T"], abs(-gen[1] - T_ref) / max(abs(T_ref), 1.0))
        tm, tc, fa = arm_moments(q, qd, qdd, mf, P)
        worst["T"] = max(worst["T"], abs(tm - ms["T_main"]) / abs(ms["T_main"]),
                         abs(tc - cs["T_comp"]) / abs(cs["T_comp"]))
        worst["F"] = max(worst["F"], abs(fa + ms["F01y"] + cs["F03y"]) / abs(fa))
    assert max(worst.values()) < 1e-9, worst


def test_constraint_system_static_weights():
    """At rest the pivot force carries the whole main arm's weight, payload included (B13 erratum)."""
    ms = main_arm_constraint(0.0, [20 * DEG, -90 * DEG], [0, 0], [0, 0], P)
    w = (P.link1_mass + P.link2_mass + P.payload_mass) * P.gravity
    assert ms["F01y"] == pytest.approx(w, rel=1e-12)
    assert ms["T_main"] == pytest.approx(-23.5, rel=0.01)


# ---------------- the model's check values (docs/model.md) ----------------

def test_check_values():
    q = np.array([0.0, 0.0, 20 * DEG, -90 * DEG, 0.0])
    t_main, t_comp, _ = arm_moments(q, fluid_mass=5.0, params=P)
    assert t_main == pytest.approx(-23.5, rel=0.01)
    assert t_comp == pytest.approx(17.8, rel=0.01)
    assert t_main + t_comp == pytest.approx(-5.7, rel=0.01)
    eq = static_equilibrium(20 * DEG, -90 * DEG, 0.0, 5.0, P)
    assert eq.y == pytest.approx(-3.62e-3, rel=0.01)


def test_static_equilibrium_is_at_rest():
    sim = Simulator(P)
    eq = sim.reset(MotionPlan(20 * DEG, -90 * DEG), q3=0.2, fluid_mass=4.0)
    s = sim.sensors
    assert abs(s.ydd) < 1e-10 and abs(s.thetadd) < 1e-10 and abs(s.q3dd) < 1e-10
    # the springs carry the arms' moment
    assert eq.t_main + eq.t_comp == pytest.approx(P.pitch_stiffness * eq.theta, rel=1e-9)
    for _ in range(100):
        sim.step(eq.tau3, 0.0)
    assert abs(sim.state[K.X_TH] - eq.theta) < 1e-12
    assert abs(sim.state[K.X_Y] - eq.y) < 1e-12


def test_statics_rows_match_the_model_api():
    """kernel.statics (the equilibrium's residual, the holding torques, the free block of M, in one call)
    against mass_matrix, bias_forces and arm_moments at rest, and the springs written out here."""
    states = list(random_states(30, seed=11))
    Q = np.array([q for q, _, _ in states])
    MF = np.array([mf for _, _, mf in states])
    out = np.empty((len(Q), K.NST))
    K.statics(Q, MF, P.to_array(), out)
    free = [K.Q_Y, K.Q_TH, K.Q_3]
    for (q, _, mf), s in zip(states, out):
        M, b = mass_matrix(q, mf, P), bias_forces(q, np.zeros(5), mf, P)
        blk = np.array([[s[K.ST_MYY], s[K.ST_MYTH], s[K.ST_MY3]], [s[K.ST_MYTH], s[K.ST_MTHTH], s[K.ST_MTH3]],
                        [s[K.ST_MY3], s[K.ST_MTH3], s[K.ST_M33]]])
        np.testing.assert_allclose(blk, M[np.ix_(free, free)], rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose([s[K.ST_TAU1], s[K.ST_TAU2], s[K.ST_HOLD]], b[2:], rtol=1e-13, atol=1e-12)
        tm, tc, _ = arm_moments(q, fluid_mass=mf, params=P)
        np.testing.assert_allclose([s[K.ST_TMAIN], s[K.ST_TCOMP]], [tm, tc], rtol=1e-13, atol=1e-12)
        y, th = q[0], q[1]
        f1 = P.spring_k1 * (y + P.spring_h1 * th)
        f2 = P.spring_k2 * (y - P.spring_h2 * th)
        np.testing.assert_allclose([s[K.ST_RY], s[K.ST_RTH]],
                                   [-(f1 + f2) - b[0], -(P.spring_h1 * f1 - P.spring_h2 * f2) - b[1]],
                                   rtol=1e-12, atol=1e-9)
        beyond = max(q[4] - P.q3_max, P.q3_min - q[4], 0.0)
        assert s[K.ST_STOP] == pytest.approx(-math.copysign(P.stop_stiffness * beyond, q[4]), abs=1e-12)


def test_equilibrium_torques_equal_the_sensors_at_rest():
    sim = Simulator(P)
    eq = sim.reset(MotionPlan(35 * DEG, -70 * DEG), q3=-0.4, fluid_mass=2.5)
    s = sim.sensors
    for a, b in ((eq.tau1, s.tau1), (eq.tau2, s.tau2), (eq.t_main, s.t_main), (eq.t_comp, s.t_comp)):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-12)


def test_stiffest_modes_solve_the_generalised_eigenproblem():
    """The Cholesky form of stiffest_modes against scipy's generalised solver on the full model's M."""
    from scipy.linalg import eigvals

    from balarm_env.physics.model import stiffest_modes
    for k, (q, _, mf) in enumerate(random_states(5, seed=12)):
        prm = P.replace(spring_k1=P.spring_k1 * 10 ** k, spring_k2=P.spring_k2 * 10 ** k)
        free = [K.Q_Y, K.Q_TH, K.Q_3]
        M = mass_matrix(q, mf, prm)[np.ix_(free, free)]
        k1, k2, h1, h2 = prm.spring_k1, prm.spring_k2, prm.spring_h1, prm.spring_h2
        c1, c2 = prm.damper_c1, prm.damper_c2
        Kf = np.array([[k1 + k2, k1 * h1 - k2 * h2, 0], [k1 * h1 - k2 * h2, k1 * h1 ** 2 + k2 * h2 ** 2, 0],
                       [0, 0, prm.stop_stiffness]])
        Cf = np.array([[c1 + c2, c1 * h1 - c2 * h2, 0], [c1 * h1 - c2 * h2, c1 * h1 ** 2 + c2 * h2 ** 2, 0],
                       [0, 0, prm.stop_damping]])
        ref = eigvals(np.block([[np.zeros((3, 3)), np.eye(3)], [-Kf, -Cf]]),
                      np.block([[np.eye(3), np.zeros((3, 3))], [np.zeros((3, 3)), M]]))
        got = stiffest_modes(q, mf, prm)
        key = lambda z: (round(z.real, 3), round(z.imag, 3))  # noqa: E731
        # (the two differ in the 9th digit for the stiffest springs here, 10^4 x the defaults)
        np.testing.assert_allclose(sorted(got, key=key), sorted(ref, key=key), rtol=1e-7)


# ---------------- energy and power ----------------

def test_energy_conserved_without_dampers():
    params = P.replace(damper_c1=0.0, damper_c2=0.0, stop_damping=0.0, q3_min=-7.0, q3_max=7.0)
    sim = Simulator(params)
    sim.reset(MotionPlan(20 * DEG, -90 * DEG), q3=0.0, fluid_mass=5.0)
    x = sim.state
    x[K.X_Q3D] = 0.5      # the compensating arm swings freely as a pendulum through its lowest point
    x[K.X_THD] = 0.02
    sim.set_state(x)
    E0 = sim.energy()
    energies, kinetic = [], []
    for _ in range(1000):
        sim.step(0.0, 0.0)
        energies.append(sim.energy())
        M = mass_matrix(sim.q, sim.fluid_mass, params)
        kinetic.append(0.5 * sim.qdot @ M @ sim.qdot)
    scale = max(kinetic)           # energy exchanged in the motion
    drift = np.max(np.abs(np.array(energies) - E0)) / scale
    assert scale > 10.0            # the test exercises a large motion
    assert drift < 1e-6, drift


def test_power_balance_with_dampers_on():
    """E(T) - E(0) = integral of servo power + tau3 q3' - damper dissipation, main arm moving."""
    sim = Simulator(P, dt=0.001, substep=0.001)
    eq = sim.reset(paper_motion(), q3=0.0, fluid_mass=5.0)
    p = sim._b.P[0]
    S = np.empty(K.NS)

    def power(tau3):
        K.sensors(sim.t, sim._b.X[0], tau3, 0.0, sim._b.plans[0], p, S)
        x = sim._b.X[0]
        qd = sim.qdot
        d1 = x[K.X_YD] + P.spring_h1 * x[K.X_THD]
        d2 = x[K.X_YD] - P.spring_h2 * x[K.X_THD]
        diss = P.damper_c1 * d1 ** 2 + P.damper_c2 * d2 ** 2
        return S[K.S_TAU1] * qd[2] + S[K.S_TAU2] * qd[3] + tau3 * qd[4] - diss

    E0 = sim.energy()
    work, abs_work = 0.0, 0.0
    block = 10  # tau3 held for 10 substeps (one 100 Hz control period): Simpson's rule inside each block
    for _k in range(400):  # 4 s: the whole SRM turn and its aftermath
        x = sim.state
        tau3 = eq.tau3 + 200.0 * (0.0 - x[K.X_Q3]) - 20.0 * x[K.X_Q3D]
        vals = [power(tau3)]
        for _ in range(block):
            sim.step(tau3, 0.0)
            vals.append(power(tau3))
        w = np.array([1] + [4, 2] * (block // 2 - 1) + [4, 1]) * (0.001 / 3)
        work += float(w @ np.array(vals))
        abs_work += float(w @ np.abs(vals))
    dE = sim.energy() - E0
    assert abs_work > 1.0
    assert abs(dE - work) < 1e-6 * abs_work, (dE, work, abs_work)


# ---------------- hydraulics ----------------

@pytest.mark.parametrize("valve_tau,mode,inventory", [(0.05, "proportional", 6.0), (0.0, "proportional", 6.0),
                                                     (0.05, "bang_bang", 6.0), (0.0, "bang_bang", 3.0)])
def test_fluid_conserved_and_limits_hold(valve_tau, mode, inventory):
    params = P.replace(valve_tau=valve_tau, valve_mode=mode, fluid_inventory=inventory)
    sim = Simulator(params)
    eq = sim.reset(paper_motion(), fluid_mass=min(5.0, inventory - 0.5))
    rng = np.random.default_rng(7)
    hit_top = hit_bottom = False
    # charge until full, random commands, then discharge until empty
    commands = np.concatenate([np.ones(200), np.repeat(rng.uniform(-1.5, 1.5, 40).clip(-1, 1), 20),
                               -np.ones(1300)])
    for u in commands:
        x0 = sim.state
        sim.step(eq.tau3 - 300 * x0[K.X_Q3] - 30 * x0[K.X_Q3D], u)
        mf = sim.fluid_mass
        assert 0.0 <= mf <= params.fluid_max
        assert sim.sump_mass >= 0.0
        # the dynamics see the whole inventory at every step
        assert mass_matrix(sim.q, mf, params)[0, 0] == pytest.approx(params.total_mass, rel=1e-14)
        hit_top |= mf == params.fluid_max
        hit_bottom |= mf == 0.0
        assert abs(sim.valve_opening) <= 1.0
    assert hit_top and hit_bottom


def test_valve_flow_rate_and_lag():
    params = P.replace(valve_tau=0.0)
    sim = Simulator(params)
    eq = sim.reset(paper_motion(), fluid_mass=2.0)
    sim.step(eq.tau3, 1.0)
    assert sim.fluid_mass == pytest.approx(2.0 + params.max_flow * 0.01, rel=1e-12)
    sim = Simulator(P)
    eq = sim.reset(paper_motion(), fluid_mass=2.0)
    for _ in range(10):
        sim.step(eq.tau3, -1.0)
    t = 0.1
    assert sim.valve_opening == pytest.approx(-(1 - math.exp(-t / P.valve_tau)), rel=1e-6)
    moved = P.max_flow * (t - P.valve_tau * (1 - math.exp(-t / P.valve_tau)))
    assert sim.fluid_mass == pytest.approx(2.0 - moved, rel=1e-6)


def test_bang_bang_thresholds():
    params = P.replace(valve_tau=0.0, valve_mode="bang_bang")
    sim = Simulator(params)
    eq = sim.reset(paper_motion(), fluid_mass=2.0)
    for u, expect in [(0.3, 0.0), (0.34, 1.0), (-0.2, 0.0), (-0.5, -1.0)]:
        sim.step(eq.tau3, u)
        assert sim.valve_opening == expect


# ---------------- linearisation ----------------

def _linear_model(params, q, mf):
    """Analytic small-motion model of the free coordinates [y, theta, q3] about a static equilibrium."""
    free = [0, 1, 4]
    M = ind.mass_matrix_ref(q, mf, params)[np.ix_(free, free)]
    Ks = np.zeros((5, 5))
    Ks[:2, :2] = [[params.spring_k1 + params.spring_k2,
                   params.spring_k1 * params.spring_h1 - params.spring_k2 * params.spring_h2],
                  [params.spring_k1 * params.spring_h1 - params.spring_k2 * params.spring_h2,
                   params.pitch_stiffness]]
    Cs = np.zeros((5, 5))
    Cs[:2, :2] = [[params.damper_c1 + params.damper_c2,
                   params.damper_c1 * params.spring_h1 - params.damper_c2 * params.spring_h2],
                  [params.damper_c1 * params.spring_h1 - params.damper_c2 * params.spring_h2,
                   params.damper_c1 * params.spring_h1 ** 2 + params.damper_c2 * params.spring_h2 ** 2]]
    Kt = (Ks + ind.gravity_hessian(q, mf, params))[np.ix_(free, free)]
    Ct = Cs[np.ix_(free, free)]
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((3, 3)), np.eye(3)], [-Minv @ Kt, -Minv @ Ct]])
    return A


@pytest.mark.parametrize("damped", [False, True])
def test_linearised_frequencies_match_simulation(damped):
    from scipy.linalg import expm
    params = P if damped else P.replace(damper_c1=0.0, damper_c2=0.0)
    sim = Simulator(params, dt=0.001, substep=0.001)
    eq = sim.reset(MotionPlan(20 * DEG, -90 * DEG), q3=0.0, fluid_mass=5.0)
    q_eq = np.array([eq.y, eq.theta, 20 * DEG, -90 * DEG, 0.0])
    A = _linear_model(params, q_eq, 5.0)
    lam, V = np.linalg.eig(A)
    osc = sorted([i for i in range(6) if lam[i].imag > 1.0], key=lambda i: lam[i].imag)
    assert len(osc) == 2   # bounce and pitch (the held compensating joint adds one real pair)
    freqs = []
    for i in osc:
        v = V[:, i] / np.abs(V[:3, i]).max()
        x0 = 1e-6 * np.real(v)   # excite one mode
        x = sim.state
        x[:3] = [eq.y, eq.theta, 0.0]
        x[3:6] = 0.0
        x[[0, 1, 2, 3, 4, 5]] += x0
        sim.set_state(x, t=0.0)
        traj = []
        for _ in range(600):
            sim.step(eq.tau3, 0.0)
            traj.append(sim.state[:6] - np.array([eq.y, eq.theta, 0, 0, 0, 0]))
        traj = np.array(traj)
        ts = 0.001 * np.arange(1, 601)
        lin = np.array([np.real(expm(A * t) @ x0) for t in ts[49::50]])
        err = np.abs(traj[49::50, :2] - lin[:, :2]).max() / np.abs(lin[:, :2]).max()
        assert err < 1e-4, err
        # frequency from the simulation's zero crossings of the dominant coordinate
        c = int(np.argmax(np.abs(x0[:2]) / np.array([1.0, 0.25])))
        sgn = np.sign(traj[:, c])
        zc = np.nonzero(np.diff(sgn) != 0)[0]
        tz = ts[zc] - traj[zc, c] * 0.001 / (traj[zc + 1, c] - traj[zc, c])
        f_sim = 0.5 / np.mean(np.diff(tz))
        f_lin = lam[i].imag / (2 * math.pi)
        freqs.append((f_sim, f_lin))
        print(f"mode: linear {f_lin:.5f} Hz, simulated {f_sim:.5f} Hz, trajectory error {err:.2e}")
        assert f_sim == pytest.approx(f_lin, rel=1e-4)
    assert freqs[1][1] > 3 * freqs[0][1]  # pitch well below bounce


# ---------------- motion profiles ----------------

@pytest.mark.parametrize("shape", ["cycloidal", "quintic"])
def test_profile_derivatives_agree(shape):
    plan = MotionPlan(0.1, -0.2, [Segment(0.5, 2.0, 0.1, 0.9, shape), Segment(3.0, 4.0, 0.9, 0.3, shape)],
                      [Segment(1.0, 3.5, -0.2, 0.5, shape)])
    h = 1e-5
    for t in np.linspace(0, 5, 97):
        _q, qd, qdd = plan.evaluate(t)
        qp, qdp, _ = plan.evaluate(t + h)
        qm, qdm, _ = plan.evaluate(t - h)
        np.testing.assert_allclose(qd, (qp - qm) / (2 * h), atol=1e-6)
        np.testing.assert_allclose(qdd, (qdp - qdm) / (2 * h), atol=1e-4)
    for t in (0.5, 2.0, 3.0, 4.0):
        _, qd, qdd = plan.evaluate(t)
        assert abs(qd[0]) < 1e-12 and abs(qdd[0]) < 1e-9


def test_paper_motion():
    plan = paper_motion()
    assert plan.evaluate(0.0)[0] == pytest.approx([20 * DEG, -90 * DEG])
    assert plan.evaluate(3.5)[0] == pytest.approx([20 * DEG, -40 * DEG])
    assert plan.evaluate(2.0)[0][1] == pytest.approx(-65 * DEG)   # midpoint of a symmetric profile


# ---------------- batch kernel ----------------

def test_batch_equals_single_systems():
    """Rows of one batch call do not interact: six different systems stepped together give, bit for bit, what
    each gives stepped alone. (Simulator.step runs the same kernel function, so this checks the batching, not
    the physics: the integration is checked against scipy's DOP853 in test_integration_accuracy.py and the
    dynamics against tests/independent.py above.)"""
    rng = np.random.default_rng(5)
    sims, params = [], []
    for _ in range(6):
        prm = P.replace(payload_mass=float(rng.uniform(0, 15)), spring_k1=float(rng.uniform(32e3, 48e3)))
        s = Simulator(prm)
        s.reset(paper_motion(), q3=float(rng.uniform(-0.3, 0.3)), fluid_mass=float(rng.uniform(2, 6)))
        sims.append(s)
        params.append(prm.to_array())
    X = np.stack([s._b.X[0] for s in sims])
    T = np.zeros(6)
    plans = np.stack([s._b.plans[0] for s in sims])
    Pa = np.stack(params)
    S = np.zeros((6, K.NS))
    for _ in range(100):
        tau = rng.uniform(-40, 40, 6)
        u = rng.uniform(-1, 1, 6)
        K.step_batch(X, T, tau, u, plans, Pa, 0.01, 4, S)
        for i, s in enumerate(sims):
            s.step(tau[i], u[i])
            assert np.array_equal(s._b.X[0], X[i])
            assert np.array_equal(s._b.S[0], S[i])


# ---------------- sensors ----------------

def test_sensor_moments_are_consistent_in_free_motion():
    sim = Simulator(P)
    eq = sim.reset(paper_motion())
    for k in range(400):
        x = sim.state
        tau = np.clip(eq.tau3 + 40 * math.sin(0.05 * k) - 100 * x[K.X_Q3] - 10 * x[K.X_Q3D], -80, 80)
        s = sim.step(tau, 0.3 * math.sin(0.02 * k))
        assert s.t_arms == pytest.approx(s.t_main + s.t_comp, abs=1e-9)
        # vertical balance of the base: (M_b + sump) y'' = springs + arms' force - base weight
        x = sim.state
        fy = -(P.spring_k1 * (x[0] + P.spring_h1 * x[1]) + P.damper_c1 * (x[3] + P.spring_h1 * x[4])
               + P.spring_k2 * (x[0] - P.spring_h2 * x[1]) + P.damper_c2 * (x[3] - P.spring_h2 * x[4]))
        m_base = P.base_mass + sim.sump_mass
        assert m_base * s.ydd == pytest.approx(fy + s.f_arm - m_base * P.gravity, abs=1e-8)


# ---------------- bad input ----------------

def test_bad_input_raises_clear_errors():
    q = np.array([0.0, 0.0, 0.3, -1.5, 0.0])
    with pytest.raises(ValueError, match="NaN"):
        mass_matrix(np.array([0, np.nan, 0, 0, 0]), 5.0)
    with pytest.raises(ValueError, match="shape"):
        mass_matrix(np.zeros(4), 5.0)
    with pytest.raises(ValueError, match="qdot"):
        bias_forces(q, [0, 0, np.inf, 0, 0], 5.0)
    with pytest.raises(ValueError, match="fluid_mass"):
        mass_matrix(q, 7.0)
    with pytest.raises(ValueError, match="fluid_mass"):
        mass_matrix(q, float("nan"))
    with pytest.raises(ValueError, match="link1_mass"):
        Params(link1_mass=-1.0)
    with pytest.raises(ValueError, match="spring_k2"):
        Params(spring_k2=0.0)
    with pytest.raises(ValueError, match="base_length"):
        Params(base_length=float("nan"))
    with pytest.raises(ValueError, match="q3_min"):
        Params(q3_min=1.0, q3_max=0.5)
    with pytest.raises(ValueError, match="valve_mode"):
        Params(valve_mode="on_off")
    with pytest.raises(ValueError, match="link2_com"):
        Params(link2_com=0.3)
    with pytest.raises(TypeError, match="no field"):
        P.replace(spring_k=1.0)
    sim = Simulator()
    sim.reset()
    with pytest.raises(ValueError, match="tau3"):
        sim.step(float("nan"), 0.0)
    with pytest.raises(ValueError, match="valve"):
        sim.step(0.0, float("inf"))
    with pytest.raises(ValueError, match="tau_max"):
        sim.step(100.0, 0.0)
    with pytest.raises(ValueError, match="multiple"):
        Simulator(dt=0.01, substep=0.003)
    with pytest.raises(ValueError, match="overlap"):
        MotionPlan(0, 0, [Segment(0, 2, 0, 1), Segment(1, 3, 1, 2)])
    with pytest.raises(ValueError, match="continuous"):
        MotionPlan(0, 0, [Segment(0, 2, 0.5, 1)])
    with pytest.raises(ValueError, match="t_end"):
        Segment(2, 1, 0, 1)
    with pytest.raises(ValueError, match="state"):
        sim.set_state(np.full(8, np.nan))


def test_derived_quantities_follow_primary_fields():
    p2 = P.replace(link1_mass=2 * P.link1_mass)
    assert p2.link1_inertia == pytest.approx(2 * P.link1_inertia)
    assert p2.total_mass == pytest.approx(P.total_mass + P.link1_mass)
    assert P.base_inertia == pytest.approx(3.0 * (0.25 + 0.01) / 12)


def test_energy_function_includes_all_terms():
    q = np.array([-0.003, 0.01, 0.3, -1.5, 0.0])
    E1 = mechanical_energy(q, np.zeros(5), 5.0, P)
    q2 = q.copy()
    q2[0] += 1e-4
    E2 = mechanical_energy(q2, np.zeros(5), 5.0, P)
    dE = (E2 - E1) / 1e-4
    b = bias_forces(q + np.array([5e-5, 0, 0, 0, 0]), np.zeros(5), 5.0, P)   # (numpy: an elementwise sum)
    fy = P.spring_k1 * (q[0] + 5e-5 + P.spring_h1 * q[1]) + P.spring_k2 * (q[0] + 5e-5 - P.spring_h2 * q[1])
    assert dE == pytest.approx(b[0] + fy, rel=1e-6)

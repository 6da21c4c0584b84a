"""RK4 at the default substep against scipy's DOP853 (rtol 1e-10) on the paper's scenario (docs/model.md).

Both integrators run the same closed loop: the compensating arm is held by a PD + gravity feed-forward
controller sampled at 100 Hz from each integrator's own state (an open-loop replay of the torques would
measure the instability of an unheld arm, not the integrator). The valve command is a fixed sequence.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from balarm_env.physics import DEFAULT_SUBSTEP, Simulator, paper_motion
from balarm_env.physics import kernel as K


def _controller(tau_hold):
    def ctrl(x):
        return float(np.clip(tau_hold - 400.0 * x[K.X_Q3] - 40.0 * x[K.X_Q3D], -80, 80))
    return ctrl


def _valve(k):
    return 0.0 if k < 100 else -0.5 if k < 300 else 0.3 if k < 500 else 0.0


def pitch_error(substep, n_steps=1000):
    sim = Simulator(substep=substep)
    eq = sim.reset(paper_motion())
    ctrl = _controller(eq.tau3)
    x_ref = sim.state
    rk4, ref = [sim.state], [x_ref]
    for k in range(n_steps):
        sim.step(ctrl(sim.state), _valve(k))
        rk4.append(sim.state)
        tau, u, t0 = ctrl(x_ref), _valve(k), k * sim.dt
        sol = solve_ivp(lambda t, y, tau=tau, u=u: sim.derivative(t, y, tau, u), (t0, t0 + sim.dt), x_ref,
                        method="DOP853", rtol=1e-10, atol=1e-13)
        x_ref = sol.y[:, -1]
        ref.append(x_ref)
    rk4, ref = np.array(rk4), np.array(ref)
    return np.abs(rk4[:, K.X_TH] - ref[:, K.X_TH]).max() / np.abs(ref[:, K.X_TH]).max()


def test_default_substep_meets_model_bound():
    """docs/model.md: over a 10 s episode, pitch within 1e-3 max|theta| of DOP853 at rtol 1e-10."""
    err = pitch_error(DEFAULT_SUBSTEP)
    assert err < 1e-3, err


def test_error_shrinks_with_substep():
    """Fourth-order convergence: halving the substep cuts the error by about 16 (2 s window)."""
    e1 = pitch_error(0.005, n_steps=200)
    e2 = pitch_error(0.0025, n_steps=200)
    assert e2 < e1 / 8, (e1, e2)


# ---------------- the moving ground: exact at a bump's edges ----------------

def _ground_setup(bump: bool, substep: float = DEFAULT_SUBSTEP, split: bool = True):
    """An engine row on class A at 0.5 m/s, the main arm still, with or without a 3 mm half-sine bump whose
    four edges (front and rear support, on and off: 0.3013, 0.7013, 1.1013 and 1.5013 s) fall inside
    substeps; ``split``: the substeps split at the edges (kernel.D_EDGES)."""
    import gymnasium as gym

    from balarm_env.envs import Levels
    from balarm_env.envs.core import BatchEngine, Task
    from balarm_env.physics import MotionPlan
    lv = Levels(road_class="A", speed=0.5, bump_height=0.003 if bump else 0.0, bump_length=0.2 if bump else 0.0)
    env = gym.make("BalArm-v1", substep=substep).unwrapped
    env.reset(seed=0)
    q1, q2 = env.task.plan.starts
    task = Task(env.task.params, MotionPlan(q1, q2), env.task.q3_start, env.task.fluid_start)
    e = BatchEngine(1, env.config, with_road=True)
    e.reset_row(0, task, 5, lv)
    e.D[0, K.D_BUMP_S] = 0.5 * 0.3013
    e.D[0, K.D_EDGES] = 1.0 if split else 0.0
    hold = float(e.act[0, 0]) * task.params.tau_max
    return e, task, hold


def _torque(x, hold, task):   # the PD loop holding the compensating joint at its start, at 100 Hz
    return hold - 400.0 * (x[K.X_Q3] - task.q3_start) - 40.0 * x[K.X_Q3D]


STEPS = 170


def _rk4_pitch(bump: bool, substep: float = DEFAULT_SUBSTEP, split: bool = True) -> np.ndarray:
    e, task, hold = _ground_setup(bump, substep, split)
    out = []
    for _ in range(STEPS):
        e.act[0] = (_torque(e.X[0], hold, task) / task.params.tau_max, 0.0)
        e.step()
        out.append(e.X[0, K.X_TH])
    return np.array(out)


def _reference_pitch(bump: bool) -> np.ndarray:
    """DOP853 (rtol 1e-11) on the same right-hand side and its own closed loop, stopped and restarted at
    each edge (1e-12 s either side of it), where the ground's rate jumps: converged."""
    from balarm_env.physics import DEFAULT_DT
    e, task, hold = _ground_setup(bump)
    d, plan, params = e.D[0].copy(), e.plans[0].copy(), e.P[0].copy()
    w = params[K.P_H1] + params[K.P_H2]
    sb, ln, v = d[K.D_BUMP_S], d[K.D_BUMP_L], d[K.D_SPEED]
    edges = sorted((sb + a) / v for a in (0.0, ln, w, ln + w)) if bump else []
    y = e.X[0].copy()

    def f(t, x, tau):
        dx = np.zeros(K.NX)
        K.derivative_disturbed(t, np.ascontiguousarray(x), tau, 0.0, plan, params, d, dx)
        return dx
    out = []
    for k in range(STEPS):
        tau, t0, t1 = _torque(y, hold, task), k * DEFAULT_DT, (k + 1) * DEFAULT_DT
        cuts = [t0, *[c for c in edges if t0 < c < t1], t1]
        for a, b in itertools.pairwise(cuts):
            a2 = a + 1e-12 if a != t0 else a
            b2 = b - 1e-12 if b != t1 else b
            y = solve_ivp(f, (a2, b2), y, method="DOP853", rtol=1e-11, atol=1e-14, args=(tau,)).y[:, -1]
        out.append(y[K.X_TH])
    return np.array(out)


@pytest.mark.slow
def test_the_bumps_edges_cost_no_accuracy_once_the_substeps_split_there():
    """A bump's edges make the ground's rate jump. A substep straddling one integrates it to first order only:
    the pitch error is then hundreds of times the road's own. Split at the edges, the error is fourth order
    again (halving the substep cuts it by more than 8) and within 1e-6 of the largest pitch, inside the
    model's 1e-3 with the margin the ideal plant has."""
    road_ref, bump_ref = _reference_pitch(False), _reference_pitch(True)

    def err(rk4, ref):
        return np.abs(rk4 - ref).max() / np.abs(ref).max()
    road = err(_rk4_pitch(False), road_ref)
    straddled, split = err(_rk4_pitch(True, split=False), bump_ref), err(_rk4_pitch(True), bump_ref)
    half = err(_rk4_pitch(True, substep=DEFAULT_SUBSTEP / 2), bump_ref)
    msg = f"road {road:.3g}, bump straddled {straddled:.3g}, split {split:.3g}, split at half the substep {half:.3g}"
    assert straddled > 100 * road and straddled > 100 * split, msg
    assert split < 1e-6 and half < split / 8, msg

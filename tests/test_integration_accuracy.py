"""RK4 at the default substep against scipy's DOP853 (rtol 1e-10) on the paper's scenario (docs/model.md).

Both integrators run the same closed loop: the compensating arm is held by a PD + gravity feed-forward
controller sampled at 100 Hz from each integrator's own state (an open-loop replay of the torques would
measure the instability of an unheld arm, not the integrator). The valve command is a fixed sequence.
"""
from __future__ import annotations

import numpy as np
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

"""Model-predictive control of BalArm: box-constrained iLQR on the environment's own physics kernel.

Two controllers share one compiled solver:

* ``mpc-oracle`` (:class:`MPCOracle`) reads the *true* task and state from the env it is bound to
  (parameters, the whole main-arm plan, the exact physics state). It knows what no real controller knows,
  so it is an **upper bound** — the floor of the benchmark — never a fair baseline.
* ``mpc`` (:class:`MPC`) acts from the observation only, like every other baseline: nominal parameters,
  the payload read off the arm force at rest (as ``model-based`` does), the spring asymmetry fitted to the
  start's static pitch and then tracked online from one-step prediction errors, and the main-arm plan
  fitted to the observation's 0.5 s preview (one rest-to-rest quintic or cycloidal move of both joints,
  the profile family of the env's plans; it is extrapolated beyond the preview to the move's end).

The solver (one iLQR iteration per control step, warm-started by the previous solution shifted by one step):

* model: one 10 ms RK4 step of :func:`balarm_env.physics.kernel.step_batch` per MPC step (the env uses
  4 substeps), horizon ``horizon`` steps (default 100 = 1 s);
* linearisation: central finite differences in scaled states, all 2·(8 + 2) perturbations and the nominal
  in one ``step_batch`` call per MPC step;
* backward pass: the action box [-1, 1]² enforced exactly in each step by a 2-D box QP (clamped
  directions get no feedback), Levenberg-Marquardt regularisation;
* forward pass: a parallel line search over a few step sizes (one ``step_batch`` call per MPC step);
* cost: the env's reward terms (pitch, bounce, torque, valve; its weights and scales by default), plus a
  terminal cost on pitch, bounce and their rates (and the compensating joint's rate), and a small cost on
  the change of the action from step to step (``action_rate_weight``: without it the optimiser chatters the
  torque at 100 Hz against the bounce term once the pitch is cancelled; it is not part of the reward), and
  a terminal cost on the compensating joint's distance from its start angle (``q3_home_weight``). The
  bellows fill moves at most 0.5 kg/s, too slowly for a 1 s horizon to plan; without this term the MPC
  balances with the arm alone, drives it onto its end stop on some random tasks and is stuck there (RMS
  pitch above pi-hydraulic's on seeds 12, 35 and 36). With it, the static balance shifts to the bellows.

``python -m baselines.mpc --bench`` prints the time per control step.
"""
from __future__ import annotations

import math
import time

import numpy as np

from balarm_env._jit import njit
from balarm_env.envs import EnvConfig
from balarm_env.envs.observation import Readings
from balarm_env.physics import Params, static_equilibrium
from balarm_env.physics import kernel as K

from .controllers import Controller

__all__ = ["MPC", "MPCOracle", "MPC_DEFAULTS", "fit_plan", "mpc_solve", "benchmark", "demo_table"]

DT = 0.01
NU = 2
_PREVIEW_T = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])

# scales of the state (kernel layout) for the finite differences and the backward pass
_SX = np.array([2e-5, 2e-3, 0.05, 1e-3, 2e-2, 1.0, 0.5, 0.5])
_FD_X = 1e-3   # finite-difference step, in scaled units
_FD_U = 1e-3   # finite-difference step of the normalised actions
_ALPHAS = np.array([1.0, 0.5, 0.25, 0.1, 0.03])
_OMEGA_PITCH = 2 * math.pi * 2.27   # the base's pitch and bounce frequencies [rad/s] (README: linear model)
_OMEGA_BOUNCE = 2 * math.pi * 8.17

# cost/config array layout (cfg)
(_G_WP, _G_WB, _G_WT, _G_WV, _G_PS, _G_YS, _G_YREF, _G_TERM, _G_Q3R, _G_LO1, _G_HI1, _G_MUMIN,
 _G_MUMAX, _G_WR, _G_UP0, _G_UP1, _G_Q3W, _G_Q3H) = range(18)
NG = 18
NA = K.NX + NU   # the backward pass's state: the physics state and the previous action (for the rate cost)

MPC_DEFAULTS = {
    "horizon": 100,            # MPC steps of 10 ms
    "iterations": 1,           # iLQR iterations per control step
    "reset_iterations": 30,    # at the first step of an episode
    "pitch_weight": None,      # None: the env's reward weights and scales (EnvConfig defaults until bound)
    "bounce_weight": None,
    "torque_weight": None,
    "valve_weight": None,
    "pitch_scale": None,
    "bounce_scale": None,
    "terminal_weight": 50.0,   # x the stage weights of pitch and bounce (and their rates, at their frequencies)
    "q3_rate_weight": 10.0,    # terminal cost per (rad/s)² of the compensating joint's rate
    "action_rate_weight": 1.0,   # cost per squared change of a normalised action from one step to the next
    "q3_home_weight": 200.0,   # terminal cost per rad² of the compensating joint away from its start angle
}
_REWARD_KEYS = ("pitch_weight", "bounce_weight", "torque_weight", "valve_weight", "pitch_scale", "bounce_scale")


# ------------------------------------------------------------------------------------------------------
# compiled solver
# ------------------------------------------------------------------------------------------------------
@njit(cache=True)
def _state_cost(x, cfg, terminal):
    """Cost of a state after a step (the reward's pitch and bounce terms), and the terminal extra."""
    th = x[K.X_TH] / cfg[_G_PS]
    dy = (x[K.X_Y] - cfg[_G_YREF]) / cfg[_G_YS]
    c = cfg[_G_WP] * th * th + cfg[_G_WB] * dy * dy
    if terminal:
        thd = x[K.X_THD] / (_OMEGA_PITCH * cfg[_G_PS])
        yd = x[K.X_YD] / (_OMEGA_BOUNCE * cfg[_G_YS])
        c += cfg[_G_TERM] * (cfg[_G_WP] * (th * th + thd * thd) + cfg[_G_WB] * (dy * dy + yd * yd))
        c += cfg[_G_Q3R] * x[K.X_Q3D] * x[K.X_Q3D]
        dq = x[K.X_Q3] - cfg[_G_Q3H]
        c += cfg[_G_Q3W] * dq * dq
    return c


@njit(cache=True)
def _state_cost_derivs(x, cfg, terminal, gx, hxx):
    """Gradient and (diagonal) Hessian of :func:`_state_cost` in scaled states, added into gx, hxx."""
    wp = cfg[_G_WP] / (cfg[_G_PS] * cfg[_G_PS])
    wb = cfg[_G_WB] / (cfg[_G_YS] * cfg[_G_YS])
    dpit = wp
    dbou = wb
    if terminal:
        dpit += cfg[_G_TERM] * wp
        dbou += cfg[_G_TERM] * wb
        wthd = cfg[_G_TERM] * wp / (_OMEGA_PITCH * _OMEGA_PITCH)
        wyd = cfg[_G_TERM] * wb / (_OMEGA_BOUNCE * _OMEGA_BOUNCE)
        gx[K.X_THD] += 2 * wthd * x[K.X_THD] * _SX[K.X_THD]
        hxx[K.X_THD, K.X_THD] += 2 * wthd * _SX[K.X_THD] ** 2
        gx[K.X_YD] += 2 * wyd * x[K.X_YD] * _SX[K.X_YD]
        hxx[K.X_YD, K.X_YD] += 2 * wyd * _SX[K.X_YD] ** 2
        gx[K.X_Q3D] += 2 * cfg[_G_Q3R] * x[K.X_Q3D] * _SX[K.X_Q3D]
        hxx[K.X_Q3D, K.X_Q3D] += 2 * cfg[_G_Q3R] * _SX[K.X_Q3D] ** 2
        gx[K.X_Q3] += 2 * cfg[_G_Q3W] * (x[K.X_Q3] - cfg[_G_Q3H]) * _SX[K.X_Q3]
        hxx[K.X_Q3, K.X_Q3] += 2 * cfg[_G_Q3W] * _SX[K.X_Q3] ** 2
    gx[K.X_TH] += 2 * dpit * x[K.X_TH] * _SX[K.X_TH]
    hxx[K.X_TH, K.X_TH] += 2 * dpit * _SX[K.X_TH] ** 2
    gx[K.X_Y] += 2 * dbou * (x[K.X_Y] - cfg[_G_YREF]) * _SX[K.X_Y]
    hxx[K.X_Y, K.X_Y] += 2 * dbou * _SX[K.X_Y] ** 2


@njit(cache=True)
def _bounds(cfg, j):
    if j == 0:
        return -1.0, 1.0
    return cfg[_G_LO1], cfg[_G_HI1]


@njit(cache=True)
def _batch(n, plan):
    """Buffers of a step_batch call on n copies of one system: states, times, torques, valve commands,
    sensors, and the plan repeated n times."""
    plans = np.empty((n,) + plan.shape)
    for i in range(n):
        plans[i] = plan
    return np.empty((n, K.NX)), np.empty(n), np.empty(n), np.empty(n), np.empty((n, K.NS)), plans


@njit(cache=True)
def _linearize(x0, t0, plan, P, U, cfg, Xn, A, B):
    """Nominal rollout of U from x0 and its Jacobians (scaled states), one step_batch call per MPC step.

    Returns the nominal cost, or inf if any rollout turned non-finite."""
    H = U.shape[0]
    nx = K.NX
    nb = 1 + 2 * (nx + NU)
    Xb, Tb, tau, uv, Sb, plans = _batch(nb, plan)
    tmax = P[0, K.P_TAUMAX]
    Xn[0] = x0
    cost = 0.0
    for k in range(H):
        du = np.empty(NU)
        for i in range(nb):
            Xb[i] = Xn[k]
            Tb[i] = t0 + k * DT
            tau[i] = U[k, 0]
            uv[i] = U[k, 1]
        for j in range(nx):
            e = _FD_X * _SX[j]
            Xb[1 + 2 * j, j] += e
            Xb[2 + 2 * j, j] -= e
        for j in range(NU):
            lo, hi = _bounds(cfg, j)
            up = min(U[k, j] + _FD_U, hi)
            dn = max(U[k, j] - _FD_U, lo)
            du[j] = up - dn
            r = 1 + 2 * nx + 2 * j
            if j == 0:
                tau[r] = up
                tau[r + 1] = dn
            else:
                uv[r] = up
                uv[r + 1] = dn
        for i in range(nb):
            tau[i] *= tmax
        K.step_batch(Xb, Tb, tau, uv, plans, P, DT, 1, Sb)
        for i in range(nb):
            for j in range(nx):
                if not math.isfinite(Xb[i, j]):
                    return math.inf
        Xn[k + 1] = Xb[0]
        for j in range(nx):
            e = 2 * _FD_X * _SX[j]
            for i in range(nx):
                A[k, i, j] = (Xb[1 + 2 * j, i] - Xb[2 + 2 * j, i]) / e * _SX[j] / _SX[i]
        for j in range(NU):
            r = 1 + 2 * nx + 2 * j
            for i in range(nx):
                B[k, i, j] = (Xb[r, i] - Xb[r + 1, i]) / du[j] / _SX[i] if du[j] > 0 else 0.0
        cost += cfg[_G_WT] * U[k, 0] ** 2 + cfg[_G_WV] * U[k, 1] ** 2
        p0 = cfg[_G_UP0] if k == 0 else U[k - 1, 0]
        p1 = cfg[_G_UP1] if k == 0 else U[k - 1, 1]
        cost += cfg[_G_WR] * ((U[k, 0] - p0) ** 2 + (U[k, 1] - p1) ** 2)
        cost += _state_cost(Xn[k + 1], cfg, k == H - 1)
    return cost


@njit(cache=True)
def _box_qp(Quu, Qu, lo0, hi0, lo1, hi1, d, free):
    """min 0.5 d'Quu d + Qu'd subject to lo <= d <= hi (2-D box QP, Quu positive definite), exactly:
    the interior solution if feasible, else the best of the four edges (each a clipped 1-D minimum)."""
    lo = (lo0, lo1)
    hi = (hi0, hi1)
    best = math.inf
    det = Quu[0, 0] * Quu[1, 1] - Quu[0, 1] * Quu[1, 0]
    a0 = -(Quu[1, 1] * Qu[0] - Quu[0, 1] * Qu[1]) / det
    a1 = -(-Quu[1, 0] * Qu[0] + Quu[0, 0] * Qu[1]) / det
    if lo0 <= a0 <= hi0 and lo1 <= a1 <= hi1:
        d[0], d[1] = a0, a1
        free[0], free[1] = True, True
        return
    for i in range(2):          # the clamped coordinate
        j = 1 - i
        for side in range(2):
            b = lo[i] if side == 0 else hi[i]
            dj = -(Qu[j] + Quu[i, j] * b) / Quu[j, j]
            fj = lo[j] < dj < hi[j]
            dj = min(max(dj, lo[j]), hi[j])
            v = np.empty(2)
            v[i] = b
            v[j] = dj
            obj = 0.5 * (Quu[0, 0] * v[0] * v[0] + 2 * Quu[0, 1] * v[0] * v[1] + Quu[1, 1] * v[1] * v[1]) \
                + Qu[0] * v[0] + Qu[1] * v[1]
            if obj < best:
                best = obj
                d[0], d[1] = v[0], v[1]
                free[i] = False
                free[j] = fj


@njit(cache=True)
def _backward(Xn, U, A, B, cfg, mu, dvec, Kg):
    """Box-constrained iLQR backward pass; fills feed-forward dvec (H, 2) and gains Kg (H, 2, NA) on the
    state augmented by the previous action (for the action-rate cost). Returns (ok, dV1, dV2)."""
    H = U.shape[0]
    nx = K.NX
    na = NA
    wr = cfg[_G_WR]
    Vx = np.zeros(na)
    Vxx = np.zeros((na, na))
    Ak = np.zeros((na, na))
    Bk = np.zeros((na, NU))
    Bk[nx, 0] = 1.0
    Bk[nx + 1, 1] = 1.0
    _state_cost_derivs(Xn[H], cfg, True, Vx, Vxx)
    dv1 = 0.0
    dv2 = 0.0
    Quu = np.empty((2, 2))
    Qu = np.empty(2)
    d = np.empty(2)
    free = np.empty(2, dtype=np.bool_)
    for k in range(H - 1, -1, -1):
        Ak[:nx, :nx] = A[k]
        Bk[:nx, :] = B[k]
        Qx = Ak.T @ Vx
        VA = Vxx @ Ak
        VB = Vxx @ Bk
        Qxx = Ak.T @ VA
        Qux = Bk.T @ VA
        Quu0 = Bk.T @ VB
        Qu0 = Bk.T @ Vx
        Qu[0] = Qu0[0] + 2 * cfg[_G_WT] * U[k, 0]
        Qu[1] = Qu0[1] + 2 * cfg[_G_WV] * U[k, 1]
        Quu0[0, 0] += 2 * cfg[_G_WT]
        Quu0[1, 1] += 2 * cfg[_G_WV]
        # action-rate cost wr |u_k - u_(k-1)|², u_(k-1) being the augmented state's last two entries
        for j in range(NU):
            pj = cfg[_G_UP0 + j] if k == 0 else U[k - 1, j]
            Qu[j] += 2 * wr * (U[k, j] - pj)
            Qx[nx + j] -= 2 * wr * (U[k, j] - pj)
            Quu0[j, j] += 2 * wr
            Qux[j, nx + j] -= 2 * wr
            Qxx[nx + j, nx + j] += 2 * wr
        Quu[0, 0] = Quu0[0, 0] + mu
        Quu[1, 1] = Quu0[1, 1] + mu
        Quu[0, 1] = Quu0[0, 1]
        Quu[1, 0] = Quu0[1, 0]
        if Quu[0, 0] <= 0 or Quu[0, 0] * Quu[1, 1] - Quu[0, 1] * Quu[1, 0] <= 0:
            return False, 0.0, 0.0
        lo0, hi0 = _bounds(cfg, 0)
        lo1, hi1 = _bounds(cfg, 1)
        _box_qp(Quu, Qu, lo0 - U[k, 0], hi0 - U[k, 0], lo1 - U[k, 1], hi1 - U[k, 1], d, free)
        Kk = np.zeros((2, na))
        if free[0] and free[1]:
            inv = np.linalg.inv(Quu)
            Kk[:, :] = -inv @ Qux
        elif free[0]:
            Kk[0] = -Qux[0] / Quu[0, 0]
        elif free[1]:
            Kk[1] = -Qux[1] / Quu[1, 1]
        dvec[k, 0] = d[0]
        dvec[k, 1] = d[1]
        Kg[k] = Kk
        dv1 += d @ Qu
        dv2 += 0.5 * d @ (Quu0 @ d)
        Vx = Qx + Kk.T @ (Quu0 @ d) + Kk.T @ Qu + Qux.T @ d
        Vxx = Qxx + Kk.T @ (Quu0 @ Kk) + Kk.T @ Qux + Qux.T @ Kk
        Vxx = 0.5 * (Vxx + Vxx.T)
        if k > 0:
            _state_cost_derivs(Xn[k], cfg, False, Vx, Vxx)
    return True, dv1, dv2


@njit(cache=True)
def _line_search(x0, t0, plan, P, U, Xn, dvec, Kg, cfg, Unew):
    """Forward passes for every step size of _ALPHAS at once; returns (best cost, its index)."""
    H = U.shape[0]
    na = _ALPHAS.shape[0]
    nx = K.NX
    Xb, Tb, tau, uv, Sb, plans = _batch(na, plan)
    for i in range(na):
        Xb[i] = x0
    cost = np.zeros(na)
    tmax = P[0, K.P_TAUMAX]
    for k in range(H):
        for a in range(na):
            for j in range(NU):
                v = U[k, j] + _ALPHAS[a] * dvec[k, j]
                for i in range(nx):
                    v += Kg[k, j, i] * (Xb[a, i] - Xn[k, i]) / _SX[i]
                if k > 0:
                    for i in range(NU):
                        v += Kg[k, j, nx + i] * (Unew[a, k - 1, i] - U[k - 1, i])
                lo, hi = _bounds(cfg, j)
                Unew[a, k, j] = min(max(v, lo), hi)
            tau[a] = Unew[a, k, 0] * tmax
            uv[a] = Unew[a, k, 1]
            Tb[a] = t0 + k * DT
            cost[a] += cfg[_G_WT] * Unew[a, k, 0] ** 2 + cfg[_G_WV] * Unew[a, k, 1] ** 2
            for j in range(NU):
                pj = cfg[_G_UP0 + j] if k == 0 else Unew[a, k - 1, j]
                cost[a] += cfg[_G_WR] * (Unew[a, k, j] - pj) ** 2
        K.step_batch(Xb, Tb, tau, uv, plans, P, DT, 1, Sb)
        for a in range(na):
            ok = True
            for i in range(nx):
                if not math.isfinite(Xb[a, i]):
                    ok = False
            if ok:
                cost[a] += _state_cost(Xb[a], cfg, k == H - 1)
            else:
                cost[a] = math.inf
                Xb[a] = x0   # keep the batch finite; this candidate is out
    best = 0
    for a in range(1, na):
        if cost[a] < cost[best]:
            best = a
    return cost[best], best


@njit(cache=True)
def mpc_solve(x0, t0, plan, P, U, cfg, n_iter, mu):
    """``n_iter`` box-constrained iLQR iterations on the action sequence U (H, 2), in place.

    x0: start state (kernel layout) at time t0; plan: main-arm plan (2, K, 5) on the same clock; P: (1, NP)
    parameters. Returns (cost of U, regularisation mu for the next call)."""
    H = U.shape[0]
    nx = K.NX
    Xn = np.empty((H + 1, nx))
    A = np.empty((H, nx, nx))
    B = np.empty((H, nx, NU))
    dvec = np.empty((H, NU))
    Kg = np.empty((H, NU, NA))
    Unew = np.empty((_ALPHAS.shape[0], H, NU))
    mu_min, mu_max = cfg[_G_MUMIN], cfg[_G_MUMAX]
    cost = math.inf
    for it in range(n_iter):
        cost = _linearize(x0, t0, plan, P, U, cfg, Xn, A, B)
        if not math.isfinite(cost):
            return cost, mu_max
        ok = False
        for _ in range(8):
            ok, dv1, dv2 = _backward(Xn, U, A, B, cfg, mu, dvec, Kg)
            if ok:
                break
            mu = min(max(mu * 10.0, mu_min * 10.0), mu_max)
        if not ok:
            break
        new_cost, a = _line_search(x0, t0, plan, P, U, Xn, dvec, Kg, cfg, Unew)
        if new_cost < cost:
            U[:, :] = Unew[a]
            cost = new_cost
            mu = max(mu / 3.0, mu_min) if a == 0 else mu
        else:
            mu = min(max(mu * 10.0, mu_min * 10.0), mu_max)
    return cost, mu


# ------------------------------------------------------------------------------------------------------
# the plan from the observation's preview
# ------------------------------------------------------------------------------------------------------
@njit(cache=True)
def _fit_candidate(unit, pos, vel, t0, T, w, wv, coef):
    """Least-squares (c, D) of q = c + D f((t - t0)/T) per joint for one timing; returns the residual."""
    n = pos.shape[1]
    F = np.empty(n)
    for i in range(n):
        F[i] = K.plan_eval(unit, np.int64(0), (_PREVIEW_T[i] - t0) / T)[0]
    G = K.plan_eval(unit, np.int64(0), -t0 / T)[1] / T
    res = 0.0
    for j in range(2):
        s0 = s1 = s2 = r0 = r1 = 0.0
        for i in range(n):
            s0 += w[i]
            s1 += w[i] * F[i]
            s2 += w[i] * F[i] * F[i]
            r0 += w[i] * pos[j, i]
            r1 += w[i] * F[i] * pos[j, i]
        s2 += wv * wv * G * G
        r1 += wv * wv * G * vel[j]
        det = s0 * s2 - s1 * s1
        if det < 1e-14:
            return math.inf
        c = (s2 * r0 - s1 * r1) / det
        D = (s0 * r1 - s1 * r0) / det
        coef[j, 0] = c
        coef[j, 1] = D
        for i in range(n):
            e = c + D * F[i] - pos[j, i]
            res += w[i] * e * e
        e = D * G - vel[j]
        res += wv * wv * e * e
    return res


@njit(cache=True)
def fit_plan(pos, vel, out):
    """Fit one rest-to-rest move of both main joints to the preview (the env's plans are made of such
    moves, quintic or cycloidal, both joints on the same clock).

    pos: (2, 6) planned angles at 0, 0.1, ..., 0.5 s from now (the observation's joint angles and preview);
    vel: (2,) joint rates now. Writes the plan (2, 1, 5) on a clock with t = 0 now. If the preview shows no
    motion the joints hold; beyond the preview the fitted move runs to its end. Returns the residual.
    """
    moving = False
    for j in range(2):
        if abs(vel[j]) > 1e-6:
            moving = True
        for i in range(pos.shape[1]):
            if abs(pos[j, i] - pos[j, 0]) > 1e-6:
                moving = True
    for j in range(2):
        out[j, 0, 0] = math.inf
        out[j, 0, 1] = math.inf
        out[j, 0, 2] = pos[j, 0]
        out[j, 0, 3] = pos[j, 0]
        out[j, 0, 4] = 1.0
    if not moving:
        return 0.0
    w = np.ones(pos.shape[1])
    w[0] = 10.0
    wv = 0.1
    unit = np.zeros((2, 1, 5))
    coef = np.empty((2, 2))
    best = math.inf
    bT, bt0, bshape = 3.0, 0.0, 1.0
    nT, nt = 36, 48
    for shape in (0.0, 1.0):
        unit[0, 0, 0], unit[0, 0, 1], unit[0, 0, 2], unit[0, 0, 3], unit[0, 0, 4] = 0.0, 1.0, 0.0, 1.0, shape
        for a in range(nT):
            T = 0.4 * (8.0 / 0.4) ** (a / (nT - 1))
            for b in range(nt):
                t0 = -T + (T + 0.5) * b / (nt - 1)
                r = _fit_candidate(unit, pos, vel, t0, T, w, wv, coef) + 1e-9 * math.log(T / 3.0) ** 2
                if r < best:
                    best, bT, bt0, bshape = r, T, t0, shape
    # refine around the best cell
    unit[0, 0, 4] = bshape
    dT = bT * ((8.0 / 0.4) ** (1.0 / (nT - 1)) - 1.0)
    dt0 = (bT + 0.5) / (nt - 1)
    cT, ct0 = bT, bt0
    for a in range(-6, 7):
        T = cT + dT * a / 6.0
        if T <= 0.05:
            continue
        for b in range(-6, 7):
            t0 = ct0 + dt0 * b / 6.0
            r = _fit_candidate(unit, pos, vel, t0, T, w, wv, coef) + 1e-9 * math.log(T / 3.0) ** 2
            if r < best:
                best, bT, bt0 = r, T, t0
    _fit_candidate(unit, pos, vel, bt0, bT, w, wv, coef)
    for j in range(2):
        out[j, 0, 0] = bt0
        out[j, 0, 1] = bt0 + bT
        out[j, 0, 2] = coef[j, 0]
        out[j, 0, 3] = coef[j, 0] + coef[j, 1]
        out[j, 0, 4] = bshape
    return best


@njit(cache=True)
def _predict_one_step(x, plan, P, tau3, u, xs):
    """The model's state 10 ms after x (kernel layout, time 0 on the plan's clock) under held commands,
    for each parameter row of P (P: (n, NP)); xs: (n, NX) out."""
    n = P.shape[0]
    T = np.zeros(n)
    tt = np.full(n, tau3)
    uu = np.full(n, u)
    plans = np.empty((n,) + plan.shape)
    for i in range(n):
        plans[i] = plan
        xs[i] = x
    S = np.empty((n, K.NS))
    K.step_batch(xs, T, tt, uu, plans, P, DT, 4, S)


# ------------------------------------------------------------------------------------------------------
# controllers
# ------------------------------------------------------------------------------------------------------
def _check_config(cfg: dict) -> dict:
    out = dict(cfg)
    for k, v in cfg.items():
        if v is None and k in _REWARD_KEYS:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ValueError(f"MPC {k} must be a real number, got {v!r}")
        if not math.isfinite(float(v)):
            raise ValueError(f"MPC {k} must be finite, got {v!r}")
        if k in ("horizon", "iterations", "reset_iterations"):
            if float(v) != int(v):
                raise ValueError(f"MPC {k} must be an integer, got {v!r}")
            if k == "horizon" and v <= 0:
                raise ValueError(f"MPC horizon must be > 0 steps, got {v!r}")
            if v < 0:
                raise ValueError(f"MPC {k} must be >= 0, got {v!r}")
            out[k] = int(v)
        elif k.endswith("_scale"):
            if v <= 0:
                raise ValueError(f"MPC {k} must be > 0, got {v!r}")
            out[k] = float(v)
        else:
            if v < 0:
                raise ValueError(f"MPC {k} must be >= 0 (a weight), got {v!r}")
            out[k] = float(v)
    return out


class _MPCBase(Controller):
    """Configuration, the cost array and the solver call shared by both MPCs."""

    defaults = MPC_DEFAULTS
    needs_env = False

    def __init__(self, action_dim: int = 2, params: Params | None = None, **config) -> None:
        if action_dim not in (1, 2):
            raise ValueError(f"action_dim must be 1 (fixed mass) or 2, got {action_dim}")
        unknown = sorted(set(config) - set(self.defaults))
        if unknown:
            raise TypeError(f"{type(self).__name__} has no option(s) {unknown}; valid options: "
                            f"{sorted(self.defaults)}")
        self.action_dim = action_dim
        self.params = Params() if params is None else params
        self._p = self.params.to_array()
        self._given = _check_config(config)
        self.config = {**self.defaults, **self._given}
        self._reward = {k: getattr(EnvConfig(), k) for k in _REWARD_KEYS}
        self.gains = {}
        self.state_size = 26 + 2 * self.config["horizon"]
        self.last_solve_s = 0.0

    def bind(self, env) -> None:
        """Take the reward weights and scales (the cost) from the env's configuration, unless given."""
        cfg = env.unwrapped.config
        self._reward = {k: float(getattr(cfg, k)) for k in _REWARD_KEYS}
        self.action_dim = int(env.action_space.shape[0])
        self.params = self.params.replace(valve_mode=cfg.valve_mode)
        self._p = self.params.to_array()

    def cost_array(self, y_ref: float, u_prev=(0.0, 0.0), q3_home: float = 0.0) -> np.ndarray:
        c = self.config
        w = {k: (self._reward[k] if c[k] is None else c[k]) for k in _REWARD_KEYS}
        g = np.zeros(NG)
        g[_G_WP], g[_G_WB], g[_G_WT], g[_G_WV] = (w["pitch_weight"], w["bounce_weight"], w["torque_weight"],
                                                  w["valve_weight"])
        g[_G_PS], g[_G_YS] = w["pitch_scale"], w["bounce_scale"]
        g[_G_YREF] = y_ref
        g[_G_TERM] = c["terminal_weight"]
        g[_G_Q3R] = c["q3_rate_weight"]
        g[_G_LO1], g[_G_HI1] = (-1.0, 1.0) if self.action_dim == 2 else (0.0, 0.0)
        g[_G_MUMIN], g[_G_MUMAX] = 1e-6, 1e6
        g[_G_WR] = c["action_rate_weight"]
        g[_G_UP0], g[_G_UP1] = u_prev
        g[_G_Q3W], g[_G_Q3H] = c["q3_home_weight"], q3_home
        return g

    def _solve(self, x0, t0, plan, P, U, cfg, n_iter, mu):
        t = time.perf_counter()
        cost, mu = mpc_solve(x0, t0, plan, P, U, cfg, n_iter, mu)
        self.last_solve_s = time.perf_counter() - t
        return cost, mu

    @staticmethod
    def _initial_actions(H, hold):
        U = np.zeros((H, NU))
        U[:, 0] = np.clip(hold, -1.0, 1.0)
        return U


class MPCOracle(_MPCBase):
    """Upper bound: MPC that knows the true task and state of the env it is bound to.

    It reads the env's parameters (payload, springs), the whole main-arm plan and the exact physics state
    after every reset and step. No real controller knows these, so this is the benchmark's floor, not a
    fair baseline. The harness calls :meth:`bind` with the env before the first reset; ``predict`` on an
    unbound oracle raises RuntimeError.
    """

    name = "mpc-oracle"
    needs_env = True

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self._env = None
        self._U = None
        self._mu = 1e-6

    def bind(self, env) -> None:
        super().bind(env)
        self._env = env
        self._U = None

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        if self._env is None:
            raise RuntimeError("mpc-oracle reads the true task from its env: call bind(env) first (the "
                               "evaluation harness does this)")
        obs = np.asarray(observation)
        if obs.ndim != 1:
            raise ValueError("mpc-oracle controls the one env it is bound to: pass one observation")
        e = self._env.unwrapped
        eng = e._engine
        fresh = state is None or (episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]))
        H = self.config["horizon"]
        P = eng.P[0][None].copy()
        if fresh or self._U is None:
            self._U = self._initial_actions(H, eng.act[0, 0])
            self._mu = 1e-6
            n_iter = self.config["reset_iterations"]
        else:
            n_iter = self.config["iterations"]
        cfg = self.cost_array(float(eng.Y0[0]), eng.act[0], e.task.q3_start)
        x0 = eng.X[0].copy()
        _, self._mu = self._solve(x0, float(eng.T[0]), eng.plans[0].copy(), P, self._U, cfg, n_iter, self._mu)
        a = self._U[0].copy()
        self._U[:-1] = self._U[1:]
        act = np.asarray(a[:self.action_dim], dtype=np.float32)
        return act, np.zeros(1)


# layout of the sensor-only MPC's state row
_S_INIT = 0      # 0 until the first observation of an episode has been seen
_S_PAYLOAD = 1   # payload estimate [kg]
_S_DELTA = 2     # spring asymmetry estimate δ
_S_Y0 = 3        # the model's static bounce at the start [m]
_S_A0 = 4        # previous action (normalised torque, valve)
_S_A1 = 5
_S_MU = 6        # the solver's regularisation
_S_Q3H = 7       # the compensating joint's angle at the start (its home) [rad]
_S_PLAN = 8      # previous fitted plan: 2 joints x 4 numbers (t0, t1, q_from, q_to)
_S_SHAPE = 16    # its profile (0 cycloidal, 1 quintic)
_S_XPREV = 17    # previous model state (kernel layout), NX numbers
_S_YOFF = 25     # estimated offset of the model's absolute bounce [m]
_S_U = 26        # then the warm start, horizon x 2


class MPC(_MPCBase):
    """MPC from the observation only (a fair baseline): nominal parameters and estimates from the sensors.

    * payload: from the vertical arm force at the first step (at rest ``F_arm = -(arm masses + payload +
      fluid) g``), as ``model-based`` does;
    * springs: nominal total stiffness; their asymmetry (k1 = k (1 + δ), k2 = k (1 - δ)) is fitted so that
      the model's static equilibrium reproduces the start's measured pitch, then tracked, with an offset
      of the model's absolute bounce, from the one-step prediction errors of the pitch and bounce rates (a
      Gauss-Newton step through the kernel, low-passed by ``estimator_gain``, damped while the main arm
      moves);
    * bounce: the model's absolute bounce is the observation's deviation plus the model's static bounce
      and the estimated offset;
    * plan: one rest-to-rest move fitted to the preview (:func:`fit_plan`).

    ``state`` (one row per env) holds the estimates, the previous action and plan, and the warm start.
    Fed the same observations, it returns the same actions whatever env it is run beside.
    """

    name = "mpc"
    defaults = {**MPC_DEFAULTS, "estimator_gain": 0.1}

    def _model_params(self, payload: float, delta: float) -> np.ndarray:
        p = self._p.copy()
        p[K.P_MP] = payload
        p[K.P_K1] = self.params.spring_k1 * (1.0 + delta)
        p[K.P_K2] = self.params.spring_k2 * (1.0 - delta)
        return p

    def _init_row(self, r: Readings, i: int, s: np.ndarray) -> None:
        prm = self.params
        g = prm.gravity
        arm = prm.link1_mass + prm.link2_mass + prm.comp_mass + prm.tip_dry_mass
        payload = float(max(-r.arm_force[i] / g - arm - r.fluid_mass[i], 0.0))
        q1, q2, q3, mf, th0 = (float(v[i]) for v in (r.q1, r.q2, r.q3, r.fluid_mass, r.pitch))

        def eq(delta):
            p = prm.replace(payload_mass=payload, spring_k1=prm.spring_k1 * (1 + delta),
                            spring_k2=prm.spring_k2 * (1 - delta))
            return static_equilibrium(q1, q2, q3, mf, p)

        d0, d1 = 0.0, 0.05
        f0, f1 = eq(d0).theta - th0, eq(d1).theta - th0
        for _ in range(6):
            if abs(f1 - f0) < 1e-15:
                break
            d2 = float(np.clip(d1 - f1 * (d1 - d0) / (f1 - f0), -0.6, 0.6))
            d0, f0 = d1, f1
            d1, f1 = d2, eq(d2).theta - th0
            if abs(f1) < 1e-10:
                break
        e = eq(d1)
        s[:] = 0.0
        s[_S_INIT] = 1.0
        s[_S_PAYLOAD] = payload
        s[_S_DELTA] = d1
        s[_S_Y0] = e.y
        s[_S_A0] = e.tau3 / prm.tau_max
        s[_S_MU] = 1e-6
        s[_S_Q3H] = q3
        U = self._initial_actions(self.config["horizon"], s[_S_A0])
        s[_S_U:] = U.reshape(-1)

    def _state_vector(self, r: Readings, i: int, y0: float) -> np.ndarray:
        x = np.zeros(K.NX)
        x[K.X_Y] = y0 + r.bounce_dev[i]
        x[K.X_TH] = r.pitch[i]
        x[K.X_Q3] = r.q3[i]
        x[K.X_YD] = r.bounce_rate[i]
        x[K.X_THD] = r.pitch_rate[i]
        x[K.X_Q3D] = r.q3_rate[i]
        x[K.X_MF] = min(max(r.fluid_mass[i], 0.0), self._p[K.P_MFMAX])
        x[K.X_OPEN] = r.valve_opening[i]
        return x

    def _update_estimates(self, s, x_prev, plan_prev, x_now, moving):
        """Gauss-Newton step on the spring asymmetry δ and the bounce offset from the one-step prediction
        errors of the pitch and bounce rates (sensitivities by finite differences through the kernel),
        low-passed by ``estimator_gain`` and damped while the main arm moves (when the plan fit, not the
        springs, dominates the error)."""
        hd, hy = 0.01, 1e-5
        pay, d = s[_S_PAYLOAD], s[_S_DELTA]
        P3 = np.stack([self._model_params(pay, d), self._model_params(pay, d + hd), self._model_params(pay, d)])
        X3 = np.stack([x_prev, x_prev, x_prev])
        X3[2, K.X_Y] += hy
        xs = np.empty((3, K.NX))
        for i in range(3):
            _predict_one_step(X3[i], plan_prev, P3[i:i + 1], s[_S_A0] * self.params.tau_max, s[_S_A1], xs[i:i + 1])
        J = np.array([[(xs[1, K.X_THD] - xs[0, K.X_THD]) / hd, (xs[2, K.X_THD] - xs[0, K.X_THD]) / hy],
                      [(xs[1, K.X_YD] - xs[0, K.X_YD]) / hd, (xs[2, K.X_YD] - xs[0, K.X_YD]) / hy]])
        # rates in comparable units: pitch rate at the pitch scale, bounce rate at the bounce scale
        wgt = np.array([1.0 / 2e-3, 1.0 / 2e-5])
        e = np.array([x_now[K.X_THD] - xs[0, K.X_THD], x_now[K.X_YD] - xs[0, K.X_YD]]) * wgt
        Jw = J * wgt[:, None]
        if not (np.all(np.isfinite(Jw)) and np.all(np.isfinite(e))):
            return
        try:
            step = np.linalg.solve(Jw.T @ Jw + 1e-12 * np.eye(2), Jw.T @ e)
        except np.linalg.LinAlgError:
            return
        g = self.config["estimator_gain"] / (1.0 + (moving / 0.05) ** 2)
        s[_S_DELTA] = float(np.clip(d + g * step[0], -0.6, 0.6))
        s[_S_YOFF] = float(np.clip(s[_S_YOFF] + g * step[1], -2e-3, 2e-3))

    def _act(self, r: Readings, state: np.ndarray):
        n = r.n
        tau = np.zeros(n)
        valve = np.zeros(n)
        H = self.config["horizon"]
        pos = np.empty((2, 6))
        vel = np.empty(2)
        plan = np.empty((2, 1, 5))
        for i in range(n):
            s = state[i]
            first = s[_S_INIT] == 0.0
            if first:
                self._init_row(r, i, s)
            pos[0, 0], pos[1, 0] = r.q1[i], r.q2[i]
            pos[0, 1:], pos[1, 1:] = r.preview_q1[i], r.preview_q2[i]
            vel[0], vel[1] = r.q1_rate[i], r.q2_rate[i]
            fit_plan(pos, vel, plan)
            x0 = self._state_vector(r, i, s[_S_Y0] + s[_S_YOFF])
            if not first and self.config["estimator_gain"] > 0:
                prev = np.empty((2, 1, 5))
                prev[:, 0, :4] = s[_S_PLAN:_S_PLAN + 8].reshape(2, 4)
                prev[:, 0, 4] = s[_S_SHAPE]
                moving = float(np.max(np.abs(pos - pos[:, :1])) / 0.5 + np.max(np.abs(vel)))
                self._update_estimates(s, s[_S_XPREV:_S_XPREV + K.NX].copy(), prev, x0, moving)
                x0 = self._state_vector(r, i, s[_S_Y0] + s[_S_YOFF])
            P = self._model_params(s[_S_PAYLOAD], s[_S_DELTA])[None]
            U = s[_S_U:].reshape(H, NU)   # a view: solved in place
            cfg = self.cost_array(s[_S_Y0] + s[_S_YOFF], (s[_S_A0], s[_S_A1]), s[_S_Q3H])
            n_iter = self.config["reset_iterations"] if first else self.config["iterations"]
            _, s[_S_MU] = self._solve(x0, 0.0, plan, P, U, cfg, n_iter, s[_S_MU])
            a = U[0].copy()
            U[:-1] = U[1:]
            s[_S_A0], s[_S_A1] = a[0], (a[1] if self.action_dim == 2 else 0.0)
            s[_S_PLAN:_S_PLAN + 8] = plan[:, 0, :4].reshape(-1)
            s[_S_SHAPE] = plan[0, 0, 4]
            s[_S_XPREV:_S_XPREV + K.NX] = x0
            tau[i] = a[0] * self.params.tau_max
            valve[i] = a[1]
        return tau, valve, state


# ------------------------------------------------------------------------------------------------------
# speed, demo
# ------------------------------------------------------------------------------------------------------
def benchmark(steps: int = 300, env_id: str = "BalArm-v0", seed: int = 0, names=("mpc", "mpc-oracle")) -> dict:
    """Milliseconds per control step (the whole ``predict``: estimation, plan fit and one iLQR iteration;
    the reset's iterations and the first steps excluded) over ``steps`` steps of an episode, on one core."""
    import gymnasium as gym

    from . import make_controller
    out = {}
    for name in names:
        env = gym.make(env_id)
        pol = make_controller(name, env_id)
        pol.bind(env)
        obs, _ = env.reset(seed=seed)
        state, start = None, np.ones(1, bool)
        times = []
        warmup = 10   # the reset's iterations and the first loads of compiled functions
        for k in range(steps + warmup + 1):
            t = time.perf_counter()
            a, state = pol.predict(obs, state, start)
            if k > warmup:
                times.append(time.perf_counter() - t)
            start = np.zeros(1, bool)
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        env.close()
        t = np.array(times) * 1e3
        out[name] = {"mean_ms": float(t.mean()), "median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
                     "steps": len(t), "horizon": pol.config["horizon"]}
    return out


def demo_table(random_tasks: int = 3, policies=("mpc-oracle", "mpc", "pi-hydraulic")) -> str:
    """The MPCs beside pi-hydraulic on the paper's scenario and a few BalArmRandom-v0 tasks (seeds 0...)."""
    from balarm_env.evaluation import evaluate, format_table

    from . import make_controller
    res = []
    for env_id, n in (("BalArm-v0", 1), ("BalArmRandom-v0", random_tasks)):
        for name in policies:
            res.append(evaluate(make_controller(name, env_id), env_id, n, 0, policy_name=name))
    note = ("mpc-oracle knows the true task and state (an upper bound, not a fair baseline); mpc acts from "
            "the observation only.")
    return format_table(res) + "\n\n" + note


def main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m baselines.mpc", description="MPC baselines of BalArm.")
    ap.add_argument("--bench", action="store_true", help="print the time per control step")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--env", default="BalArm-v0")
    ap.add_argument("--demo", action="store_true", help="the MPCs on the paper's scenario and 3 random tasks")
    a = ap.parse_args(argv)
    if a.bench:
        import numba
        numba.set_num_threads(1)
        for name, r in benchmark(a.steps, a.env).items():
            print(f"{name} on {a.env}: {r['mean_ms']:.2f} ms per control step (median {r['median_ms']:.2f}, "
                  f"95th percentile {r['p95_ms']:.2f}; {r['steps']} steps, horizon {r['horizon']} x 10 ms, one core)")
    if a.demo or not a.bench:
        print(demo_table())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

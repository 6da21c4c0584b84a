"""The compiled solver of the MPCs: a box-constrained iLQR on the environment's own physics kernel.

* model: one RK4 step of :func:`balarm_env.physics.kernel.step_batch_disturbed` per MPC step of one control
  period (``physics.DEFAULT_DT``; the env splits it into ``EnvConfig.substep`` substeps, the solver's model
  takes it whole), horizon ``U.shape[0]`` steps, under one disturbance row ``D`` (the oracle's: the true
  road, bump and push pulse; the sensor-only MPC's: ``kernel.NO_DISTURBANCE``, an ideal plant);
* linearisation (:func:`_linearize`): central finite differences in scaled states, all 2·(8 + 2)
  perturbations and the nominal in one ``step_batch`` call per MPC step;
* backward pass (:func:`_backward`): the action box enforced exactly in each step by a 2-D box QP
  (:func:`_box_qp`; clamped directions get no feedback), Levenberg-Marquardt regularisation;
* forward pass (:func:`_line_search`): a parallel line search over a few step sizes (one ``step_batch``
  call per MPC step);
* :func:`mpc_solve`: ``n_iter`` iterations of the three on an action sequence, in place.

Everything the cost needs (weights, scales, references, the action box, the base's frequencies) arrives in
one float64 array laid out by the ``G_*`` indices below; :class:`~baselines.mpc.config.MPCConfig` builds it
(:meth:`~baselines.mpc.config.MPCConfig.cost_array`).
"""
from __future__ import annotations

import math

import numpy as np

from balarm_env._jit import njit
from balarm_env.physics import DEFAULT_DT
from balarm_env.physics import kernel as K

__all__ = ["mpc_solve", "NU", "NA", "NG", "DT"]

DT = DEFAULT_DT   # one MPC step: the env's control period (its one home is physics.DEFAULT_DT)
NU = 2

# scales of the state (kernel layout) for the finite differences and the backward pass
_SX = np.array([2e-5, 2e-3, 0.05, 1e-3, 2e-2, 1.0, 0.5, 0.5])
_FD_X = 1e-3   # finite-difference step, in scaled units
_FD_U = 1e-3   # finite-difference step of the normalised actions
_ALPHAS = np.array([1.0, 0.5, 0.25, 0.1, 0.03])

# cost/config array layout (cfg): stage weights, scales, bounce reference, terminal weights, the valve's
# box, the regularisation's range, the action-rate weight and the previous action, the compensating joint's
# home weight and angle, and the base's pitch and bounce frequencies [rad/s] (the terminal rate terms)
(G_WP, G_WB, G_WT, G_WV, G_PS, G_YS, G_YREF, G_TERM, G_Q3R, G_LO1, G_HI1, G_MUMIN,
 G_MUMAX, G_WR, G_UP0, G_UP1, G_Q3W, G_Q3H, G_WPIT, G_WBOU, G_NSUB) = range(21)
NG = 21   # (G_NSUB: the model's RK4 substeps per MPC step: 1 for the MPCs, the env's for ``limit``)
NA = K.NX + NU   # the backward pass's state: the physics state and the previous action (for the rate cost)


@njit(cache=True)
def _state_cost(x: np.ndarray, cfg: np.ndarray, terminal: bool, yg: float) -> float:
    """Cost of a state after a step (the reward's pitch and bounce terms), and the terminal extra; yg is the
    ground's height under the base at the state's time (the env measures bounce from it; 0 on a still ground)."""
    th = x[K.X_TH] / cfg[G_PS]
    dy = (x[K.X_Y] - cfg[G_YREF] - yg) / cfg[G_YS]
    c = cfg[G_WP] * th * th + cfg[G_WB] * dy * dy
    if terminal:
        thd = x[K.X_THD] / (cfg[G_WPIT] * cfg[G_PS])
        yd = x[K.X_YD] / (cfg[G_WBOU] * cfg[G_YS])
        c += cfg[G_TERM] * (cfg[G_WP] * (th * th + thd * thd) + cfg[G_WB] * (dy * dy + yd * yd))
        c += cfg[G_Q3R] * x[K.X_Q3D] * x[K.X_Q3D]
        dq = x[K.X_Q3] - cfg[G_Q3H]
        c += cfg[G_Q3W] * dq * dq
    return c


@njit(cache=True)
def _state_cost_derivs(x: np.ndarray, cfg: np.ndarray, terminal: bool, gx: np.ndarray, hxx: np.ndarray,
                       yg: float) -> None:
    """Gradient and (diagonal) Hessian of :func:`_state_cost` in scaled states, added into gx, hxx."""
    wp = cfg[G_WP] / (cfg[G_PS] * cfg[G_PS])
    wb = cfg[G_WB] / (cfg[G_YS] * cfg[G_YS])
    dpit = wp
    dbou = wb
    if terminal:
        dpit += cfg[G_TERM] * wp
        dbou += cfg[G_TERM] * wb
        wthd = cfg[G_TERM] * wp / (cfg[G_WPIT] * cfg[G_WPIT])
        wyd = cfg[G_TERM] * wb / (cfg[G_WBOU] * cfg[G_WBOU])
        gx[K.X_THD] += 2 * wthd * x[K.X_THD] * _SX[K.X_THD]
        hxx[K.X_THD, K.X_THD] += 2 * wthd * _SX[K.X_THD] ** 2
        gx[K.X_YD] += 2 * wyd * x[K.X_YD] * _SX[K.X_YD]
        hxx[K.X_YD, K.X_YD] += 2 * wyd * _SX[K.X_YD] ** 2
        gx[K.X_Q3D] += 2 * cfg[G_Q3R] * x[K.X_Q3D] * _SX[K.X_Q3D]
        hxx[K.X_Q3D, K.X_Q3D] += 2 * cfg[G_Q3R] * _SX[K.X_Q3D] ** 2
        gx[K.X_Q3] += 2 * cfg[G_Q3W] * (x[K.X_Q3] - cfg[G_Q3H]) * _SX[K.X_Q3]
        hxx[K.X_Q3, K.X_Q3] += 2 * cfg[G_Q3W] * _SX[K.X_Q3] ** 2
    gx[K.X_TH] += 2 * dpit * x[K.X_TH] * _SX[K.X_TH]
    hxx[K.X_TH, K.X_TH] += 2 * dpit * _SX[K.X_TH] ** 2
    gx[K.X_Y] += 2 * dbou * (x[K.X_Y] - cfg[G_YREF] - yg) * _SX[K.X_Y]
    hxx[K.X_Y, K.X_Y] += 2 * dbou * _SX[K.X_Y] ** 2


@njit(cache=True)
def _bounds(cfg: np.ndarray, j: int) -> tuple[float, float]:
    if j == 0:
        return -1.0, 1.0
    return cfg[G_LO1], cfg[G_HI1]


@njit(cache=True)
def _batch(n: int, plan: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Buffers of a step_batch call on n copies of one system: states, times, torques, valve commands,
    sensors, and the plan repeated n times."""
    plans = np.empty((n, *plan.shape))
    for i in range(n):
        plans[i] = plan
    return np.empty((n, K.NX)), np.empty(n), np.empty(n), np.empty(n), np.empty((n, K.NS)), plans


@njit(cache=True)
def _linearize(x0: np.ndarray, t0: float, plan: np.ndarray, P: np.ndarray, D: np.ndarray, YG: np.ndarray, U: np.ndarray,
               cfg: np.ndarray, Xn: np.ndarray, A: np.ndarray, B: np.ndarray) -> float:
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
        K.step_batch_disturbed(Xb, Tb, tau, uv, plans, P, D, DT, int(cfg[G_NSUB]), Sb)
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
        cost += cfg[G_WT] * U[k, 0] ** 2 + cfg[G_WV] * U[k, 1] ** 2
        p0 = cfg[G_UP0] if k == 0 else U[k - 1, 0]
        p1 = cfg[G_UP1] if k == 0 else U[k - 1, 1]
        cost += cfg[G_WR] * ((U[k, 0] - p0) ** 2 + (U[k, 1] - p1) ** 2)
        cost += _state_cost(Xn[k + 1], cfg, k == H - 1, YG[k + 1])
    return cost


@njit(cache=True)
def _box_qp(Quu: np.ndarray, Qu: np.ndarray, lo0: float, hi0: float, lo1: float, hi1: float, d: np.ndarray,
            free: np.ndarray) -> None:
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
def _backward(Xn: np.ndarray, YG: np.ndarray, U: np.ndarray, A: np.ndarray, B: np.ndarray, cfg: np.ndarray, mu: float,
              dvec: np.ndarray, Kg: np.ndarray) -> tuple[bool, float, float]:
    """Box-constrained iLQR backward pass; fills feed-forward dvec (H, 2) and gains Kg (H, 2, NA) on the
    state augmented by the previous action (for the action-rate cost). Returns (ok, dV1, dV2)."""
    H = U.shape[0]
    nx = K.NX
    na = NA
    wr = cfg[G_WR]
    Vx = np.zeros(na)
    Vxx = np.zeros((na, na))
    Ak = np.zeros((na, na))
    Bk = np.zeros((na, NU))
    Bk[nx, 0] = 1.0
    Bk[nx + 1, 1] = 1.0
    _state_cost_derivs(Xn[H], cfg, True, Vx, Vxx, YG[H])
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
        Qu[0] = Qu0[0] + 2 * cfg[G_WT] * U[k, 0]
        Qu[1] = Qu0[1] + 2 * cfg[G_WV] * U[k, 1]
        Quu0[0, 0] += 2 * cfg[G_WT]
        Quu0[1, 1] += 2 * cfg[G_WV]
        # action-rate cost wr |u_k - u_(k-1)|², u_(k-1) being the augmented state's last two entries
        for j in range(NU):
            pj = cfg[G_UP0 + j] if k == 0 else U[k - 1, j]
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
        dv1 += float(d @ Qu)              # (a scalar: float() for the type checker, which sees an array)
        dv2 += float(0.5 * d @ (Quu0 @ d))
        Vx = Qx + Kk.T @ (Quu0 @ d) + Kk.T @ Qu + Qux.T @ d
        Vxx = Qxx + Kk.T @ (Quu0 @ Kk) + Kk.T @ Qux + Qux.T @ Kk
        Vxx = 0.5 * (Vxx + Vxx.T)
        if k > 0:
            _state_cost_derivs(Xn[k], cfg, False, Vx, Vxx, YG[k])
    return True, dv1, dv2


@njit(cache=True)
def _line_search(x0: np.ndarray, t0: float, plan: np.ndarray, P: np.ndarray, D: np.ndarray, YG: np.ndarray,
                 U: np.ndarray, Xn: np.ndarray, dvec: np.ndarray, Kg: np.ndarray, cfg: np.ndarray,
                 Unew: np.ndarray) -> tuple[float, int]:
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
            cost[a] += cfg[G_WT] * Unew[a, k, 0] ** 2 + cfg[G_WV] * Unew[a, k, 1] ** 2
            for j in range(NU):
                pj = cfg[G_UP0 + j] if k == 0 else Unew[a, k - 1, j]
                cost[a] += cfg[G_WR] * (Unew[a, k, j] - pj) ** 2
        K.step_batch_disturbed(Xb, Tb, tau, uv, plans, P, D, DT, int(cfg[G_NSUB]), Sb)
        for a in range(na):
            ok = True
            for i in range(nx):
                if not math.isfinite(Xb[a, i]):
                    ok = False
            if ok:
                cost[a] += _state_cost(Xb[a], cfg, k == H - 1, YG[k + 1])
            else:
                cost[a] = math.inf
                Xb[a] = x0   # keep the batch finite; this candidate is out
    best = 0
    for a in range(1, na):
        if cost[a] < cost[best]:
            best = a
    return cost[best], best


@njit(cache=True)
def ground_track(D: np.ndarray, t0: float, P: np.ndarray, H: int) -> np.ndarray:
    """The ground under the base at the times t0 + k DT, k = 0..H (the cost measures bounce from it)."""
    YG = np.empty(H + 1)
    for k in range(H + 1):
        YG[k] = K.ground_under(D[0], t0 + k * DT, P[0])
    return YG


@njit(cache=True)
def mpc_solve(x0: np.ndarray, t0: float, plan: np.ndarray, P: np.ndarray, D: np.ndarray, U: np.ndarray,
              cfg: np.ndarray, n_iter: int, mu: float) -> tuple[float, float]:
    """``n_iter`` box-constrained iLQR iterations on the action sequence U (H, 2), in place.

    x0: start state (kernel layout) at time t0; plan: main-arm plan (2, K, 5) on the same clock; P: (1, NP)
    parameters; D: (1, >= kernel.D_TABLE) the disturbance row the rollouts see (layout kernel.D_*: the road,
    the bump, the push pulse; on the same clock; ``kernel.NO_DISTURBANCE`` for an ideal plant, and then the
    rollouts are :func:`~balarm_env.physics.kernel.step_batch`'s bit for bit). Returns (cost of U,
    regularisation mu for the next call)."""
    H = U.shape[0]
    nx = K.NX
    Xn = np.empty((H + 1, nx))
    A = np.empty((H, nx, nx))
    B = np.empty((H, nx, NU))
    dvec = np.empty((H, NU))
    Kg = np.empty((H, NU, NA))
    Unew = np.empty((_ALPHAS.shape[0], H, NU))
    mu_min, mu_max = cfg[G_MUMIN], cfg[G_MUMAX]
    YG = ground_track(D, t0, P, H)
    cost = math.inf
    for _ in range(n_iter):
        cost = _linearize(x0, t0, plan, P, D, YG, U, cfg, Xn, A, B)
        if not math.isfinite(cost):
            return cost, mu_max
        ok = False
        for _ in range(8):
            ok, _dv1, _dv2 = _backward(Xn, YG, U, A, B, cfg, mu, dvec, Kg)
            if ok:
                break
            mu = min(max(mu * 10.0, mu_min * 10.0), mu_max)
        if not ok:
            break
        new_cost, a = _line_search(x0, t0, plan, P, D, YG, U, Xn, dvec, Kg, cfg, Unew)
        if new_cost < cost:
            U[:, :] = Unew[a]
            cost = new_cost
            mu = max(mu / 3.0, mu_min) if a == 0 else mu
        else:
            mu = min(max(mu * 10.0, mu_min * 10.0), mu_max)
    return cost, mu

"""The main-arm plan from the observation's preview: one rest-to-rest move of both joints fitted to it.

The env's plans are made of rest-to-rest moves (quintic or cycloidal, both joints on one clock); the
observation shows the planned angles at the ``PREVIEW_TIMES`` ahead (0.1 ... 0.5 s). :func:`fit_plan`
searches the move's timing and profile whose least-squares fit to the preview (and the joint rates now) is
best, and writes it as a plan in the kernel's layout, on a clock with t = 0 now.
"""
from __future__ import annotations

import math

import numpy as np

from balarm_env._jit import njit
from balarm_env.envs.observation import PREVIEW_TIMES
from balarm_env.physics import kernel as K

__all__ = ["fit_plan", "PREVIEW_POINTS"]

# the times of the fitted points: now, then the observation's preview horizons [s]
PREVIEW_POINTS = np.array((0.0, *tuple(PREVIEW_TIMES)))
_PREVIEW_END = float(PREVIEW_TIMES[-1])   # how far the preview sees [s]


@njit(cache=True)
def _fit_candidate(unit: np.ndarray, pos: np.ndarray, vel: np.ndarray, t0: float, T: float, w: np.ndarray, wv: float,
                   coef: np.ndarray) -> float:
    """Least-squares (c, D) of q = c + D f((t - t0)/T) per joint for one timing; returns the residual."""
    n = pos.shape[1]
    F = np.empty(n)
    for i in range(n):
        F[i] = K.plan_eval(unit, np.int64(0), (PREVIEW_POINTS[i] - t0) / T)[0]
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
def _moving(pos: np.ndarray, vel: np.ndarray) -> bool:
    """Whether the preview or the joint rates show any motion."""
    for j in range(2):
        if abs(vel[j]) > 1e-6:
            return True
        for i in range(pos.shape[1]):
            if abs(pos[j, i] - pos[j, 0]) > 1e-6:
                return True
    return False


@njit(cache=True)
def fit_plan(pos: np.ndarray, vel: np.ndarray, out: np.ndarray) -> float:
    """Fit one rest-to-rest move of both main joints to the preview (the env's plans are made of such
    moves, quintic or cycloidal, both joints on the same clock).

    pos: (2, 6) planned angles at 0, 0.1, ..., 0.5 s from now (the observation's joint angles and preview);
    vel: (2,) joint rates now. Writes the plan (2, 1, 5) on a clock with t = 0 now. If the preview shows no
    motion the joints hold; beyond the preview the fitted move runs to its end. Returns the residual.
    """
    moving = _moving(pos, vel)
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
                t0 = -T + (T + _PREVIEW_END) * b / (nt - 1)
                r = _fit_candidate(unit, pos, vel, t0, T, w, wv, coef) + 1e-9 * math.log(T / 3.0) ** 2
                if r < best:
                    best, bT, bt0, bshape = r, T, t0, shape
    # refine around the best cell
    unit[0, 0, 4] = bshape
    dT = bT * ((8.0 / 0.4) ** (1.0 / (nT - 1)) - 1.0)
    dt0 = (bT + _PREVIEW_END) / (nt - 1)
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

"""The compiled code of the real conditions, applied to an engine row (layout :mod:`.rows`): the episode's
random draws (a counter-based generator keyed by its seed), the sensor bias drawn at a reset, the
action-delay queue and the observed commands, and the pushes' arrivals. The ground itself, the torque lag
and the push's torque act inside the physics kernel (:func:`~balarm_env.physics.kernel.step_system`)."""
from __future__ import annotations

import math

import numpy as np

from .._jit import njit
from ..physics import kernel as K
from .conditions import N_SENSORS
from .config import MAX_ACTION_DELAY
from .observation import ALL_SCALES, MAX_COMMANDS
from .rows import (
    NSTREAMS,
    R_ACT,
    R_BIAS,
    R_BSIG,
    R_CMDS,
    R_CTR,
    R_QHEAD,
    R_QUEUE,
    R_RANDOM,
    R_SEED,
    R_SIG,
    R_STREAMS,
    R_T,
    R_TAUA,
    S_BIAS,
    S_NOISE,
    S_PUSH,
)

Array = K.Array

# compiled helpers called only from compiled code: no Python wrapper to build (a faster cold compile)
_internal = njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)


# splitmix64 (Steele, Lea & Flood 2014), counter-based: draw c of a row is the mix of key + c * golden
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


@_internal
def _mix(z: np.uint64) -> np.uint64:
    """splitmix64's output mix of z (its state plus a multiple of the golden gamma)."""
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


@_internal
def _uniform(row: Array, stream: int) -> float:
    """The next uniform draw in (0, 1] of one of the row's random streams (S_*): splitmix64 of its key
    (R_SEED + k) and counter (R_CTR + k), k the stream's index, or 0 for every stream when the row's streams
    are shared (R_STREAMS 0: the v0 ids' draws)."""
    k = stream if row[R_STREAMS] != 0.0 else 0
    c = row[R_CTR + k] + 1.0
    row[R_CTR + k] = c
    z = _mix(np.uint64(row[R_SEED + k]) + np.uint64(c) * _GOLDEN)
    return (float(z >> np.uint64(11)) + 1.0) * 1.1102230246251565e-16   # (top 53 bits + 1) / 2**53


@_internal
def _normal_pair(row: Array, stream: int) -> tuple[float, float]:
    """Two independent standard normal draws from one of the row's streams (Box-Muller: two uniforms)."""
    r = math.sqrt(-2.0 * math.log(_uniform(row, stream)))
    a = 2.0 * math.pi * _uniform(row, stream)
    return r * math.cos(a), r * math.sin(a)


@_internal
def _normal(row: Array, stream: int) -> float:
    """A standard normal draw from one of the row's streams (one of a Box-Muller pair)."""
    return _normal_pair(row, stream)[0]


@njit(cache=True)
def stream_keys(seed: int) -> np.ndarray:
    """The keys (< 2**53) of an episode's NSTREAMS random streams from its seed: splitmix64 of seed + (k + 1)
    times the golden gamma, top 53 bits; distinct streams, each a splitmix64 sequence of its own."""
    keys = np.empty(NSTREAMS)
    for k in range(NSTREAMS):
        keys[k] = float(_mix(np.uint64(seed) + np.uint64(k + 1) * _GOLDEN) >> np.uint64(11))
    return keys


@_internal
def _start_conditions(row: Array, tau: float, delay: int, n_cmd: int) -> None:
    """At a reset: the delay queue and the observed commands full of the holding action (valve 0), the lag's
    torque at the holding torque tau, the episode's sensor bias drawn (its seed's first draws). Each block is
    written through its own view: under NUMBA_BOUNDSCHECK a write past its slots is an IndexError."""
    queue = row[R_QUEUE:R_QUEUE + 2 * MAX_ACTION_DELAY]
    for j in range(delay):
        queue[2 * j] = row[R_ACT]
        queue[2 * j + 1] = 0.0
    cmds = row[R_CMDS:R_CMDS + 2 * MAX_COMMANDS]
    for j in range(n_cmd):
        cmds[2 * j] = row[R_ACT]
        cmds[2 * j + 1] = 0.0
    row[R_QHEAD] = 0.0
    row[R_TAUA] = tau
    for k in range(NSTREAMS):
        row[R_CTR + k] = 0.0
    if row[R_RANDOM] != 0.0:
        bias = row[R_BIAS:R_BIAS + N_SENSORS]
        for j in range(N_SENSORS):
            bias[j] = row[R_BSIG + j] * _normal(row, S_BIAS) if row[R_BSIG + j] > 0.0 else 0.0


@_internal
def _push_arrival(row: Array, d: Array, dt: float) -> None:
    """Pushes: while no pulse acts, a new one starts at this step with probability rate * dt, its peak
    normal with the push level's standard deviation (draws from the row's generator)."""
    t = row[R_T]
    if t < d[K.D_PUSH_T0] + d[K.D_PUSH_W]:
        return
    d[K.D_PUSH_A] = 0.0
    if _uniform(row, S_PUSH) <= d[K.D_PUSH_RATE] * dt:
        d[K.D_PUSH_T0] = t
        d[K.D_PUSH_A] = d[K.D_PUSH_SIG] * _normal(row, S_PUSH)


@_internal
def _sent(row: Array, a0: float, a1: float, n_cmd: int) -> None:
    """The command (a0, a1) becomes the newest of the row's n_cmd observed commands (none: nothing)."""
    if n_cmd == 0:
        return
    cmds = row[R_CMDS:R_CMDS + 2 * MAX_COMMANDS]   # (its own view: see _start_conditions)
    for j in range(n_cmd - 1, 0, -1):
        cmds[2 * j] = cmds[2 * j - 2]
        cmds[2 * j + 1] = cmds[2 * j - 1]
    cmds[0] = a0
    cmds[1] = a1


@_internal
def _delayed(row: Array, a0: float, a1: float, delay: int) -> tuple[float, float]:
    """The command (a0, a1) joins the row's queue of delay commands; returns the oldest, which it replaces."""
    h = int(row[R_QHEAD])
    queue = row[R_QUEUE:R_QUEUE + 2 * MAX_ACTION_DELAY]   # (its own view: see _start_conditions)
    c0 = queue[2 * h]
    c1 = queue[2 * h + 1]
    queue[2 * h] = a0
    queue[2 * h + 1] = a1
    row[R_QHEAD] = float((h + 1) % delay)
    return c0, c1


@_internal
def _add_sensor_noise(row: Array, o: Array) -> None:
    """The sensor entries o[0 .. N_SENSORS - 1] of a row's observation in scaled units, with the episode's
    bias and, where its level is set, white Gaussian noise (each Box-Muller pair serves two noisy entries)."""
    spare = 0.0
    have = False
    for j in range(N_SENSORS):
        v = o[j] / ALL_SCALES[j]
        v += row[R_BIAS + j]
        if row[R_SIG + j] > 0.0:
            if have:
                z = spare
                have = False
            else:
                z, spare = _normal_pair(row, S_NOISE)
                have = True
            v += row[R_SIG + j] * z
        o[j] = v

"""The road sensor (``observe_ground=True``): the observation's ground entries, written by the compiled step.

What it reads is :data:`~balarm_env.envs.observation.GROUND_FIELDS`: the ground's slope and rates under the
two supports now, and its height ahead under each at the plan's preview horizons, all from the kernel's
ground (:func:`~balarm_env.physics.kernel.ground_at`), exact, plus white Gaussian noise of the episode's
``road_sensor_noise`` (its own random stream, S_ROAD) on each entry, in units of its scale, before the clipping."""
from __future__ import annotations

from .._jit import njit
from ..physics import kernel as K
from .condition_step import _normal_pair
from .config import _C_PREV
from .observation import ALL_SCALES, NGROUND, NPREVIEW, O_GROUND_FIELD
from .rows import R_RSIG, S_ROAD

Array = K.Array


@njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)
def observe_ground(o: Array, t: float, p: Array, C: Array, lo: Array, hi: Array, d: Array, row: Array) -> None:
    """The ground's entries (observation.GROUND_FIELDS) into o[0:NGROUND], scaled, with the row's road-sensor
    noise (row[R_RSIG], none at 0), and clipped; the preview horizons are the plan's (C[_C_PREV:])."""
    g1, g1d, g2, g2d, _ = K.ground_at(d, t, p)
    o[0] = (g1 - g2) / (p[K.P_H1] + p[K.P_H2])
    o[1] = g1d
    o[2] = g2d
    for k in range(NPREVIEW):
        f1, _, f2, _, _ = K.ground_at(d, t + C[_C_PREV + k], p)
        o[3 + k] = f1 - g1
        o[3 + NPREVIEW + k] = f2 - g2
    sig = row[R_RSIG]
    z1 = 0.0
    for j in range(NGROUND):
        m = O_GROUND_FIELD + j
        v = o[j] / ALL_SCALES[m]
        if sig > 0.0:   # (each Box-Muller pair serves two entries)
            if j % 2 == 0:
                z0, z1 = _normal_pair(row, S_ROAD)
                v += sig * z0
            else:
                v += sig * z1
        o[j] = min(max(v, lo[m]), hi[m])

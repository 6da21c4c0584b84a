"""The road sensor (``observe_ground=True``): the observation's ground entries, written by the compiled step.

What it reads is :data:`~balarm_env.envs.observation.GROUND_FIELDS`: the ground's slope and rates under the
two supports now, and its height ahead under each at the plan's preview horizons, all from the kernel's
ground (:func:`~balarm_env.physics.kernel.ground_at`), exact."""
from __future__ import annotations

from .._jit import njit
from ..physics import kernel as K
from .config import _C_PREV
from .observation import ALL_SCALES, NGROUND, NPREVIEW, O_GROUND_FIELD

Array = K.Array


@njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)
def observe_ground(o: Array, t: float, p: Array, C: Array, lo: Array, hi: Array, d: Array) -> None:
    """The ground's entries (observation.GROUND_FIELDS) into o[0:NGROUND], scaled and clipped; the preview
    horizons are the plan's (C[_C_PREV:])."""
    g1, g1d, g2, g2d, _ = K.ground_at(d, t, p)
    o[0] = (g1 - g2) / (p[K.P_H1] + p[K.P_H2])
    o[1] = g1d
    o[2] = g2d
    for k in range(NPREVIEW):
        f1, _, f2, _, _ = K.ground_at(d, t + C[_C_PREV + k], p)
        o[3 + k] = f1 - g1
        o[3 + NPREVIEW + k] = f2 - g2
    for j in range(NGROUND):
        m = O_GROUND_FIELD + j
        o[j] = min(max(o[j] / ALL_SCALES[m], lo[m]), hi[m])

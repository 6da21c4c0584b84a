"""Real conditions: one episode's levels (:class:`Levels`), the moving ground (ISO 8608 road profiles, the
bump), the pushes, and the per-episode random levels of ``BalArmRough-v0`` (:class:`RoughLevels`).

The env keywords (``sensor_noise`` ... ``road_sensor_noise``, validated by :class:`~.config.EnvConfig`) give
fixed levels; ``BalArmRough-v0`` draws them per episode. Either way a reset turns the episode's :class:`Levels`
and its seed into the row's condition slots and its disturbance row (layout ``kernel.D_*``), which the
compiled step reads. Each condition's keyword, range, checks, docs and draw numbers are one entry of the
table :data:`~.condition_specs.CONDITION_SPECS`.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ..physics import kernel as K
from .condition_specs import _ROUGH_SENSORS as _ROUGH_SENSORS
from .condition_specs import BUMP_LENGTH_MIN as BUMP_LENGTH_MIN
from .condition_specs import CONDITION_KEYWORDS as CONDITION_KEYWORDS
from .condition_specs import CONDITION_RANGES as CONDITION_RANGES
from .condition_specs import CONDITION_SPECS, ROUGH_NUMBERS, ROUGH_V1, _in_range, _number
from .condition_specs import MAX_ACTION_DELAY as MAX_ACTION_DELAY
from .condition_specs import N_SENSORS as N_SENSORS
from .condition_specs import ROAD_CLASSES as ROAD_CLASSES
from .condition_specs import ROUGH_ROAD_SENSOR_NOISE as ROUGH_ROAD_SENSOR_NOISE
from .condition_specs import ROUGH_SENSOR_NOISE as ROUGH_SENSOR_NOISE
from .condition_specs import SENSOR_NAMES as SENSOR_NAMES
from .condition_specs import Range as Range
from .condition_specs import _nonneg as _nonneg
from .condition_specs import check_delay as check_delay

__all__ = ["Levels", "RoughLevels", "ROAD_CLASSES", "road_profile", "road_psd", "disturbance_row",
           "PUSH_RATE", "PUSH_WIDTH", "ROUGH_SENSOR_NOISE", "ROUGH_ROAD_SENSOR_NOISE", "CONDITION_RANGES", "Range",
           "BUMP_LENGTH_MIN", "CONDITION_KEYWORDS", "rough_table",
           "MAX_ACTION_DELAY"]

# ---- ISO 8608 road profiles ----
# displacement PSD G_d(n) = G_d(n0) (n / n0)^-2, n0 = 0.1 cycles/m; the classes' geometric means G_d(n0) [m^3]:
# ROAD_CLASSES (condition_specs: road_class's values)
ROAD_N0 = 0.1                  # [cycles/m]
ROAD_BAND = (0.011, 2.83)      # the standard's spatial band [cycles/m]
ROAD_SAMPLES = 4096            # road table samples ...
ROAD_SPACING = 0.05            # ... this far apart [m]: the road repeats after 204.8 m (20 samples a metre,
                               # 7 per shortest wavelength: cubic Hermite between them is within 0.2 %)
ROAD_FADE_TIME = 1.0           # the road fades in over this much travel time [s] from the start's position
BUMP_TIMES = (1.0, 8.0)        # the bump's front reaches the front support at a time uniform in this range [s]
# ---- pushes: half-sine torque pulses on the base, starting at control steps as a Poisson process ----
PUSH_RATE = 0.5                # pulses per second (while none is acting)
PUSH_WIDTH = 0.1               # [s]: a contact or a gust of a tenth of a second


def road_psd(road_class: str, n: np.ndarray) -> np.ndarray:
    """ISO 8608's displacement PSD G_d(n) [m^3] of a class at spatial frequencies n [cycles/m]."""
    return ROAD_CLASSES[road_class] * (np.asarray(n, dtype=np.float64) / ROAD_N0) ** -2


def road_profile(road_class: str, rng: np.random.Generator, samples: int = ROAD_SAMPLES,
                 spacing: float = ROAD_SPACING) -> tuple[np.ndarray, np.ndarray]:
    """A periodic road profile of an ISO 8608 class: (heights [m], slopes dR/ds) at s_j = j * spacing.

    The profile is the sum of the harmonics n_k = k / L (L = samples * spacing) inside the standard's band,
    each of amplitude sqrt(2 G_d(n_k) / L) (so its one-sided PSD is G_d at every harmonic) and a phase
    uniform in [0, 2 pi), evaluated by an inverse FFT; the slopes are the harmonics' exact derivatives."""
    inside, scale, rate = _road_harmonics(road_class, samples, spacing)
    phase = rng.uniform(0.0, 2.0 * math.pi, len(scale))   # (one phase per harmonic, in band or not: the stream)
    spec = np.zeros(len(scale), dtype=complex)   # irfft's scaling: x_j = sum_k amp_k cos(2 pi k j / N + phi_k)
    spec[inside] = scale[inside] * np.exp(1j * phase[inside])   # (zero outside the band: no exp to take there)
    heights = np.fft.irfft(spec, samples)
    slopes = np.fft.irfft(spec * rate, samples)
    return heights, slopes


@functools.lru_cache(maxsize=16)
def _road_harmonics(road_class: str, samples: int, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What :func:`road_profile` needs of a class but its phases, computed once: the harmonics n_k = k / L inside
    the band (a mask), 0.5 N amp_k (irfft's scaling of each amplitude) and 2 pi i n_k (the derivative's factor).
    Read-only arrays: a profile is a function of its phases alone, and a reset (a new road) costs no more."""
    length = samples * spacing
    k = np.arange(samples // 2 + 1)
    n = k / length
    inside = (n >= ROAD_BAND[0]) & (n <= ROAD_BAND[1])
    amp = np.zeros(len(k))
    amp[inside] = np.sqrt(2.0 * road_psd(road_class, n[inside]) / length)
    out = (inside, 0.5 * samples * amp, 2j * math.pi * n)
    for a in out:
        a.setflags(write=False)
    return out


_DRAWS = tuple((s.name, s.draws) for s in CONDITION_SPECS if s.draws is not None)   # (Levels.random's)


@dataclass(frozen=True)
class Levels:
    """One episode's real conditions (all off by default): what the env keywords of the same names say,
    or what ``BalArmRough-v0`` drew. ``sensor_noise`` and ``sensor_bias`` are per sensor entry (0..13),
    standard deviations in units of each entry's scale."""

    # (one field per entry of condition_specs.CONDITION_SPECS, in its order, with its levels_annotation and
    # levels_off: tests/test_condition_specs.py checks them)
    sensor_noise: tuple[float, ...] = (0.0,) * N_SENSORS
    sensor_bias: tuple[float, ...] = (0.0,) * N_SENSORS
    action_delay: int = 0
    torque_lag: float = 0.0
    road_class: str | None = None
    speed: float = 0.0
    bump_height: float = 0.0
    bump_length: float = 0.0
    push_torque: float = 0.0
    ground_offset_front: float = 0.0
    ground_offset_rear: float = 0.0
    road_sensor_noise: float = 0.0

    def __post_init__(self) -> None:
        """Every level inside its range (CONDITION_RANGES): what the compiled step's slots are sized for."""
        for spec in CONDITION_SPECS:
            spec.check_level(getattr(self, spec.name))

    @property
    def moving(self) -> bool:
        """True if the ground moves (a road or a bump)."""
        return self.road_class is not None or self.bump_height != 0.0

    @property
    def random(self) -> bool:
        """True if the episode draws from its seed (noise, bias, road, bump, pushes or the road sensor's noise:
        each condition whose spec ``draws`` at its level)."""
        return any(draws(getattr(self, name)) for name, draws in _DRAWS)


def disturbance_row(levels: Levels, seed: int, width: int) -> np.ndarray:
    """The disturbance row (layout ``kernel.D_*``, ``width`` entries) of an episode: its road table and bump
    drawn from ``seed``, its push level; zeros for an ideal plant."""
    d = np.zeros(width)
    d[K.D_PUSH_T0] = -1e9   # no pulse yet
    d[K.D_PUSH_W] = PUSH_WIDTH
    d[K.D_PUSH_SIG] = levels.push_torque
    d[K.D_PUSH_RATE] = PUSH_RATE if levels.push_torque > 0 else 0.0
    d[K.D_OFF1], d[K.D_OFF2] = levels.ground_offset_front, levels.ground_offset_rear
    if not levels.moving:
        return d
    rng = np.random.default_rng(seed)
    v = levels.speed
    d[K.D_SPEED] = v
    if levels.road_class is not None:
        if width < K.D_TABLE + 2 * ROAD_SAMPLES:
            raise ValueError("this engine was built without room for a road table (with_road=False)")
        heights, slopes = road_profile(levels.road_class, rng)
        d[K.D_ROAD] = 1.0
        d[K.D_FADE] = v * ROAD_FADE_TIME
        d[K.D_DS] = ROAD_SPACING
        d[K.D_NT] = ROAD_SAMPLES
        d[K.D_TABLE:K.D_TABLE + 2 * ROAD_SAMPLES:2] = heights   # (interleaved: kernel.D_TABLE's layout)
        d[K.D_TABLE + 1:K.D_TABLE + 2 * ROAD_SAMPLES:2] = slopes
    if levels.bump_height != 0.0:
        d[K.D_BUMP_S] = v * rng.uniform(*BUMP_TIMES)
        d[K.D_BUMP_H] = levels.bump_height
        d[K.D_BUMP_L] = levels.bump_length
    return d


# ---- BalArmRough-v0: the top levels a real machine has (the table's RoughDraw), and the per-episode draw ----
@dataclass(frozen=True)
class RoughLevels:
    """The distribution of ``BalArmRough-v0``'s per-episode levels: each drawn independently at a reset.

    ``scale`` multiplies every top level (the delay's top is rounded to whole steps); 0 is
    ``BalArmRandom-v0``'s ideal plant. The other fields are the numbers of the conditions' table
    (:data:`~.condition_specs.ROUGH_NUMBERS`, in its order, with their sources there)."""

    scale: float = 1.0
    noise_top: tuple[float, ...] = ROUGH_NUMBERS["noise_top"]   # sensor noise: U(0, 1) x this, per episode
    bias_top: tuple[float, ...] = ROUGH_NUMBERS["bias_top"]     # sensor bias: U(0, 1) x this, per episode
    delay_top: int = ROUGH_NUMBERS["delay_top"]                 # U{0..delay_top} control steps
    lag_range: tuple[float, float] = ROUGH_NUMBERS["lag_range"]   # U [s]
    road_class: str = ROUGH_NUMBERS["road_class"]               # an ISO 8608 class ...
    road_probability: float = ROUGH_NUMBERS["road_probability"]   # ... in this fraction of the episodes, ...
    speed_range: tuple[float, float] = ROUGH_NUMBERS["speed_range"]   # ... travelling at U [m/s]
    bump_probability: float = ROUGH_NUMBERS["bump_probability"]   # a bump in this fraction of the moving ones: ...
    bump_height_top: float = ROUGH_NUMBERS["bump_height_top"]   # ... U(0, this) high [m], ...
    bump_length_range: tuple[float, float] = ROUGH_NUMBERS["bump_length_range"]   # ... U [m] long
    push_top: float = ROUGH_NUMBERS["push_top"]                 # push standard deviation U(0, this) [N m]
    # the road sensor's noise U(0, 1) x this, per episode; 0 draws nothing (BalArmRough-v0, whose draws stay its
    # own; BalArmRough-v1 draws it, last: ROUGH_V1)
    road_sensor_top: float = ROUGH_NUMBERS["road_sensor_top"]

    def __post_init__(self) -> None:
        for field, name in (("speed_range", "speed"), ("bump_length_range", "bump_length")):
            for x in getattr(self, field):
                _in_range(f"RoughLevels.{field}", x, name)
        if self.bump_length_range[0] < BUMP_LENGTH_MIN:
            raise ValueError(f"RoughLevels.bump_length_range must start at {BUMP_LENGTH_MIN:g} [m] or more (a "
                             f"cable's width), got {self.bump_length_range!r}")
        v = self.scale
        s = _number("condition_scale", v)
        top = self.max_scale
        # (the second test is exact where the first rounds: no top times s may pass its range's end)
        over = [k for k, x in self._tops(s).items() if x > CONDITION_RANGES[k].high]
        if not 0.0 <= s <= top or over:
            why = "a factor on every top level"
            if s > 0.0:
                k = self._binding() if s > top else over[0]
                why += f": beyond {top:g} BalArmRough-v0 would draw {k} beyond its range, {CONDITION_RANGES[k].text()}"
            raise ValueError(f"condition_scale must lie in [0, {top:g}] ({why}), got {v!r}")
        object.__setattr__(self, "scale", s)

    def _tops(self, s: float) -> dict[str, float]:
        """The largest level each scaled condition draws at scale ``s`` (the others do not scale)."""
        return {c.name: c.rough.top(self, s) for c in CONDITION_SPECS if c.rough is not None and c.rough.top}

    def _limits(self) -> dict[str, float]:
        """Per scaled condition: the largest scale that keeps its draws inside its range (the delay's: its
        range over delay_top, so that the rounded top is whole steps inside it)."""
        return {k: CONDITION_RANGES[k].high / x for k, x in self._tops(1.0).items() if x > 0}

    def _binding(self) -> str:
        limits = self._limits()
        return min(limits, key=limits.__getitem__) if limits else "action_delay"

    @property
    def max_scale(self) -> float:
        """The largest ``scale`` accepted: every draw stays inside its range (:data:`CONDITION_RANGES`).
        With the default tops, 5: the delay's top is then the queue's 10 slots."""
        return min(self._limits().values(), default=math.inf)

    def draw(self, rng: np.random.Generator) -> Levels:
        """One episode's levels; every draw from ``rng`` (the env's generator, right after the task)."""
        s = self.scale
        u = rng.uniform(0.0, 1.0, 8)
        noise = tuple(float(s * u[0] * x) for x in self.noise_top)
        bias = tuple(float(s * u[1] * x) for x in self.bias_top)
        delay = int(rng.integers(0, round(self.delay_top * s) + 1))
        lag = s * (self.lag_range[0] + u[2] * (self.lag_range[1] - self.lag_range[0]))
        lag = lag if lag >= 0.0025 else 0.0   # (shorter than a substep: none; the integrator cannot resolve it)
        moving = s > 0 and u[3] < self.road_probability
        speed = self.speed_range[0] + u[4] * (self.speed_range[1] - self.speed_range[0]) if moving else 0.0
        bump = moving and u[5] < self.bump_probability
        return Levels(sensor_noise=noise, sensor_bias=bias, action_delay=delay, torque_lag=float(lag),
                      road_class=self.road_class if moving else None, speed=float(speed),
                      bump_height=float(s * u[6] * self.bump_height_top) if bump else 0.0,
                      bump_length=float(self.bump_length_range[0] + u[7] * (self.bump_length_range[1]
                                                                           - self.bump_length_range[0]))
                      if bump else 0.0,
                      push_torque=float(s * rng.uniform(0.0, self.push_top)),
                      road_sensor_noise=float(s * rng.uniform(0.0, self.road_sensor_top)) if self.road_sensor_top
                      else 0.0)

    @staticmethod
    def sources() -> dict[str, str]:
        """Where each sensor's top noise level comes from (the docs' table)."""
        return {k: v[1] for k, v in _ROUGH_SENSORS.items()}

    @staticmethod
    def physical_noise() -> dict[str, float]:
        """The top noise per sensor in physical units."""
        return {k: v[0] for k, v in _ROUGH_SENSORS.items()}


def rough_table() -> str:
    """The Markdown table of ``BalArmRough``'s levels and their sources (generated from the conditions' table,
    never written by hand): v1's draws, v0's but for the rows marked v1 only."""
    r = RoughLevels(**ROUGH_V1)
    rows = ["| condition | per episode | where the top level comes from |", "|---|---|---|"]
    rows += [c.rough.row(r) for c in CONDITION_SPECS if c.rough is not None and c.rough.row is not None]
    return "\n".join(rows)

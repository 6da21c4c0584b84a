"""Real conditions: one episode's levels (:class:`Levels`), the moving ground (ISO 8608 road profiles, the
bump), the pushes, and the per-episode random levels of ``BalArmRough-v0`` (:class:`RoughLevels`).

The env keywords (``sensor_noise`` ... ``push_torque``, validated by :class:`~.config.EnvConfig`) give fixed
levels; ``BalArmRough-v0`` draws them per episode. Either way a reset turns the episode's :class:`Levels`
and its seed into the row's condition slots and its disturbance row (layout ``kernel.D_*``), which the
compiled step reads.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from ..physics import kernel as K
from .observation import MAX_COMMANDS, O_PREVIEW_Q1, OBS_NAMES

__all__ = ["Levels", "RoughLevels", "ROAD_CLASSES", "road_profile", "road_psd", "disturbance_row",
           "PUSH_RATE", "PUSH_WIDTH", "ROUGH_SENSOR_NOISE", "ROUGH_ROAD_SENSOR_NOISE", "CONDITION_RANGES", "Range",
           "BUMP_LENGTH_MIN",
           "MAX_ACTION_DELAY"]

N_SENSORS = O_PREVIEW_Q1
SENSOR_NAMES = OBS_NAMES[:N_SENSORS]
MAX_ACTION_DELAY = MAX_COMMANDS   # [control steps]: the delay queue's slots (the observed commands' too)


class Range(NamedTuple):
    """A condition keyword's accepted range [low, high] (inclusive), its unit and why it ends there."""

    low: float
    high: float
    unit: str
    why: str

    def text(self) -> str:
        """The range as the docs write it, e.g. ``0–30 m/s`` (the Arguments table carries this text)."""
        return f"{self.low:g}".replace("-", "−") + f"–{self.high:g} {self.unit}"


# ---- each condition's physical range: what a real machine has, a margin above BalArmRough-v0's top ----
# (the env keywords refuse a value outside it, naming the keyword, the value, the range and its unit; every
# per-episode level, BalArmRough-v0's draws included, is a Levels, which holds only values inside them)
CONDITION_RANGES: dict[str, Range] = {
    # per sensor entry: 5 of its scales is already a sensor that reads mostly noise (the pitch's: 0.05 rad,
    # the pitch limit itself); Rough's top is 0.1 at most
    "sensor_noise": Range(0.0, 5.0, "entry scales", "a standard deviation in units of each entry's scale"),
    "sensor_bias": Range(0.0, 5.0, "entry scales", "a standard deviation in units of each entry's scale"),
    "action_delay": Range(0, MAX_ACTION_DELAY, "control steps", "the delay queue's slots"),
    # a servo drive's torque loop, even a slow hydraulic one, settles within a second (Rough: 2.5-10 ms)
    "torque_lag": Range(0.0, 1.0, "s", "0 or from the substep to a slow drive's second"),
    # a vehicle at motorway speed, 108 km/h (Rough: walking pace, 0.1-0.5 m/s)
    "speed": Range(0.0, 30.0, "m/s", "a vehicle at motorway speed"),
    # a kerb or a log, well inside the model's 1 m of bounce (Rough: 5 mm)
    "bump_height": Range(-0.3, 0.3, "m", "a kerb or a log, either way"),
    # from a cable's width (BUMP_LENGTH_MIN, with a bump) to a long ramp (Rough: 0.1-0.3 m)
    "bump_length": Range(0.0, 10.0, "m", "a cable's width to a long ramp"),
    # about three times the main arm's largest gravity moment on the base (160 N m at full reach with the
    # 10 kg payload) and the error torque's observed range (Rough: 5 N m)
    "push_torque": Range(0.0, 500.0, "N·m", "about three times the main arm's largest moment on the base"),
    # a machine parked on uneven ground, a plate or a kerb's edge under one support; the base then starts
    # resting on it (tilted by (front - rear) / (h1 + h2): 2 cm across the default 0.4 m is 0.1 rad)
    "ground_offset_front": Range(-0.02, 0.02, "m", "a machine parked on uneven ground"),
    "ground_offset_rear": Range(-0.02, 0.02, "m", "a machine parked on uneven ground"),
    # the road sensor's white noise on every ground entry (observe_ground), in units of each entry's scale
    # (1e-3 m or rad, 0.01 m/s): 5 scales is a sensor that reads mostly noise (Rough-v1's top: 0.1)
    "road_sensor_noise": Range(0.0, 5.0, "entry scales", "a standard deviation in units of each entry's scale"),
}
BUMP_LENGTH_MIN = 0.01   # [m]: the shortest bump (a cable's width); 0 only without a bump

# ---- ISO 8608 road profiles ----
# displacement PSD G_d(n) = G_d(n0) (n / n0)^-2, n0 = 0.1 cycles/m; the classes' geometric means G_d(n0) [m^3]
ROAD_CLASSES = {"A": 16e-6, "B": 64e-6, "C": 256e-6, "D": 1024e-6, "E": 4096e-6}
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
    length = samples * spacing
    k = np.arange(samples // 2 + 1)
    n = k / length
    inside = (n >= ROAD_BAND[0]) & (n <= ROAD_BAND[1])
    amp = np.zeros(len(k))
    amp[inside] = np.sqrt(2.0 * road_psd(road_class, n[inside]) / length)
    phase = rng.uniform(0.0, 2.0 * math.pi, len(k))
    spec = 0.5 * samples * amp * np.exp(1j * phase)   # irfft's scaling: x_j = sum_k amp_k cos(2 pi k j / N + phi_k)
    heights = np.fft.irfft(spec, samples)
    slopes = np.fft.irfft(spec * (2j * math.pi * n), samples)
    return heights, slopes


def _number(name: str, v: object) -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
            or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    return float(v)


def _nonneg(name: str, v: object, unit: str = "") -> float:
    """``v`` as a float, or a one-line ValueError naming the keyword ``name`` (and its ``unit``)."""
    x = _number(name, v)
    if x < 0:
        raise ValueError(f"{name} must be >= 0{' ' + unit if unit else ''}, got {v!r}")
    return x


def _in_range(name: str, v: object, condition: str | None = None) -> float:
    """``v`` as a float inside the range of ``condition`` (default: ``name``; :data:`CONDITION_RANGES`), or
    a one-line ValueError naming the keyword ``name``, the value, the range and its unit."""
    r = CONDITION_RANGES[condition or name]
    x = _number(name, v)
    if not r.low <= x <= r.high:
        raise ValueError(f"{name} must lie in [{r.low:g}, {r.high:g}] [{r.unit}] ({r.why}), got {v!r}")
    return x


def check_delay(d: object) -> int:
    """action_delay as an int; ValueError naming the keyword and its range otherwise."""
    if isinstance(d, (bool, np.bool_)) or not isinstance(d, (int, np.integer)) or not 0 <= d <= MAX_ACTION_DELAY:
        raise ValueError(f"action_delay must be a whole number in [0, {MAX_ACTION_DELAY}] [control steps] "
                         f"({CONDITION_RANGES['action_delay'].why}), got {d!r}")
    return int(d)


@dataclass(frozen=True)
class Levels:
    """One episode's real conditions (all off by default): what the env keywords of the same names say,
    or what ``BalArmRough-v0`` drew. ``sensor_noise`` and ``sensor_bias`` are per sensor entry (0..13),
    standard deviations in units of each entry's scale."""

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
        for name in ("sensor_noise", "sensor_bias"):
            v = getattr(self, name)
            if len(v) != N_SENSORS:
                raise ValueError(f"Levels.{name} must hold {N_SENSORS} levels (one per sensor entry), got {len(v)}")
            for key, x in zip(SENSOR_NAMES, v):
                _in_range(f"{name}[{key!r}]", x, name)
        check_delay(self.action_delay)
        _in_range("torque_lag", self.torque_lag)
        if self.road_class is not None and self.road_class not in ROAD_CLASSES:
            raise ValueError(f"road_class must be None or an ISO 8608 class {sorted(ROAD_CLASSES)}, "
                             f"got {self.road_class!r}")
        for name in ("speed", "bump_height", "bump_length", "push_torque", "ground_offset_front",
                     "ground_offset_rear", "road_sensor_noise"):
            _in_range(name, getattr(self, name))

    @property
    def moving(self) -> bool:
        """True if the ground moves (a road or a bump)."""
        return self.road_class is not None or self.bump_height != 0.0

    @property
    def random(self) -> bool:
        """True if the episode draws from its seed (noise, bias, road, bump or pushes)."""
        return bool(any(self.sensor_noise) or any(self.sensor_bias) or self.moving or self.push_torque > 0
                    or self.road_sensor_noise > 0)



# the env keywords of the real conditions: Levels' fields (EnvConfig has one of each)
CONDITION_KEYWORDS = tuple(f.name for f in fields(Levels))


def check_ground(road_class: object, speed: object, bump_height: object, bump_length: object) -> None:
    """ValueError naming the keyword for a bad moving-ground setting."""
    if road_class is not None and (not isinstance(road_class, str) or road_class not in ROAD_CLASSES):
        raise ValueError(f"road_class must be None or an ISO 8608 class {sorted(ROAD_CLASSES)}, got {road_class!r}")
    v = _in_range("speed", speed)
    h = _in_range("bump_height", bump_height)
    ln = _in_range("bump_length", bump_length)
    if h != 0.0 and ln < BUMP_LENGTH_MIN:
        raise ValueError(f"bump_length must be at least {BUMP_LENGTH_MIN:g} [m] (a cable's width) with a bump "
                         f"(bump_height={bump_height!r}), got {bump_length!r}")
    if (road_class is not None or h != 0.0) and v == 0.0:
        what = f"road_class={road_class!r}" if road_class is not None else f"bump_height={bump_height!r}"
        raise ValueError(f"speed must be > 0 [m/s] with {what}: the ground moves under the base only as it "
                         "travels; set speed (e.g. speed=0.5)")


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


# ---- BalArmRough-v0: the top levels a real machine has, and the per-episode draw ----
# per sensor entry: (standard deviation in physical units, where the figure comes from); the observation
# divides by each entry's scale, so the scaled levels are these over OBS_FIELDS' scales
_ROUGH_SENSORS: dict[str, tuple[float, str]] = {
    "bounce_dev": (5e-6, "a laser triangulation displacement sensor: a few µm"),
    "pitch": (1.75e-4, "an industrial MEMS inclinometer: 0.01° RMS"),
    "bounce_rate": (1e-3, "an integrated accelerometer: 1 mm/s"),
    "pitch_rate": (1.75e-3, "a MEMS gyroscope at 100 Hz: 0.1°/s"),
    "q1": (1e-4, "a 16-bit absolute joint encoder: 2π / 65536 rad"),
    "q2": (1e-4, "a 16-bit absolute joint encoder"),
    "q1_rate": (1e-2, "an encoder difference over one 10 ms period"),
    "q2_rate": (1e-2, "an encoder difference over one 10 ms period"),
    "q3": (1e-4, "a 16-bit absolute joint encoder"),
    "q3_rate": (1e-2, "an encoder difference over one 10 ms period"),
    "fluid_mass": (0.03, "a bellows level (pressure) sensor: 0.5 % of 6 kg"),
    "valve_opening": (0.01, "a valve spool position sensor: 1 % of the stroke"),
    "error_torque": (0.2, "a load cell under the arm mounts: 0.1 % of a 200 N·m range"),
    "arm_force": (1.0, "a load cell: 0.1 % of a 1 kN range"),
}
assert tuple(_ROUGH_SENSORS) == SENSOR_NAMES


def _scaled_rough_noise() -> tuple[float, ...]:
    from .observation import OBS_FIELDS
    out = []
    for f in OBS_FIELDS[:N_SENSORS]:
        sigma = _ROUGH_SENSORS[f.name][0]
        if f.name == "fluid_mass":   # the entry is a fraction of fluid_max (6 kg by default)
            sigma /= 6.0
        out.append(sigma / f.scale)
    return tuple(out)


ROUGH_SENSOR_NOISE = _scaled_rough_noise()   # the top noise per sensor entry, in units of its scale
# the road sensor's top noise, in units of its entries' scales: 0.1 mm of height, 0.1 mrad of slope, 1 mm/s of
# rate (a laser road profiler: tenths of a millimetre); BalArmRough-v1 draws it
ROUGH_ROAD_SENSOR_NOISE = 0.1


@dataclass(frozen=True)
class RoughLevels:
    """The distribution of ``BalArmRough-v0``'s per-episode levels: each drawn independently at a reset.

    ``scale`` multiplies every top level (the delay's top is rounded to whole steps); 0 is
    ``BalArmRandom-v0``'s ideal plant."""

    scale: float = 1.0
    noise_top: tuple[float, ...] = ROUGH_SENSOR_NOISE   # sensor noise: U(0, 1) x this, per episode
    bias_top: tuple[float, ...] = ROUGH_SENSOR_NOISE    # sensor bias: a residual zero offset of the same size
    delay_top: int = 2              # U{0..2} control steps: a fieldbus cycle plus a cycle of computation
    lag_range: tuple[float, float] = (0.0025, 0.01)     # U [s]: a geared servo drive's torque bandwidth 16-64 Hz
    road_class: str = "A"           # ISO 8608 class A ("very good") ...
    road_probability: float = 0.5   # ... in this fraction of the episodes, ...
    speed_range: tuple[float, float] = (0.1, 0.5)       # ... travelling at U [m/s] (a platform at walking pace)
    bump_probability: float = 0.5   # a bump in this fraction of the moving episodes: ...
    bump_height_top: float = 0.005  # ... U(0, 5 mm) high (a cable, a floor joint), ...
    bump_length_range: tuple[float, float] = (0.1, 0.3)   # ... U [m] long
    push_top: float = 5.0           # push standard deviation U(0, 5 N·m): 10 N of contact at half a metre
    # the road sensor's noise U(0, 1) x this, per episode (entry scales: 0.1 mm, 0.1 mrad, 1 mm/s, a laser road
    # profiler's); 0 draws nothing (BalArmRough-v0, whose draws stay its own; BalArmRough-v1 draws it, last)
    road_sensor_top: float = 0.0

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
        return {"sensor_noise": s * max(self.noise_top), "sensor_bias": s * max(self.bias_top),
                "action_delay": float(round(self.delay_top * s)), "torque_lag": s * self.lag_range[1],
                "bump_height": s * abs(self.bump_height_top), "push_torque": s * self.push_top,
                "road_sensor_noise": s * self.road_sensor_top}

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


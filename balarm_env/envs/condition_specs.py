"""The real conditions as one table: :data:`CONDITION_SPECS`, one :class:`ConditionSpec` per env keyword.

Each entry says everything the package knows of its condition outside the compiled step: its keyword, type
and off value, its range (:class:`Range`) and checks, its Arguments row, what ``BalArmRough`` draws of it
and the top level (:class:`RoughDraw`), its robustness sweep (:class:`Sweep`), the bench's "every condition
on" level, whether the sensor-only ``mpc`` knows it (the machine's data sheet), and the slot of the
engine's row or disturbance row that holds its level (``rows.R_*`` or ``kernel.D_*``: what the compiled
step reads). Read from it: :data:`CONDITION_KEYWORDS` and :data:`CONDITION_RANGES`, ``EnvConfig``'s and
``Levels``' checks, ``Levels.random``, the env docstring's Arguments rows (:func:`arguments_rows`), the
Rough table (``conditions.rough_table``) and ``RoughLevels``' numbers (:data:`ROUGH_NUMBERS`), the sweep's
levels and labels (``agents.robustness``), ``balarm_env.bench.ALL_CONDITIONS`` (:func:`bench_conditions`)
and the MPC's data sheet (:data:`MPC_DATA_SHEET`).

``EnvConfig`` and ``Levels`` declare the keywords as dataclass fields in the table's order, with the
table's types and off values (so that type checkers and editors see them; ``tests/test_condition_specs.py``
checks that they agree). docs/layout.md, "Adding a real condition", walks through a new entry.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from ..physics import DEFAULT_DT
from .observation import MAX_COMMANDS, O_PREVIEW_Q1, OBS_FIELDS, OBS_NAMES

__all__ = ["ConditionSpec", "RoughDraw", "Sweep", "Range", "CONDITION_SPECS", "SPECS", "CONDITION_KEYWORDS",
           "CONDITION_RANGES", "ROUGH_NUMBERS", "ROUGH_V1", "MPC_DATA_SHEET", "arguments_rows", "bench_conditions",
           "keyword_list"]

N_SENSORS = O_PREVIEW_Q1
SENSOR_NAMES = OBS_NAMES[:N_SENSORS]
MAX_ACTION_DELAY = MAX_COMMANDS   # [control steps]: the delay queue's slots (the observed commands' too)
BUMP_LENGTH_MIN = 0.01   # [m]: the shortest bump (a cable's width); 0 only without a bump
# ISO 8608 road classes: displacement PSD G_d(n) = G_d(n0) (n / n0)^-2, n0 = 0.1 cycles/m; the classes'
# geometric means G_d(n0) [m^3] (conditions.road_profile draws a profile of one)
ROAD_CLASSES = {"A": 16e-6, "B": 64e-6, "C": 256e-6, "D": 1024e-6, "E": 4096e-6}


class Range(NamedTuple):
    """A condition keyword's accepted range [low, high] (inclusive), its unit and why it ends there."""

    low: float
    high: float
    unit: str
    why: str

    def text(self) -> str:
        """The range as the docs write it, e.g. ``0–30 m/s`` (the Arguments table carries this text)."""
        return f"{self.low:g}".replace("-", "−") + f"–{self.high:g} {self.unit}"


@dataclass(frozen=True)
class RoughDraw:
    """What ``BalArmRough`` draws of a condition per episode (``conditions.RoughLevels.draw`` draws it)."""

    numbers: Mapping[str, Any]   # the RoughLevels fields its draw reads, with their defaults (v0's)
    row: Callable[[Any], str] | None = None   # its row(s) of the Rough table, from a RoughLevels (None: another's)
    top: Callable[[Any, float], float] | None = None   # its largest draw at scale s (None: the scale leaves it)
    v1: Mapping[str, Any] = field(default_factory=dict)   # the numbers the v1 ids draw with instead


@dataclass(frozen=True)
class Sweep:
    """A condition's robustness sweep (``balarm robustness``, :mod:`agents.robustness`)."""

    levels: tuple[Any, ...]   # in the keyword's unit (the sensors': factors of Rough's top vectors); none first
    title: str                # the figure's panel title and the tables' name
    x_label: str              # the figure's x axis
    short: str                # the tables' column prefix
    unit: str                 # the tables' and the figure's unit of a level ("": categories)
    rough_top: Callable[[Any], Any]   # BalArmRough-v0's top level in the sweep's units, from a RoughLevels
    factor: float = 1.0       # a level in ``unit`` per level in the keyword's unit
    kwargs: Callable[[Any], dict[str, Any]] | None = None   # the env keywords of a level (None: {name: float})


@dataclass(frozen=True)
class ConditionSpec:
    """One real condition: its env keyword and everything generated from it (the module's docstring)."""

    name: str                 # the env keyword, an EnvConfig field and a Levels field
    annotation: str           # EnvConfig's annotation of it
    type_text: str            # the Arguments table's Type
    off: Any                  # its default: the condition off (EnvConfig's)
    range: Range | None       # its accepted range (None: a choice, checked by ``check``)
    description: str          # the Arguments table's description; "{range}" stands for the range's text
    check: Callable[[str, Any], Any]   # (keyword, value) -> the value EnvConfig keeps, or a ValueError
    slot: str                 # where the engine holds its level: a rows.R_* or a kernel.D_* constant's name
    example: Mapping[str, Any]   # one setting with it on: the keywords it needs beside it to act, itself last
    level_annotation: str | None = None   # Levels' annotation (None: the same)
    level_off: Any = None     # Levels' default (with level_annotation)
    level_check: Callable[[str, Any], Any] | None = None   # Levels' check (None: check)
    to_level: Callable[[str, Any], Any] | None = None      # EnvConfig's value -> Levels' (None: as it is)
    # (the keywords as given, the config): its checks with other keywords, right after its own (a rule between
    # keywords sits on the last of them in the table)
    rule: Callable[[Mapping[str, Any], Any], None] | None = None
    draws: Callable[[Any], bool] | None = None   # at this level the episode draws from its seed (Levels.random)
    slot_value: Callable[[Any], float] | None = None   # what its slot holds at a level (None: the level)
    rough: RoughDraw | None = None   # what BalArmRough draws (None: it is off there)
    sweep: Sweep | None = None       # its robustness sweep (None: not swept)
    bench: Any = None                # its level in the bench's "every condition on" (None: off there)
    mpc_knows: bool = False          # on the machine's data sheet: the sensor-only mpc reads its level

    def __post_init__(self) -> None:
        if self.range is not None and "{range}" not in self.description:
            raise ValueError(f"{self.name}: its description must name its range ('{{range}}')")
        if self.name not in self.example or list(self.example)[-1] != self.name:
            raise ValueError(f"{self.name}: its example must set it (last)")

    @property
    def unit(self) -> str:
        """Its unit ("–": none, a choice)."""
        return self.range.unit if self.range is not None else "–"

    @property
    def levels_annotation(self) -> str:
        return self.annotation if self.level_annotation is None else self.level_annotation

    @property
    def levels_off(self) -> Any:
        return self.off if self.level_annotation is None else self.level_off

    @property
    def arguments_text(self) -> str:
        """Its description in the Arguments table (the range's text in place)."""
        return self.description.replace("{range}", self.range.text()) if self.range else self.description

    def level_of(self, value: Any) -> Any:
        """The Levels value of an EnvConfig value."""
        return value if self.to_level is None else self.to_level(self.name, value)

    def check_level(self, value: Any) -> None:
        """ValueError for a Levels value outside what the compiled step's slots hold."""
        (self.check if self.level_check is None else self.level_check)(self.name, value)


# ---------------- the checks ----------------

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


def _kept(name: str, v: object) -> object:
    """``v`` as it is, once inside its range."""
    _in_range(name, v)
    return v


def check_delay(d: object) -> int:
    """action_delay as an int; ValueError naming the keyword and its range otherwise."""
    if isinstance(d, (bool, np.bool_)) or not isinstance(d, (int, np.integer)) or not 0 <= d <= MAX_ACTION_DELAY:
        raise ValueError(f"action_delay must be a whole number in [0, {MAX_ACTION_DELAY}] [control steps] "
                         f"({CONDITION_RANGES['action_delay'].why}), got {d!r}")
    return int(d)


def _delay(name: str, d: object) -> int:
    return check_delay(d)


def check_road_class(name: str, c: object) -> object:
    """road_class as it is: None or an ISO 8608 class name; ValueError otherwise."""
    if c is not None and (not isinstance(c, str) or c not in ROAD_CLASSES):
        raise ValueError(f"road_class must be None or an ISO 8608 class {sorted(ROAD_CLASSES)}, got {c!r}")
    return c


def sensor_sigmas(name: str, v: object) -> np.ndarray:
    """The per-sensor standard deviations [scaled units] of sensor_noise or sensor_bias: a number for every
    sensor entry, or a dict keyed by sensor field names (the others 0); ValueError naming the keyword."""
    sig = np.zeros(N_SENSORS)
    if isinstance(v, dict):
        plan = sorted(k for k in v if k in OBS_NAMES[N_SENSORS:])
        if plan:
            raise ValueError(f"{name}: {plan} are planned-motion entries (a plan, not a measurement: they stay "
                             f"exact); sensor fields: {list(SENSOR_NAMES)}")
        unknown = sorted(str(k) for k in v if k not in SENSOR_NAMES)
        if unknown:
            raise ValueError(f"{name}: unknown field(s) {unknown}; sensor fields: {list(SENSOR_NAMES)}")
        for key, value in v.items():
            sig[SENSOR_NAMES.index(key)] = _in_range(f"{name}[{key!r}]", value, name)
        return sig
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
            or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number >= 0 (a standard deviation in units of each entry's "
                         f"scale) or a dict of them keyed by sensor field names, got {v!r}")
    sig[:] = _in_range(name, v)
    return sig


def _sensor_keyword(name: str, v: object) -> object:
    """sensor_noise or sensor_bias as EnvConfig keeps it: the number, or a copy of the dict (the caller's may
    change later)."""
    sensor_sigmas(name, v)
    return {k: float(x) for k, x in v.items()} if isinstance(v, dict) else v


def _sensor_level(name: str, v: object) -> tuple[float, ...]:
    return tuple(sensor_sigmas(name, v).tolist())


def _sensor_levels(name: str, v: Any) -> None:
    """A Levels' per-entry vector: one level per sensor entry, each inside the range."""
    if len(v) != N_SENSORS:
        raise ValueError(f"Levels.{name} must hold {N_SENSORS} levels (one per sensor entry), got {len(v)}")
    for key, x in zip(SENSOR_NAMES, v):
        _in_range(f"{name}[{key!r}]", x, name)


def _as_float(name: str, v: Any) -> float:
    return float(v)


def _lag_rule(given: Mapping[str, Any], cfg: Any) -> None:
    if 0 < cfg.torque_lag < cfg.substep:
        raise ValueError(f"torque_lag must be 0 (no lag) or from the substep ({cfg.substep} s), the "
                         f"shortest lag the integrator resolves, to {CONDITION_RANGES['torque_lag'].high:g} s, "
                         f"got {cfg.torque_lag!r}")


def _ground_rule(given: Mapping[str, Any], cfg: Any) -> None:
    """A bump needs a length; a road or a bump needs a speed (the values named as given)."""
    if cfg.bump_height != 0.0 and cfg.bump_length < BUMP_LENGTH_MIN:
        raise ValueError(f"bump_length must be at least {BUMP_LENGTH_MIN:g} [m] (a cable's width) with a bump "
                         f"(bump_height={given['bump_height']!r}), got {given['bump_length']!r}")
    if (cfg.road_class is not None or cfg.bump_height != 0.0) and cfg.speed == 0.0:
        what = (f"road_class={given['road_class']!r}" if cfg.road_class is not None
                else f"bump_height={given['bump_height']!r}")
        raise ValueError(f"speed must be > 0 [m/s] with {what}: the ground moves under the base only as it "
                         "travels; set speed (e.g. speed=0.5)")


def _road_sensor_rule(given: Mapping[str, Any], cfg: Any) -> None:
    if cfg.road_sensor_noise > 0 and not cfg.observe_ground:
        raise ValueError(f"road_sensor_noise={cfg.road_sensor_noise!r} acts on the road sensor's entries, which "
                         "the observation has only with observe_ground=True; set observe_ground=True")


def _positive(x: float) -> bool:
    return x > 0


# ---------------- BalArmRough's top levels: what a real machine has ----------------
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
_ROUGH_UNITS = {"bounce_dev": "m", "pitch": "rad", "bounce_rate": "m/s", "pitch_rate": "rad/s", "q1": "rad",
                "q2": "rad", "q1_rate": "rad/s", "q2_rate": "rad/s", "q3": "rad", "q3_rate": "rad/s",
                "fluid_mass": "kg", "valve_opening": "", "error_torque": "N·m", "arm_force": "N"}


def _scaled_rough_noise() -> tuple[float, ...]:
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
_ROUGH_SPEEDS = (0.1, 0.5)   # [m/s]: a platform at walking pace
ROAD_SPEED = _ROUGH_SPEEDS[1]   # [m/s]: the sweep's road levels' speed (Rough's top)


def _noise_rows(r: Any) -> str:
    return "\n".join(f"| `sensor_noise` on `{k}` | U(0, 1) × {f'{sigma:g} {_ROUGH_UNITS[k]}'.strip()} (one factor "
                     f"for all entries) | {src} |" for k, (sigma, src) in _ROUGH_SENSORS.items())


def _sensor_kwargs(name: str, top: tuple[float, ...]) -> Callable[[Any], dict[str, Any]]:
    """A sweep level's keywords: the factor times Rough's top vector, per sensor field."""
    return lambda level: {name: {k: float(level) * float(v) for k, v in zip(SENSOR_NAMES, top)}}


def _draws_any(v: Any) -> bool:
    return bool(any(v))


# ---------------- the table ----------------
_SENSOR: dict[str, Any] = dict(annotation="float | dict[str, float]", type_text="float or dict", off=0.0,
               level_annotation="tuple[float, ...]", level_off=(0.0,) * N_SENSORS, check=_sensor_keyword,
               level_check=_sensor_levels, to_level=_sensor_level, draws=_draws_any)
_SCALES = "a standard deviation in units of each entry's scale"

# a machine parked on uneven ground, a plate or a kerb's edge under one support; the base then starts resting on
# it (tilted by (front - rear) / (h1 + h2): 2 cm across the default 0.4 m is 0.05 rad): both offsets' range
_OFFSET_RANGE = Range(-0.02, 0.02, "m", "a machine parked on uneven ground")

CONDITION_SPECS: tuple[ConditionSpec, ...] = (
    ConditionSpec(
        "sensor_noise", **_SENSOR,
        # per sensor entry: 5 of its scales is already a sensor that reads mostly noise (the pitch's: 0.05 rad,
        # the pitch limit itself); Rough's top is 0.1 at most
        range=Range(0.0, 5.0, "entry scales", _SCALES),
        description="white Gaussian noise on each sensor entry (0–13), its standard deviation in units of the "
                    "entry's scale (a dict keyed by field names sets some entries; the others 0); range {range} "
                    "per entry",
        slot="R_SIG", example={"sensor_noise": 0.02},
        rough=RoughDraw({"noise_top": ROUGH_SENSOR_NOISE}, _noise_rows, lambda r, s: s * max(r.noise_top)),
        sweep=Sweep((0.0, 0.5, 1.0, 2.0), "sensor noise", "factor of BalArmRough-v0's top noise", "noise ", "×",
                    lambda r: 1.0, kwargs=_sensor_kwargs("sensor_noise", ROUGH_SENSOR_NOISE)),
        bench=0.02, mpc_knows=True),
    ConditionSpec(
        "sensor_bias", **_SENSOR,
        range=Range(0.0, 5.0, "entry scales", _SCALES),
        description="a constant offset per episode on each sensor entry, drawn N(0, σ²) at reset, σ as for "
                    "`sensor_noise`; range {range} per entry",
        slot="R_BSIG", example={"sensor_bias": 0.02},
        # a residual zero offset of the noise's size
        rough=RoughDraw({"bias_top": ROUGH_SENSOR_NOISE},
                        lambda r: "| `sensor_bias` | U(0, 1) × the noise's top, per entry (drawn N(0, σ²) at reset) "
                                  "| a residual zero offset after calibration, about one noise standard deviation |",
                        lambda r, s: s * max(r.bias_top)),
        sweep=Sweep((0.0, 0.5, 1.0, 2.0), "sensor bias", "factor of BalArmRough-v0's top bias", "bias ", "×",
                    lambda r: 1.0, kwargs=_sensor_kwargs("sensor_bias", ROUGH_SENSOR_NOISE)),
        bench=0.02),
    ConditionSpec(
        "action_delay", "int", "int", 0,
        Range(0, MAX_ACTION_DELAY, "control steps", "the delay queue's slots"),
        "control steps between a command and its application (a queue filled at reset with the holding "
        "action: the holding torque, valve 0); range {range} (the queue's slots)",
        _delay, "R_DELAY", {"action_delay": 2},
        # U{0..2} control steps: a fieldbus cycle plus a cycle of computation
        rough=RoughDraw({"delay_top": 2},
                        lambda r: f"| `action_delay` | U{{0, …, {r.delay_top}}} steps | a fieldbus cycle plus one "
                                  "cycle of computation (0–20 ms at 100 Hz) |",
                        lambda r, s: float(round(r.delay_top * s))),
        sweep=Sweep((0, 1, 2, 3, 4), "action delay", "delay [ms] (whole control steps of 10 ms)", "delay ", "ms",
                    lambda r: r.delay_top, factor=1e3 * DEFAULT_DT, kwargs=lambda level: {"action_delay": int(level)}),
        bench=2, mpc_knows=True),
    ConditionSpec(
        "torque_lag", "float", "float", 0.0,
        # a servo drive's torque loop, even a slow hydraulic one, settles within a second (Rough: 2.5-10 ms)
        Range(0.0, 1.0, "s", "0 or from the substep to a slow drive's second"),
        "time constant [s] of a first-order lag from the applied torque command to the compensating joint's "
        "torque: 0 (none) or at least `substep`; range {range}",
        _kept, "R_LAG", {"torque_lag": 0.01}, to_level=_as_float, rule=_lag_rule,
        # U [s]: a geared servo drive's torque bandwidth 16-64 Hz
        rough=RoughDraw({"lag_range": (0.0025, 0.01)},
                        lambda r: f"| `torque_lag` | U({r.lag_range[0] * 1e3:g}, {r.lag_range[1] * 1e3:g}) ms | a "
                                  "geared servo drive's torque bandwidth of 16–64 Hz |",
                        lambda r, s: s * r.lag_range[1]),
        sweep=Sweep((0.0, 0.005, 0.01, 0.02), "torque lag", "drive time constant [ms]", "lag ", "ms",
                    lambda r: r.lag_range[1], factor=1e3),
        bench=0.01, mpc_knows=True),
    ConditionSpec(
        "road_class", "str | None", "str or None", None, None,
        "moving ground: an ISO 8608 road class `\"A\"` (very good) to `\"E\"` (very poor) under the springs, a "
        "new profile each episode; needs `speed`",
        check_road_class, "D_ROAD", {"speed": 0.5, "road_class": "A"},
        draws=lambda c: c is not None, slot_value=lambda c: 0.0 if c is None else 1.0,
        # ISO 8608 class A ("very good") in this fraction of the episodes (at speed's speed_range)
        rough=RoughDraw({"road_class": "A", "road_probability": 0.5},
                        lambda r: f"| road: `road_class`, `speed` | ISO 8608 class {r.road_class} in "
                                  f"{r.road_probability:.0%} of the episodes, at U({r.speed_range[0]:g}, "
                                  f"{r.speed_range[1]:g}) m/s | a very good floor, a platform moving at walking "
                                  "pace |"),
        sweep=Sweep((None, "A", "B"), f"road class at {ROAD_SPEED:g} m/s", "ISO 8608 class", "road ", "",
                    lambda r: r.road_class, kwargs=lambda level: {"road_class": str(level), "speed": ROAD_SPEED}),
        bench="A"),
    ConditionSpec(
        "speed", "float", "float", 0.0,
        # a vehicle at motorway speed, 108 km/h (Rough: walking pace, 0.1-0.5 m/s)
        Range(0.0, 30.0, "m/s", "a vehicle at motorway speed"),
        "travel speed [m/s] over the road (the rear support sees the front's ground (h1 + h2) / speed later); "
        "range {range} (a vehicle at motorway speed)",
        _in_range, "D_SPEED", {"road_class": "A", "speed": 0.5},
        rough=RoughDraw({"speed_range": _ROUGH_SPEEDS}),   # (in road_class's row)
        bench=0.5),
    ConditionSpec(
        "bump_height", "float", "float", 0.0,
        # a kerb or a log, well inside the model's 1 m of bounce (Rough: 5 mm)
        Range(-0.3, 0.3, "m", "a kerb or a log, either way"),
        "one half-sine bump [m] (negative: a dip) reached at a random time in 1–8 s; needs `speed` and "
        "`bump_length`; range {range} (a kerb or a log)",
        _in_range, "D_BUMP_H", {"speed": 0.5, "bump_length": 0.2, "bump_height": 0.005},
        draws=lambda h: h != 0.0,
        # a bump in this fraction of the moving episodes, U(0, 5 mm) high (a cable, a floor joint)
        rough=RoughDraw({"bump_probability": 0.5, "bump_height_top": 0.005},
                        lambda r: f"| bump: `bump_height`, `bump_length` | in {r.bump_probability:.0%} of the moving "
                                  f"episodes: U(0, {r.bump_height_top * 1e3:g} mm) high, "
                                  f"U({r.bump_length_range[0]:g}, {r.bump_length_range[1]:g}) m long | a cable or a "
                                  "floor joint |",
                        lambda r, s: s * abs(r.bump_height_top)),
        bench=0.005),
    ConditionSpec(
        "bump_length", "float", "float", 0.0,
        # from a cable's width (BUMP_LENGTH_MIN, with a bump) to a long ramp (Rough: 0.1-0.3 m)
        Range(0.0, 10.0, "m", "a cable's width to a long ramp"),
        "the bump's length [m]: at least 0.01 m (a cable's width) with a bump; range {range}",
        _in_range, "D_BUMP_L", {"speed": 0.5, "bump_height": 0.005, "bump_length": 0.2}, rule=_ground_rule,
        rough=RoughDraw({"bump_length_range": (0.1, 0.3)}),   # (in bump_height's row)
        bench=0.2),
    ConditionSpec(
        "push_torque", "float", "float", 0.0,
        # about three times the main arm's largest gravity moment on the base (160 N m at full reach with the
        # 10 kg payload) and the error torque's observed range (Rough: 5 N m)
        Range(0.0, 500.0, "N·m", "about three times the main arm's largest moment on the base"),
        "external torque pulses on the base: each a half-sine of 0.1 s whose peak is N(0, push_torque²) [N·m], "
        "arriving at 0.5 per second; range {range} (about three times the main arm's largest moment on the base)",
        _in_range, "D_PUSH_SIG", {"push_torque": 5.0}, draws=_positive,
        # push standard deviation U(0, 5 N m): 10 N of contact at half a metre
        rough=RoughDraw({"push_top": 5.0},
                        lambda r: f"| `push_torque` | U(0, {r.push_top:g}) N·m | 10 N of contact at half a metre, or "
                                  "a gust |",
                        lambda r, s: s * r.push_top),
        sweep=Sweep((0.0, 2.5, 5.0, 10.0), "pushes", "push standard deviation [N·m]", "push ", "N·m",
                    lambda r: r.push_top),
        bench=5.0),
    ConditionSpec(
        "ground_offset_front", "float", "float", 0.0,
        _OFFSET_RANGE,
        "a static ground height [m] under the front support (a machine parked on uneven ground); the episode "
        "starts at rest on it (the static equilibrium on the offsets); range {range}",
        _in_range, "D_OFF1", {"ground_offset_front": 0.01}),
    ConditionSpec(
        "ground_offset_rear", "float", "float", 0.0,
        _OFFSET_RANGE,
        "the same under the rear support; `(front − rear)/(h1 + h2)` tilts the base (2 cm across the default "
        "0.4 m is 0.05 rad, the pitch limit: refused at reset); range {range}",
        _in_range, "D_OFF2", {"ground_offset_rear": 0.01}),
    ConditionSpec(
        "road_sensor_noise", "float", "float", 0.0,
        # the road sensor's white noise on every ground entry (observe_ground), in units of each entry's scale
        # (1e-3 m or rad, 0.01 m/s): 5 scales is a sensor that reads mostly noise (Rough-v1's top: 0.1)
        Range(0.0, 5.0, "entry scales", _SCALES),
        "with `observe_ground=True`: white Gaussian noise on each of the road sensor's entries, its standard "
        "deviation in units of the entry's scale (its own random stream); range {range}",
        _in_range, "R_RSIG", {"observe_ground": True, "road_sensor_noise": 0.1}, rule=_road_sensor_rule,
        draws=_positive,
        # U(0, 1) x the top, per episode; 0 draws nothing (BalArmRough-v0, whose draws stay its own;
        # BalArmRough-v1 draws it, last)
        rough=RoughDraw({"road_sensor_top": 0.0},
                        lambda r: f"| `road_sensor_noise` (v1 only) | U(0, {r.road_sensor_top:g}) entry scales: up to "
                                  "0.1 mm of height, 0.1 mrad of slope, 1 mm/s of rate | a laser road profiler, "
                                  "tenths of a millimetre |",
                        lambda r, s: s * r.road_sensor_top, v1={"road_sensor_top": ROUGH_ROAD_SENSOR_NOISE})),
)

SPECS: dict[str, ConditionSpec] = {s.name: s for s in CONDITION_SPECS}
# the env keywords of the real conditions, in the table's order (EnvConfig and Levels have one field of each)
CONDITION_KEYWORDS = tuple(SPECS)
# each condition's physical range: what a real machine has, a margin above BalArmRough-v0's top (the env
# keywords refuse a value outside it, naming the keyword, the value, the range and its unit; every
# per-episode level, BalArmRough-v0's draws included, is a Levels, which holds only values inside them)
CONDITION_RANGES: dict[str, Range] = {s.name: s.range for s in CONDITION_SPECS if s.range is not None}
# RoughLevels' fields after its scale, with their defaults (BalArmRough-v0's), and what the v1 ids draw instead
ROUGH_NUMBERS: dict[str, Any] = {k: v for s in CONDITION_SPECS if s.rough for k, v in s.rough.numbers.items()}
ROUGH_V1: dict[str, Any] = {k: v for s in CONDITION_SPECS if s.rough for k, v in s.rough.v1.items()}
# the machine's data sheet: the levels the sensor-only mpc knows (baselines.mpc.MPC.data_sheet)
MPC_DATA_SHEET = tuple(s.name for s in CONDITION_SPECS if s.mpc_knows)


def keyword_list(names: tuple[str, ...], quote: str = "`") -> str:
    """Keywords as the docs list them: "`a`, `b` and `c`" (Markdown; ``quote="``"``: reStructuredText)."""
    quoted = [f"{quote}{n}{quote}" for n in names]
    return quoted[0] if len(quoted) == 1 else ", ".join(quoted[:-1]) + " and " + quoted[-1]


def arguments_rows() -> str:
    """The conditions' rows of the env docstring's Arguments table (Parameter, Type, Default, Description)."""
    return "\n".join(f"| `{s.name}` | {s.type_text} | {s.off!r} | {s.arguments_text} |" for s in CONDITION_SPECS)


def bench_conditions() -> dict[str, Any]:
    """The env keywords of the bench's "every condition on" row (``balarm_env.bench.ALL_CONDITIONS``)."""
    return {s.name: s.bench for s in CONDITION_SPECS if s.bench is not None}

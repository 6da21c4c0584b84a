"""The observation layout of every BalArm environment: one table, read by everything.

Each entry of the observation is a physical reading divided by its scale, kept inside [low, high]:
``obs[i] = clip(value_i / scale_i, low_i, high_i)``. :data:`OBS_FIELDS` is the only place where the
order, names, scales, units and bounds are written down. The compiled encoder
(:func:`balarm_env.envs.core._observe`) writes by the ``O_*`` indices and divides by :data:`OBS_SCALES`;
:func:`decode` turns observations back into physical values (the classical controllers act on it); the
env docstrings and the README carry :func:`markdown_table` (a test checks the README's copy).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["ObsField", "OBS_FIELDS", "ACTION_FIELDS", "COMMAND_FIELDS", "ALL_FIELDS", "OBS_NAMES", "OBS_INDEX",
           "OBS_SCALES", "OBS_LOW", "OBS_HIGH", "NOBS", "NOBS_ACTION", "NOBS_ALL", "MAX_COMMANDS", "ALL_SCALES",
           "ALL_LOW", "ALL_HIGH", "obs_size", "observation_keywords",
           "PREVIEW_TIMES", "PREVIEW_SCALE", "GROUND_FIELDS", "NGROUND", "O_GROUND_FIELD", "shown_fields",
           "Readings", "decode", "markdown_table"]

PREVIEW_TIMES = (0.1, 0.2, 0.3, 0.4, 0.5)   # planned-motion preview horizons [s]
PREVIEW_SCALE = 0.5                          # [rad]


@dataclass(frozen=True)
class ObsField:
    """One observation entry: ``value / scale`` kept inside [low, high].

    ``scale_unit`` is how the docs print the scale; a field whose value is already a fraction (the bellows
    fill, relative to ``fluid_max``) has scale 1 and names what it is relative to.
    """

    name: str
    scale: float
    low: float
    high: float
    description: str
    scale_unit: str


def _preview(joint: int, h: float) -> ObsField:
    return ObsField(f"q{joint}_plan_{h:.1f}s", PREVIEW_SCALE, -10.0, 10.0,
                    f"planned q{joint}(t + h) − q{joint}(t), h = {h:.1f} s", f"{PREVIEW_SCALE} rad")


OBS_FIELDS: tuple[ObsField, ...] = (
    ObsField("bounce_dev", 1e-4, -100.0, 100.0,
             "base bounce deviation from static equilibrium y − y_s (from the ground under the base, if it moves)",
             "1e-4 m"),
    ObsField("pitch", 1e-2, -10.0, 10.0, "base pitch θ", "0.01 rad"),
    ObsField("bounce_rate", 1e-2, -100.0, 100.0, "bounce rate ẏ", "0.01 m/s"),
    ObsField("pitch_rate", 1e-1, -100.0, 100.0, "pitch rate θ̇", "0.1 rad/s"),
    ObsField("q1", math.pi, -2.0, 2.0, "main joint 1 angle q1", "π rad"),
    ObsField("q2", math.pi, -2.0, 2.0, "main joint 2 angle q2", "π rad"),
    ObsField("q1_rate", 1.0, -10.0, 10.0, "q̇1", "1 rad/s"),
    ObsField("q2_rate", 1.0, -10.0, 10.0, "q̇2", "1 rad/s"),
    ObsField("q3", 1.0, -2.0, 2.0, "compensating joint angle q3", "1 rad"),
    ObsField("q3_rate", 5.0, -20.0, 20.0, "q̇3", "5 rad/s"),
    ObsField("fluid_mass", 1.0, 0.0, 1.0, "bellows fluid mass m_f, as a fraction of fluid_max", "fluid_max (6 kg)"),
    ObsField("valve_opening", 1.0, -1.0, 1.0, "valve opening", "1"),
    ObsField("error_torque", 10.0, -50.0, 50.0, "error torque T_arms (the arms' moment on the base)", "10 N·m"),
    ObsField("arm_force", 250.0, -10.0, 10.0, "vertical arm force on the base", "250 N"),
    *(_preview(1, h) for h in PREVIEW_TIMES),
    *(_preview(2, h) for h in PREVIEW_TIMES),
)

# Optional entries after the 24 (``observe_action=True``): the controller's own last command, which a
# memoryless policy needs to act smoothly (and to imitate teachers that penalise changes of the action).
ACTION_FIELDS: tuple[ObsField, ...] = (
    ObsField("prev_torque", 1.0, -1.0, 1.0, "torque command applied in the last step, τ3/τ_max (at reset: the "
             "task's holding torque)", "τ_max"),
    ObsField("prev_valve", 1.0, -1.0, 1.0, "valve command applied in the last step (0 at reset)", "1"),
)
# Optional entries after those (``observe_commands=k``, with ``observe_action=True``): the controller's own
# last k commands as it sent them, newest first. Under an ``action_delay`` of d steps the applied action
# (entries 24, 25) is the command sent d + 1 steps ago, so a memoryless policy sees the commands still queued
# and, beside the applied action, the delay itself.
MAX_COMMANDS = 10   # (as many as the longest action_delay)


def _command_fields(k: int) -> tuple[ObsField, ObsField]:
    when = "in this step" if k == 1 else f"{k - 1} step{'s' if k > 2 else ''} before"
    return (ObsField(f"cmd_torque_{k}", 1.0, -1.0, 1.0, f"torque command sent {when}, τ3/τ_max, clipped (at "
                     "reset: the task's holding torque)", "τ_max"),
            ObsField(f"cmd_valve_{k}", 1.0, -1.0, 1.0, f"valve command sent {when}, clipped (0 at reset)", "1"))


COMMAND_FIELDS: tuple[ObsField, ...] = tuple(f for k in range(1, MAX_COMMANDS + 1) for f in _command_fields(k))


# Optional entries last of all (``observe_ground=True``): a road sensor's view of the ground under the two
# supports, x = +h1 (front) and x = -h2 (rear). A look-ahead height sensor at the front reads the road up to
# v * 0.5 s ahead; the rear's ground is the front's, (h1 + h2) / v later, so its preview is the front's
# recorded past (BalArmRough-v0's speeds give 0.8-4 s of it). Exact, as the plan is: an ideal road sensor.
def _ground_preview(where: str, h: float) -> ObsField:
    g = "g1" if where == "front" else "g2"
    return ObsField(f"ground_{where}_{h:.1f}s", 1e-3, -100.0, 100.0,
                    f"ground height ahead under the {where} support {g}(t + h) − {g}(t), h = {h:.1f} s", "1e-3 m")


GROUND_FIELDS: tuple[ObsField, ...] = (
    ObsField("ground_slope", 1e-3, -100.0, 100.0, "ground slope under the supports (g1 − g2) / (h1 + h2)",
             "1e-3 rad"),
    ObsField("ground_rate_front", 1e-2, -100.0, 100.0, "ground rate under the front support ġ1", "0.01 m/s"),
    ObsField("ground_rate_rear", 1e-2, -100.0, 100.0, "ground rate under the rear support ġ2", "0.01 m/s"),
    *(_ground_preview("front", h) for h in PREVIEW_TIMES),
    *(_ground_preview("rear", h) for h in PREVIEW_TIMES),
)
NGROUND = len(GROUND_FIELDS)   # (odd: an observation's width tells whether it has them)
ALL_FIELDS = OBS_FIELDS + ACTION_FIELDS + COMMAND_FIELDS + GROUND_FIELDS

OBS_NAMES = tuple(f.name for f in OBS_FIELDS)
OBS_INDEX = {name: i for i, name in enumerate(OBS_NAMES)}
NOBS = len(OBS_FIELDS)
NOBS_ACTION = NOBS + len(ACTION_FIELDS)   # with the action entries (observe_action=True)
NOBS_ALL = len(ALL_FIELDS)   # with every command and ground entry too (room for what the encoder can write)
ALL_SCALES = np.array([f.scale for f in ALL_FIELDS], dtype=np.float64)
ALL_LOW = np.array([f.low for f in ALL_FIELDS], dtype=np.float32)
ALL_HIGH = np.array([f.high for f in ALL_FIELDS], dtype=np.float32)
OBS_SCALES, OBS_LOW, OBS_HIGH = ALL_SCALES[:NOBS].copy(), ALL_LOW[:NOBS].copy(), ALL_HIGH[:NOBS].copy()
NPREVIEW = len(PREVIEW_TIMES)
assert NGROUND % 2 == 1 and NOBS % 2 == 0 and len(ACTION_FIELDS) % 2 == 0   # (observation_keywords)
O_GROUND_FIELD = NOBS_ALL - NGROUND   # the first ground field's index in ALL_FIELDS (its scale and bounds)


def obs_size(observe_action: bool = False, observe_commands: int = 0, observe_ground: bool = False) -> int:
    """Entries of the observation: NOBS; NOBS_ACTION with ``observe_action``; 2 more per observed command;
    NGROUND more with ``observe_ground``."""
    return (NOBS_ACTION if observe_action else NOBS) + 2 * int(observe_commands) + (NGROUND if observe_ground else 0)


def shown_fields(observe_action: bool = False, observe_commands: int = 0, observe_ground: bool = False) \
        -> tuple[ObsField, ...]:
    """The fields of an observation with these keywords, in order (the ground's come after the commands)."""
    n = obs_size(observe_action, observe_commands)
    return ALL_FIELDS[:n] + (GROUND_FIELDS if observe_ground else ())


@functools.cache
def _layout(width: int) -> tuple[tuple[ObsField, ...], np.ndarray]:
    """The fields and scales of an observation width (decode's, once per width: it runs every step);
    ValueError for a width no keywords give (not cached)."""
    fields = shown_fields(**observation_keywords(width))  # type: ignore[arg-type]
    scales = np.array([f.scale for f in fields])
    scales.flags.writeable = False   # (shared by every call)
    return fields, scales


def observation_keywords(width: int) -> dict[str, object]:
    """The env keywords whose observation has ``width`` entries ({} for NOBS); ValueError for any other width."""
    ground = (width - NOBS) % 2 == 1   # (every width without the ground's NGROUND entries is NOBS + an even number)
    rest = width - NGROUND if ground else width
    k, odd = divmod(rest - NOBS_ACTION, 2)
    if rest != NOBS and (rest < NOBS_ACTION or odd or k > MAX_COMMANDS):
        raise ValueError(f"no BalArm observation has {width} entries: {NOBS}, {NOBS_ACTION} (observe_action=True) "
                         f"or {NOBS_ACTION} + 2k (observe_commands=k, k <= {MAX_COMMANDS}), each {NGROUND} more "
                         "with observe_ground=True")
    kw: dict[str, object] = {} if rest == NOBS else {"observe_action": True, **({"observe_commands": k} if k else {})}
    return {**kw, "observe_ground": True} if ground else kw


# indices the compiled encoder writes by (one per physical reading; previews start at O_PREVIEW_Q*)
O_BOUNCE = OBS_INDEX["bounce_dev"]
O_PITCH = OBS_INDEX["pitch"]
O_BOUNCE_RATE = OBS_INDEX["bounce_rate"]
O_PITCH_RATE = OBS_INDEX["pitch_rate"]
O_Q1 = OBS_INDEX["q1"]
O_Q2 = OBS_INDEX["q2"]
O_Q1_RATE = OBS_INDEX["q1_rate"]
O_Q2_RATE = OBS_INDEX["q2_rate"]
O_Q3 = OBS_INDEX["q3"]
O_Q3_RATE = OBS_INDEX["q3_rate"]
O_FILL = OBS_INDEX["fluid_mass"]
O_OPENING = OBS_INDEX["valve_opening"]
O_T_ARMS = OBS_INDEX["error_torque"]
O_ARM_FORCE = OBS_INDEX["arm_force"]
O_PREVIEW_Q1 = OBS_INDEX[f"q1_plan_{PREVIEW_TIMES[0]:.1f}s"]
O_PREVIEW_Q2 = OBS_INDEX[f"q2_plan_{PREVIEW_TIMES[0]:.1f}s"]
O_PREV_TORQUE = NOBS          # with observe_action=True
O_PREV_VALVE = NOBS + 1
O_CMDS = NOBS_ACTION          # with observe_commands=k: (torque, valve) pairs, newest first


class Readings:
    """Physical values decoded from a batch of observations (N, NOBS): one (N,) array per field.

    Attributes are the field names (``pitch`` [rad], ``bounce_dev`` [m], ``error_torque`` [N m],
    ``fluid_mass`` [kg], ...), plus ``preview_q1`` and ``preview_q2``: the planned joint angles at
    ``t + PREVIEW_TIMES`` [rad], shape (N, len(PREVIEW_TIMES)).
    """

    # the attributes __init__ sets, for the type checker (prev_torque and prev_valve: with observe_action only)
    n: int
    bounce_dev: np.ndarray
    pitch: np.ndarray
    bounce_rate: np.ndarray
    pitch_rate: np.ndarray
    q1: np.ndarray
    q2: np.ndarray
    q1_rate: np.ndarray
    q2_rate: np.ndarray
    q3: np.ndarray
    q3_rate: np.ndarray
    fluid_mass: np.ndarray
    valve_opening: np.ndarray
    error_torque: np.ndarray
    arm_force: np.ndarray
    preview_q1: np.ndarray
    preview_q2: np.ndarray
    prev_torque: np.ndarray
    prev_valve: np.ndarray

    def __init__(self, values: dict[str, np.ndarray]) -> None:
        self.__dict__.update(values)
        self.n = len(values["pitch"])


def decode(obs: npt.ArrayLike, fluid_max: float) -> Readings:
    """Physical readings of observations of shape (NOBS,) or (N, NOBS); ``fluid_max`` [kg] of the env's params.

    Observations with the action entries (NOBS_ACTION wide, ``observe_action=True``) also give
    ``prev_torque`` and ``prev_valve``, and with ``observe_commands=k`` ``cmd_torque_1`` ... ``cmd_valve_k``;
    with ``observe_ground=True`` the ground's entries by their names (``ground_slope`` [rad], ...). The
    inverse of the encoder for every value inside its [low, high] bounds.
    """
    o = np.atleast_2d(np.asarray(obs, dtype=np.float64))
    layout = None
    if o.ndim == 2:
        try:
            layout = _layout(o.shape[1])
        except ValueError:
            layout = None
    if layout is None:
        raise ValueError(f"observation must have shape ({NOBS},) or (N, {NOBS}) (or {NOBS_ACTION} entries with "
                         f"observe_action=True, {NOBS_ACTION} + 2k with observe_commands=k, {NGROUND} more with "
                         f"observe_ground=True), got {np.shape(obs)}")
    fields, scales = layout
    phys = o * scales
    values = {f.name: phys[:, i] for i, f in enumerate(fields)}
    values["fluid_mass"] = phys[:, O_FILL] * fluid_max
    values["preview_q1"] = values["q1"][:, None] + phys[:, O_PREVIEW_Q1:O_PREVIEW_Q1 + NPREVIEW]
    values["preview_q2"] = values["q2"][:, None] + phys[:, O_PREVIEW_Q2:O_PREVIEW_Q2 + NPREVIEW]
    return Readings(values)


def _num(v: float) -> str:
    return f"{v:g}".replace("-", "−")


def markdown_table() -> str:
    """The observation table of the docs (Num | Observation | Scale | Min | Max), previews grouped per joint."""
    rows = ["| Num | Observation | Scale | Min | Max |", "|-----|-------------|-------|-----|-----|"]
    for i, f in enumerate(OBS_FIELDS[:O_PREVIEW_Q1]):
        rows.append(f"| {i} | {f.description} | {f.scale_unit} | {_num(f.low)} | {_num(f.high)} |")
    for j, start in ((1, O_PREVIEW_Q1), (2, O_PREVIEW_Q2)):
        f = OBS_FIELDS[start]
        hs = f"h = {PREVIEW_TIMES[0]:.1f} … {PREVIEW_TIMES[-1]:.1f} s"
        rows.append(f"| {start}–{start + NPREVIEW - 1} | planned q{j}(t + h) − q{j}(t), {hs} | {f.scale_unit} | "
                    f"{_num(f.low)} | {_num(f.high)} |")
    for i, f in enumerate(ACTION_FIELDS, NOBS):
        rows.append(f"| {i} | only with `observe_action=True`: {f.description} | {f.scale_unit} | {_num(f.low)} | "
                    f"{_num(f.high)} |")
    for j, f in enumerate(COMMAND_FIELDS[:2]):
        what = f.description.replace("in this step", "j − 1 steps before (j = 1: in this step)")
        rows.append(f"| {O_CMDS + j} + 2(j − 1) | only with `observe_commands=k`, j = 1 … k (k ≤ {MAX_COMMANDS}): "
                    f"{what} | {f.scale_unit} | {_num(f.low)} | {_num(f.high)} |")
    last = "n"   # (n: the entries before them, 24, 26 or 26 + 2k)
    for i, f in enumerate(GROUND_FIELDS[:3]):
        rows.append(f"| {last} + {i} | only with `observe_ground=True`, after all the others: {f.description} | "
                    f"{f.scale_unit} | {_num(f.low)} | {_num(f.high)} |")
    for j, where in ((3, "front"), (3 + NPREVIEW, "rear")):
        f = GROUND_FIELDS[j]
        hs = f"h = {PREVIEW_TIMES[0]:.1f} … {PREVIEW_TIMES[-1]:.1f} s"
        g = "g1" if where == "front" else "g2"
        rows.append(f"| {last} + {j}–{j + NPREVIEW - 1} | only with `observe_ground=True`: ground ahead under the "
                    f"{where} support {g}(t + h) − {g}(t), {hs} | {f.scale_unit} | {_num(f.low)} | {_num(f.high)} |")
    return "\n".join(rows)

"""The environments' configuration: :class:`EnvConfig` (every keyword, validated, and its compiled array) and
:class:`Task` (one episode's parameters, plan and start), shared by the single and the vector env."""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..physics import DEFAULT_DT, DEFAULT_SUBSTEP, MotionPlan, Params, paper_motion
from ..physics import kernel as K
from .condition_specs import CONDITION_SPECS
from .conditions import MAX_ACTION_DELAY as MAX_ACTION_DELAY  # (re-exported: the conditions' one home is .conditions)
from .conditions import N_SENSORS as N_SENSORS
from .conditions import SENSOR_NAMES as SENSOR_NAMES
from .conditions import Levels, _nonneg
from .observation import (
    MAX_COMMANDS,
    PREVIEW_TIMES,
    obs_size,
)

Array = K.Array

# the sensor entries of the observation (0..N_SENSORS-1): what sensor_noise and sensor_bias act on. The
# planned-motion previews after them are a plan, not a measurement, and the action entries the agent's own command.
# (MAX_ACTION_DELAY, the delay queue's slots, and every condition's range and checks: the conditions' table,
# .condition_specs.CONDITION_SPECS)

# compiled config array layout
_C_PS, _C_YS, _C_WP, _C_WB, _C_WT, _C_WV, _C_PLIM, _C_FPEN, _C_BCAP = range(9)   # (_C_BCAP: (cap/y_scale)², inf)
_C_PREV = 9  # then len(PREVIEW_TIMES) horizons
_C_NCMD = _C_PREV + len(PREVIEW_TIMES)   # observe_commands
_C_GROUND = _C_NCMD + 1   # observe_ground: where the ground's entries start (0: not observed)
_C_RLOG = _C_GROUND + 1   # reward_log_scale (0: the step's cost is paid as it is)
NC = _C_RLOG + 1   # (the real conditions' levels are per row: BatchEngine's R_* slots)


def _positive(name: str, v: object) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


def _failure_horizon(h: object) -> int:
    """failure_horizon as an int; ValueError naming the keyword for a bad one."""
    if isinstance(h, (bool, np.bool_)) or not isinstance(h, (int, np.integer)) or not 0 <= h <= 10**7:
        raise ValueError(f"failure_horizon must be a whole number of control steps from 0 to 10**7 (the v1 ids "
                         f"use their time limit, 1000), got {h!r}")
    return int(h)


def _observed_commands(k: object, observe_action: bool) -> int:
    """observe_commands as an int; ValueError naming the keyword (and the fix) for a bad one."""
    if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)) or not 0 <= k <= MAX_COMMANDS:
        raise ValueError(f"observe_commands must be a whole number of commands from 0 to {MAX_COMMANDS}, got {k!r}")
    if k and not observe_action:
        raise ValueError(f"observe_commands={k} needs observe_action=True (the command entries follow the "
                         "applied action's); set observe_action=True")
    return int(k)


# the keywords that change only the reward (not the plant, the observation or when an episode ends): what a
# learner may shape its reward with while its scores stay the id's own (agents' balarm curves strips them)
REWARD_KEYWORDS = frozenset({"pitch_weight", "bounce_weight", "torque_weight", "valve_weight", "pitch_scale",
                             "bounce_scale", "failure_penalty", "failure_horizon", "bounce_cap", "reward_log_scale"})


@dataclass(frozen=True)
class EnvConfig:
    """Validated keyword arguments shared by all BalArm environments (see the env docstrings)."""

    params: Params = field(default_factory=Params)
    valve_mode: str = "proportional"
    pitch_weight: float = 1.0
    bounce_weight: float = 0.1
    torque_weight: float = 0.01
    valve_weight: float = 0.01
    pitch_scale: float = 2e-3
    bounce_scale: float = 2e-5
    pitch_limit: float = 0.05
    failure_penalty: float = 100.0
    failure_horizon: int = 0
    bounce_cap: float | None = None
    reward_log_scale: float = 0.0
    substep: float = DEFAULT_SUBSTEP
    observe_action: bool = False
    observe_commands: int = 0
    observe_ground: bool = False
    # real conditions (all off by default: then the transitions are today's, bit for bit): one field per entry
    # of condition_specs.CONDITION_SPECS, in its order, with its annotation and off value (checked by
    # tests/test_condition_specs.py); their checks, docs and draws come from the table
    sensor_noise: float | dict[str, float] = 0.0
    sensor_bias: float | dict[str, float] = 0.0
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
    random_streams: str = "shared"
    split_bump_edges: bool = False

    @classmethod
    def from_kwargs(cls, env_name: str, kwargs: dict[str, Any]) -> EnvConfig:
        """The config of an env's keyword arguments; an unknown name is a TypeError listing the valid ones."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(kwargs) - set(names))
        if unknown:
            # Python's own wording ("got an unexpected keyword argument 'x'"), which clients match on
            # (torchrl retries without 'frameskip' when it reads it), followed by the valid names
            what = (f"an unexpected keyword argument {unknown[0]!r}" if len(unknown) == 1 else
                    "unexpected keyword arguments " + ", ".join(repr(u) for u in unknown))
            raise TypeError(f"{env_name}.__init__() got {what}; valid keywords: {['render_mode', *names]}")
        return cls(**kwargs)

    def __post_init__(self) -> None:
        if isinstance(self.params, dict):
            object.__setattr__(self, "params", Params().replace(**self.params))
        if not isinstance(self.params, Params):
            raise TypeError(f"params must be a Params or a dict of Params fields, got {type(self.params).__name__}")
        if self.valve_mode not in ("proportional", "bang_bang"):
            raise ValueError(f"valve_mode must be 'proportional' or 'bang_bang', got {self.valve_mode!r}")
        if self.params.valve_mode != self.valve_mode:
            object.__setattr__(self, "params", self.params.replace(valve_mode=self.valve_mode))
        for name in ("pitch_weight", "bounce_weight", "torque_weight", "valve_weight", "failure_penalty"):
            _nonneg(name, getattr(self, name))
        _nonneg("reward_log_scale", self.reward_log_scale)
        object.__setattr__(self, "reward_log_scale", float(self.reward_log_scale))
        for name in ("pitch_scale", "bounce_scale", "pitch_limit", "substep"):
            _positive(name, getattr(self, name))
        self._check_version_keywords()
        if not isinstance(self.observe_action, (bool, np.bool_)):
            raise TypeError(f"observe_action must be True or False, got {self.observe_action!r}")
        object.__setattr__(self, "observe_commands", _observed_commands(self.observe_commands, self.observe_action))
        if not isinstance(self.observe_ground, (bool, np.bool_)):
            raise TypeError(f"observe_ground must be True or False, got {self.observe_ground!r}")
        object.__setattr__(self, "observe_ground", bool(self.observe_ground))
        n = round(DEFAULT_DT / self.substep)
        if n < 1 or abs(n * self.substep - DEFAULT_DT) > 1e-9 * DEFAULT_DT:
            raise ValueError(f"substep={self.substep} must divide the {DEFAULT_DT} s control period exactly")
        self._check_conditions()

    def _check_conditions(self) -> None:
        """The real conditions' keywords, each by its entry of the table (condition_specs.CONDITION_SPECS): its
        check (inside its range: the value kept), then its rule with the keywords before it."""
        given = {spec.name: getattr(self, spec.name) for spec in CONDITION_SPECS}
        for spec in CONDITION_SPECS:
            object.__setattr__(self, spec.name, spec.check(spec.name, given[spec.name]))
            if spec.rule is not None:
                spec.rule(given, self)

    def _check_version_keywords(self) -> None:
        """The keywords by which the v1 ids differ from v0: failure_horizon, bounce_cap, random_streams,
        split_bump_edges."""
        if not isinstance(self.split_bump_edges, (bool, np.bool_)):
            raise TypeError(f"split_bump_edges must be True (the v1 ids: a substep split where a support meets or "
                            f"leaves a bump) or False, got {self.split_bump_edges!r}")
        object.__setattr__(self, "split_bump_edges", bool(self.split_bump_edges))
        object.__setattr__(self, "failure_horizon", _failure_horizon(self.failure_horizon))
        if self.bounce_cap is not None:
            _positive("bounce_cap", self.bounce_cap)
            object.__setattr__(self, "bounce_cap", float(self.bounce_cap))
        if self.random_streams not in ("shared", "per_condition"):
            raise ValueError(f"random_streams must be 'per_condition' (each condition its own random stream: the "
                             f"v1 ids) or 'shared' (one stream: the v0 ids' draws), got {self.random_streams!r}")

    @property
    def step_cost_bound(self) -> float:
        """The most a step can cost while the pitch stays within ``pitch_limit``:
        ``pitch_weight·(pitch_limit/pitch_scale)² + bounce_weight·(bounce_cap/bounce_scale)² + torque_weight +
        valve_weight`` (6875.02 with the v1 ids' defaults). Without a ``bounce_cap`` (v0) the bounce term has
        no bound and is left out."""
        bounce = 0.0 if self.bounce_cap is None else self.bounce_weight * (self.bounce_cap / self.bounce_scale) ** 2
        return (self.pitch_weight * (self.pitch_limit / self.pitch_scale) ** 2 + bounce + self.torque_weight
                + self.valve_weight)

    def paid(self, cost: float) -> float:
        """What a step of cost ``cost`` (its pitch, bounce, torque and valve terms) pays: ``cost`` itself, or
        with ``reward_log_scale`` c > 0, ``c·ln(1 + cost/c)`` (the same for a cost much below c, growing only
        logarithmically above it; increasing, so it orders steps as ``cost`` does)."""
        c = self.reward_log_scale
        return cost if c == 0.0 else c * math.log1p(cost / c)

    @property
    def failure_cost(self) -> float:
        """What a failure costs on the step that ends the episode: ``failure_penalty`` plus ``failure_horizon``
        steps at :attr:`step_cost_bound` (as paid: :meth:`paid`). With ``failure_horizon`` at least the
        episode's length (the v1 ids: 1000, their time limit, and ``bounce_cap``) a failed episode returns less
        than ``-failure_horizon·paid(step_cost_bound)``, which every surviving episode's return stays above."""
        return self.failure_penalty + self.failure_horizon * self.paid(self.step_cost_bound)

    @property
    def n_substeps(self) -> int:
        return round(DEFAULT_DT / self.substep)

    @functools.cached_property   # (it writes the instance's __dict__, which a frozen dataclass allows)
    def levels(self) -> Levels:
        """The real conditions these keywords set, as one episode's :class:`~.conditions.Levels`."""
        kw = {spec.name: spec.level_of(getattr(self, spec.name)) for spec in CONDITION_SPECS}
        return Levels(**kw)

    @property
    def noisy(self) -> bool:
        """True if any sensor noise or bias is set."""
        return bool(any(self.levels.sensor_noise) or any(self.levels.sensor_bias))

    def to_array(self) -> np.ndarray:
        a = np.zeros(NC)
        a[_C_PS], a[_C_YS] = self.pitch_scale, self.bounce_scale
        a[_C_WP], a[_C_WB], a[_C_WT], a[_C_WV] = (self.pitch_weight, self.bounce_weight, self.torque_weight,
                                                  self.valve_weight)
        a[_C_PLIM], a[_C_FPEN] = self.pitch_limit, self.failure_cost
        a[_C_BCAP] = math.inf if self.bounce_cap is None else (self.bounce_cap / self.bounce_scale) ** 2
        a[_C_PREV:_C_PREV + len(PREVIEW_TIMES)] = PREVIEW_TIMES
        a[_C_NCMD] = self.observe_commands
        a[_C_GROUND] = obs_size(self.observe_action, self.observe_commands) if self.observe_ground else 0
        a[_C_RLOG] = self.reward_log_scale
        return a

    @property
    def obs_size(self) -> int:
        """The observation's entries under these keywords."""
        return obs_size(self.observe_action, self.observe_commands, self.observe_ground)

    def replace(self, **kw: Any) -> EnvConfig:
        return dataclasses.replace(self, **kw)


def episode_seed(levels: Levels, rng: np.random.Generator) -> int:
    """The seed of an episode's random conditions (sensor noise and bias, road, bump, pushes), drawn from the
    env's generator right after the task (and, in ``BalArmRough-v0``, its levels): the single env's
    np_random, the vector env's row generator, so they agree. With none of them on: 0, and nothing is drawn
    (the generator's stream, and so every task, is the ideal plant's)."""
    return int(rng.integers(2**53)) if levels.random else 0



@dataclass(frozen=True)
class Task:
    """One episode's task: physics parameters, main-arm plan, compensating-arm start and bellows fill."""

    params: Params
    plan: MotionPlan = field(default_factory=paper_motion)
    q3_start: float = 0.0
    fluid_start: float = 5.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.fluid_start <= self.params.fluid_max:
            raise ValueError(f"fluid_start must lie in [0, {self.params.fluid_max}] kg, got {self.fluid_start}")
        if not self.params.q3_min <= self.q3_start <= self.params.q3_max:
            raise ValueError(f"q3_start must lie in the joint's travel [{self.params.q3_min:.3f}, "
                             f"{self.params.q3_max:.3f}] rad, got {self.q3_start}")



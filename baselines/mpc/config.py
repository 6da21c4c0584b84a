"""The MPCs' settings: one frozen, validated dataclass per controller, and the cost array they make.

:class:`MPCConfig` holds what both MPCs take as keywords (``make_controller("mpc-oracle", env, horizon=50)``);
:class:`SensorMPCConfig` adds the estimator's gain and the noise filter's switch of ``mpc``, and
:class:`OracleMPCConfig` the switches of what ``mpc-oracle`` knows ahead (a push, the road). Construction
validates every field and raises a one-line ``ValueError`` naming it (as :class:`balarm_env.envs.EnvConfig`
does); an unknown keyword is a ``TypeError`` listing the valid ones (:meth:`MPCConfig.from_kwargs`);
:meth:`MPCConfig.replace` derives a variant, validated again.

The stage cost's weights and scales default to ``None``: the bound env's (its ``EnvConfig``; the
defaults of ``EnvConfig`` until an env is bound). :meth:`MPCConfig.cost_array` resolves them and lays
everything the compiled solver needs into its float64 array (layout: :mod:`baselines.mpc.solver`).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from balarm_env.envs import EnvConfig
from balarm_env.physics import Params, Simulator, paper_motion
from balarm_env.physics import kernel as K

from . import solver as S

__all__ = ["MPCConfig", "OracleMPCConfig", "SensorMPCConfig", "REWARD_KEYS", "base_frequencies"]

# the stage cost's weights and scales that default to the bound env's reward (EnvConfig's fields)
REWARD_KEYS = ("pitch_weight", "bounce_weight", "torque_weight", "valve_weight", "pitch_scale", "bounce_scale")
_COUNTS = ("horizon", "iterations", "reset_iterations")   # whole numbers; the horizon > 0, the others >= 0
_SCALES = ("pitch_scale", "bounce_scale")                 # > 0; every other number is a weight (>= 0)
_SWITCHES = ("delay_compensation", "noise_filter", "push_preview", "road_preview")   # True or False


@dataclass(frozen=True)
class MPCConfig:
    """Validated settings of the MPCs (``mpc`` and ``mpc-oracle``); the keywords of ``make_controller``."""

    horizon: int = 100              # MPC steps of one control period (10 ms)
    iterations: int = 1             # iLQR iterations per control step
    reset_iterations: int = 30      # at the first step of an episode
    pitch_weight: float | None = None   # None: the bound env's reward weights and scales
    bounce_weight: float | None = None
    torque_weight: float | None = None
    valve_weight: float | None = None
    pitch_scale: float | None = None
    bounce_scale: float | None = None
    terminal_weight: float = 50.0   # x the stage weights of pitch and bounce (and their rates, at their frequencies)
    q3_rate_weight: float = 10.0    # terminal cost per (rad/s)² of the compensating joint's rate
    action_rate_weight: float = 1.0   # cost per squared change of a normalised action from one step to the next
    q3_home_weight: float = 200.0   # terminal cost per rad² of the compensating joint away from its start angle
    delay_compensation: bool = True   # with an action_delay: solve from the state predicted through the queue

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def defaults(cls) -> dict[str, Any]:
        """{field: default} (what ``MPC_DEFAULTS`` was)."""
        return {f.name: f.default for f in dataclasses.fields(cls)}

    @classmethod
    def from_kwargs(cls, kwargs: dict[str, Any], owner: str | None = None) -> MPCConfig:
        """The config of a controller's keywords; an unknown one is a TypeError listing the valid ones."""
        unknown = sorted(set(kwargs) - set(cls.names()))
        if unknown:
            raise TypeError(f"{owner or cls.__name__} has no option(s) {unknown}; valid options: "
                            f"{sorted(cls.names())}")
        return cls(**kwargs)

    def __post_init__(self) -> None:
        for k in self.names():
            v = getattr(self, k)
            if v is None and k in REWARD_KEYS:
                continue
            if k in _SWITCHES:
                if not isinstance(v, (bool, np.bool_)):
                    raise ValueError(f"MPC {k} must be True or False, got {v!r}")
                object.__setattr__(self, k, bool(v))
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError(f"MPC {k} must be a real number, got {v!r}")
            if not math.isfinite(float(v)):
                raise ValueError(f"MPC {k} must be finite, got {v!r}")
            if k in _COUNTS:
                if float(v) != int(v):
                    raise ValueError(f"MPC {k} must be an integer, got {v!r}")
                if k == "horizon" and v <= 0:
                    raise ValueError(f"MPC horizon must be > 0 steps, got {v!r}")
                if v < 0:
                    raise ValueError(f"MPC {k} must be >= 0, got {v!r}")
                object.__setattr__(self, k, int(v))
            elif k in _SCALES:
                if v <= 0:
                    raise ValueError(f"MPC {k} must be > 0, got {v!r}")
                object.__setattr__(self, k, float(v))
            else:
                if v < 0:
                    raise ValueError(f"MPC {k} must be >= 0 (a weight), got {v!r}")
                object.__setattr__(self, k, float(v))

    def replace(self, **kw: Any) -> MPCConfig:
        unknown = sorted(set(kw) - set(self.names()))
        if unknown:
            raise TypeError(f"{type(self).__name__} has no option(s) {unknown}; valid options: "
                            f"{sorted(self.names())}")
        return dataclasses.replace(self, **kw)

    def stage_weights(self, env_config: EnvConfig) -> dict[str, float]:
        """The stage cost's weights and scales: this config's where given, else the env's reward's."""
        return {k: float(getattr(env_config, k) if getattr(self, k) is None else getattr(self, k))
                for k in REWARD_KEYS}

    def cost_array(self, env_config: EnvConfig, action_dim: int, frequencies: tuple[float, float], y_ref: float,
                   u_prev: Sequence[float] | np.ndarray = (0.0, 0.0), q3_home: float = 0.0) -> np.ndarray:
        """The solver's float64 config array (layout ``solver.G_*``).

        ``env_config``: the reward whose weights and scales fill the stage weights left None;
        ``action_dim``: 1 (no valve: its box is [0, 0]) or 2; ``frequencies``: the base's pitch and bounce
        angular frequencies [rad/s] (:func:`base_frequencies`); ``y_ref``: the model's static bounce [m];
        ``u_prev``: the action applied before the first step; ``q3_home``: the compensating joint's home [rad].
        """
        w = self.stage_weights(env_config)
        g = np.zeros(S.NG)
        g[S.G_WP], g[S.G_WB], g[S.G_WT], g[S.G_WV] = (w["pitch_weight"], w["bounce_weight"], w["torque_weight"],
                                                      w["valve_weight"])
        g[S.G_PS], g[S.G_YS] = w["pitch_scale"], w["bounce_scale"]
        g[S.G_YREF] = y_ref
        g[S.G_TERM] = self.terminal_weight
        g[S.G_Q3R] = self.q3_rate_weight
        g[S.G_LO1], g[S.G_HI1] = (-1.0, 1.0) if action_dim == 2 else (0.0, 0.0)
        g[S.G_MUMIN], g[S.G_MUMAX] = 1e-6, 1e6
        g[S.G_WR] = self.action_rate_weight
        g[S.G_UP0], g[S.G_UP1] = u_prev
        g[S.G_Q3W], g[S.G_Q3H] = self.q3_home_weight, q3_home
        g[S.G_WPIT], g[S.G_WBOU] = frequencies
        g[S.G_NSUB] = 1   # one RK4 step per control period (the env's substeps: ``limit``)
        return g


@dataclass(frozen=True)
class OracleMPCConfig(MPCConfig):
    """:class:`MPCConfig` plus what only ``mpc-oracle`` can be told to forget."""

    push_preview: bool = True       # its rollouts see the push pulse acting now, to its end (False: no pulse;
                                    # the true state still carries what the pulse has done so far)
    road_preview: bool = True       # its rollouts see the road ahead (False: the ground held where it is now,
                                    # still, under each support)


@dataclass(frozen=True)
class SensorMPCConfig(MPCConfig):
    """:class:`MPCConfig` plus the estimator of ``mpc`` (the MPC from the observation only)."""

    estimator_gain: float = 0.1     # low-pass gain of the springs' and bounce offset's Gauss-Newton steps
    noise_filter: bool = True       # with sensor noise: the fixed-gain predictor-corrector on the measured state


@functools.lru_cache(maxsize=16)
def base_frequencies(params: Params | None = None) -> tuple[float, float]:
    """The base's pitch and bounce angular frequencies [rad/s], from the linear model.

    The kernel's dynamics (:meth:`Simulator.derivative`) linearised by central differences about the static
    equilibrium of the paper's start (q3 = 0, 5 kg in the bellows, the compensating torque held); its two
    oscillating modes are pitch and bounce (2.2737 and 8.1696 Hz for the nominal parameters, docs/model.md,
    "What the tests prove"). They only normalise the terminal cost's
    rate terms, so they are rounded to 0.01 Hz (2.27 and 8.17 Hz, as the MPC has always used them): the
    cost does not move with the last digits of the linearisation.
    """
    params = Params() if params is None else params
    sim = Simulator(params)
    eq = sim.reset(paper_motion(), q3=0.0, fluid_mass=5.0)
    x0 = sim.state.copy()
    A = np.empty((K.NX, K.NX))
    for j in range(K.NX):
        h = 1e-6 * max(1.0, abs(x0[j]))
        xp, xm = x0.copy(), x0.copy()
        xp[j] += h
        xm[j] -= h
        A[:, j] = (sim.derivative(0.0, xp, eq.tau3) - sim.derivative(0.0, xm, eq.tau3)) / (2 * h)
    lam = np.linalg.eigvals(A)
    hz = sorted(float(v.imag) / (2 * math.pi) for v in lam if v.imag > 1.0)
    if len(hz) != 2:
        raise ValueError(f"the linear model of these parameters has {len(hz)} oscillating modes, not the base's "
                         "pitch and bounce")
    pitch_hz, bounce_hz = (round(f, 2) for f in hz)
    return 2 * math.pi * pitch_hz, 2 * math.pi * bounce_hz

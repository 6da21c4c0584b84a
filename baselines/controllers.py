"""Classical controllers for the BalArm environments.

Every controller answers stable-baselines3's call
``predict(observation, state=None, episode_start=None, deterministic=True) -> (action, state)``,
on one observation (shape (24,)) or a batch (shape (N, 24)), so one evaluation harness scores classical
and learned policies alike. They act on the observation only, as a real controller acts on its sensors;
``state`` carries what a controller remembers (its integrators, the start angle), one row per env.

Gains may be scalars or arrays of one value per env (the tuning sweep runs many gain sets in one batch).
Each controller's gains and their defaults are a frozen dataclass (:class:`PassiveGains`,
:class:`PIFixedGains`, ...: its ``gains_class``); ``Controller.defaults`` is their read-only mapping.
The gravity feed-forward of the compensating joint and the model-based controller's static moments come
from :mod:`balarm_env.physics` (the same kernel the environment runs), on the nominal parameters.
"""
from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar, TypeAlias, TypedDict

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium.vector import VectorEnv

from balarm_env.envs import EnvConfig
from balarm_env.envs.observation import PREVIEW_TIMES, Readings, decode
from balarm_env.physics import DEFAULT_DT as DT
from balarm_env.physics import Params
from balarm_env.physics import kernel as K

__all__ = ["Controller", "Passive", "PIFixed", "PIHydraulic", "PIHydraulicFiltered", "ModelBased",
           "Gains", "PassiveGains", "PIFixedGains", "PIHydraulicGains", "PIHydraulicFilteredGains",
           "ModelBasedGains", "EnvLike", "action_dim_of", "lowpass_coefficients", "lowpass"]

_REWARD = EnvConfig()   # the env's default reward weights and scales

# what a controller's action dimension is read from: an env id, an env, a vector env or an action space
EnvLike: TypeAlias = "str | gym.Env[Any, Any] | VectorEnv[Any, Any, Any] | gym.Space[Any]"
# the filter's (b0, b1, b2, a1, a2): arrays of one value per env, or scalars (numpy's float64)
LowpassCoeffs: TypeAlias = "tuple[np.ndarray, ...]"


# ---- the gains: one frozen dataclass per controller (its fields and their defaults) ----

@dataclass(frozen=True)
class Gains:
    """A controller's gains, frozen: one field per gain, its default the controller's (base class: none).

    A controller names its class in ``gains_class``; its ``defaults`` (what the tuned gains of
    ``make_controller`` and the controller's keywords override) is the read-only mapping that
    :meth:`defaults` returns, so neither can be changed in place. The controller itself takes each gain as
    a number or an array of one value per env and validates it (:class:`Controller`)."""

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def defaults(cls) -> Mapping[str, float]:
        """{gain: default} in the fields' order, read-only (a ``types.MappingProxyType``)."""
        return MappingProxyType(dataclasses.asdict(cls()))


@dataclass(frozen=True)
class PassiveGains(Gains):
    """:class:`Passive`: the inner loop's PD on q3 (plus the gravity feed-forward)."""

    kp: float = 400.0    # [N m/rad]
    kd: float = 40.0     # [N m s/rad]


@dataclass(frozen=True)
class PIFixedGains(PassiveGains):
    """:class:`PIFixed`: the inner loop's and the PI's on the error torque."""

    kp_t: float = 0.01   # [rad/(N m)]
    ki_t: float = 0.02   # [rad/(N m s)]


@dataclass(frozen=True)
class PIHydraulicGains(PIFixedGains):
    """:class:`PIHydraulic`: the PI's and the valve logic's deadband."""

    deadband: float = 0.5   # [N m]


@dataclass(frozen=True)
class PIHydraulicFilteredGains(PIHydraulicGains):
    """:class:`PIHydraulicFiltered`: :class:`PIHydraulic`'s and the valve logic's low-pass cutoff."""

    cutoff_hz: float = 0.5   # [Hz]


@dataclass(frozen=True)
class ModelBasedGains(Gains):
    """:class:`ModelBased`: its preview lead, LQR weights, feed-forward gain and reference rates."""

    lead: float = 0.2                              # [s]
    q3_weight: float = 1.0
    fluid_weight: float = 1.0
    torque_weight: float = _REWARD.torque_weight   # the reward's
    valve_weight: float = _REWARD.valve_weight     # the reward's
    rate_weight: float = 0.0
    ff_gain: float = 1.0
    relin_steps: float = 50.0                      # control steps between relinearisations
    max_rate: float = 100.0                        # [rad/s]
    fill_rate: float = 0.8                         # x the pumps' flow


@functools.cache
def _action_space_of_id(env_id: str) -> gym.Space[Any]:
    """For callers that hold only an id: one env is made (once per id) to read its space. A caller that
    holds an env, a vector env or a space passes that instead (ResidualVecEnv passes its venv's)."""
    e = gym.make(env_id)
    space = e.action_space
    e.close()
    return space


def action_dim_of(env: EnvLike) -> int:
    """The action dimension of an env id, an env or an action space (1: fixed mass, 2: with valves)."""
    space: object   # a space, or what an env-like object without one is (the error message shows it)
    if isinstance(env, str):
        import balarm_env  # noqa: F401  (registers the ids)
        space = _action_space_of_id(env)
    else:
        space = getattr(env, "single_action_space", None) or getattr(env, "action_space", env)
    shape = getattr(space, "shape", None)
    if shape is None or len(shape) != 1 or shape[0] not in (1, 2):
        raise ValueError(f"a BalArm controller needs an action space of shape (1,) or (2,), got {space!r}")
    return int(shape[0])


def static_loads(params_array: np.ndarray, theta: float | np.ndarray, q1: Sequence[float] | np.ndarray,
                 q2: Sequence[float] | np.ndarray, q3: Sequence[float] | np.ndarray,
                 fluid: float | np.ndarray) -> np.ndarray:
    """(N, kernel.NST) statics rows from the physics kernel (columns ``ST_*``: T_main, T_comp, the
    compensating arm's gravity torque, the servo torques, ...), the base at rest at pitch ``theta``."""
    n = len(q3)
    Q = np.zeros((n, 5))
    Q[:, 1] = theta
    Q[:, 2] = q1
    Q[:, 3] = q2
    Q[:, 4] = q3
    out = np.empty((n, K.NST))
    K.statics(Q, np.ascontiguousarray(np.broadcast_to(fluid, (n,)), dtype=np.float64), params_array, out)
    return out


class Controller:
    """Base class: batching, state handling, gains and the action format.

    A subclass declares its gains as ``gains_class`` (a frozen :class:`Gains` dataclass); ``defaults``, the
    gains' read-only {name: default} that ``__init__`` checks the keywords against, follows it."""

    name = "controller"
    gains_class: ClassVar[type[Gains]] = Gains
    defaults: ClassVar[Mapping[str, Any]] = Gains.defaults()
    state_size = 1

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "gains_class" in vars(cls):   # it declares its gains: its defaults are theirs
            cls.defaults = cls.gains_class.defaults()

    def __init__(self, action_dim: int = 2, params: Params | None = None, **gains: npt.ArrayLike) -> None:
        if action_dim not in (1, 2):
            raise ValueError(f"action_dim must be 1 (fixed mass) or 2, got {action_dim}")
        who = f"controller {self.name!r} ({type(self).__name__})"
        unknown = sorted(set(gains) - set(self.defaults))
        if unknown:
            raise TypeError(f"{who} has no gain(s) {unknown}; its gains: {', '.join(sorted(self.defaults))}")
        self.action_dim = action_dim
        self.params = Params() if params is None else params
        self._p = self.params.to_array()
        self.gains: dict[str, np.ndarray] = {}
        for k, v in {**self.defaults, **gains}.items():
            if isinstance(v, (bool, np.bool_)):
                raise ValueError(f"gain {k} of {who} must be a number, got {v!r}")
            try:
                a = np.asarray(v, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"gain {k} of {who} must be a number (or an array of numbers), got {v!r}") from None
            if not np.isfinite(a).all():
                raise ValueError(f"gain {k} of {who} must be finite, got {v!r}")
            self.gains[k] = a

    def g(self, name: str, n: int) -> np.ndarray:
        return np.broadcast_to(self.gains[name], (n,))

    def initial_state(self, r: Readings) -> np.ndarray:
        return np.zeros((r.n, self.state_size))

    def predict(self, observation: npt.ArrayLike, state: npt.ArrayLike | None = None,
                episode_start: npt.ArrayLike | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, np.ndarray]:
        single = np.ndim(observation) == 1
        r = decode(observation, self.params.fluid_max)
        fresh = self.initial_state(r)
        if state is None:
            s = fresh
        else:
            s = np.array(state, dtype=np.float64).reshape(fresh.shape)
            if episode_start is not None:
                starts = np.asarray(episode_start, dtype=bool).reshape(-1)
                s[starts] = fresh[starts]
        tau, valve, s = self._act(r, s)
        act = np.empty((len(tau), self.action_dim), dtype=np.float32)
        act[:, 0] = np.clip(tau / self.params.tau_max, -1.0, 1.0)
        if self.action_dim == 2:
            act[:, 1] = np.clip(valve, -1.0, 1.0)
        return (act[0] if single else act), s

    def _hold(self, r: Readings, q3_ref: np.ndarray, n: int) -> np.ndarray:
        """Inner loop: PD on q3 plus the gravity feed-forward of the compensating arm [N m]."""
        grav = static_loads(self._p, r.pitch, r.q1, r.q2, r.q3, r.fluid_mass)[:, K.ST_HOLD]
        return grav + self.g("kp", n) * (q3_ref - r.q3) - self.g("kd", n) * r.q3_rate

    def _act(self, r: Readings, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(torque [N m], valve command, new state) for the readings ``r`` and the state rows."""
        raise NotImplementedError


class Passive(Controller):
    """Holds the compensating arm at its start angle (PD + gravity feed-forward); valves closed."""

    name = "passive"
    gains_class = PassiveGains

    def initial_state(self, r: Readings) -> np.ndarray:
        return r.q3[:, None].copy()

    def _act(self, r: Readings, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = r.n
        return self._hold(r, state[:, 0], n), np.zeros(n), state


class PIFixed(Controller):
    """The paper's PI on the error torque, driving the compensating arm; valves closed.

    The PI turns the error torque e = T_arms into the compensating arm's angle set point,
    ``q3_ref = q3_start - (k_p e + k_i ∫e dt)`` (turning q3 up raises T_comp in the working range), and an
    inner PD + gravity feed-forward loop tracks it. The integrator is clamped so q3_ref stays in the
    joint's travel (anti-windup).
    """

    name = "pi-fixed"
    gains_class = PIFixedGains
    state_size = 2  # [q3_start, integral of e]

    def initial_state(self, r: Readings) -> np.ndarray:
        s = np.zeros((r.n, self.state_size))
        s[:, 0] = r.q3
        return s

    def _pi(self, r: Readings, state: np.ndarray) -> np.ndarray:
        n = r.n
        e = r.error_torque
        ki = self.g("ki_t", n)
        state[:, 1] += e * DT
        lo, hi = self.params.q3_min + 0.05, self.params.q3_max - 0.05
        # anti-windup: keep the integral's share of the set point inside the travel
        with np.errstate(divide="ignore", invalid="ignore"):
            i_lo = np.where(ki > 0, (state[:, 0] - hi) / ki, -np.inf)
            i_hi = np.where(ki > 0, (state[:, 0] - lo) / ki, np.inf)
        state[:, 1] = np.clip(state[:, 1], i_lo, i_hi)
        q3_ref = np.clip(state[:, 0] - (self.g("kp_t", n) * e + ki * state[:, 1]), lo, hi)
        return self._hold(r, q3_ref, n)

    def _act(self, r: Readings, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._pi(r, state), np.zeros(r.n), state


class PIHydraulic(PIFixed):
    """The paper's PI plus its hydraulic logic (Figs. 7-9).

    The error torque is compared with a set point of zero. "Detect decrease" (e below -deadband and not
    rising) opens the charge valve, "detect increase" (e above +deadband and not falling) opens the
    discharge valve; otherwise both are closed. Charging raises T_comp (the bellows hangs on the far side of
    the base COM), so a negative error torque calls for fluid. Commands are full on or off, as the paper's
    direction control valves.
    """

    name = "pi-hydraulic"
    gains_class = PIHydraulicGains
    state_size = 3  # [q3_start, integral of e, previous e]

    def initial_state(self, r: Readings) -> np.ndarray:
        s = super().initial_state(r)
        s[:, 2] = r.error_torque
        return s

    def _act(self, r: Readings, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = r.n
        e = r.error_torque
        prev = state[:, 2].copy()
        tau = self._pi(r, state)
        valve = detect_valves(e, prev, self.g("deadband", n))
        state[:, 2] = e
        return tau, valve, state


def detect_valves(e: np.ndarray, prev: np.ndarray, deadband: np.ndarray) -> np.ndarray:
    """The paper's hydraulic logic (Figs. 7-9): +1 charge when e < -deadband and not rising, -1 discharge
    when e > +deadband and not falling, 0 otherwise."""
    return np.where((e < -deadband) & (e <= prev), 1.0, np.where((e > deadband) & (e >= prev), -1.0, 0.0))


def lowpass_coefficients(cutoff_hz: npt.ArrayLike, dt: float = DT) -> LowpassCoeffs:
    """(b0, b1, b2, a1, a2) of a second-order Butterworth low-pass (bilinear transform, pre-warped)."""
    k = np.tan(np.pi * np.asarray(cutoff_hz, dtype=float) * dt)
    norm = 1.0 / (1.0 + np.sqrt(2.0) * k + k * k)
    b0 = k * k * norm
    return b0, 2.0 * b0, b0, 2.0 * (k * k - 1.0) * norm, (1.0 - np.sqrt(2.0) * k + k * k) * norm


def lowpass_rest(x0: float | np.ndarray, coeffs: LowpassCoeffs) -> tuple[np.ndarray, np.ndarray]:
    """The filter's two states (transposed direct form II) at rest on a constant input ``x0``."""
    _b0, b1, b2, a1, a2 = coeffs
    z2 = (b2 - a2) * x0
    return (b1 - a1) * x0 + z2, z2


def lowpass_step(x: float | np.ndarray, z1: float | np.ndarray, z2: float | np.ndarray,
                coeffs: LowpassCoeffs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One sample of the filter: (output, new z1, new z2)."""
    b0, b1, b2, a1, a2 = coeffs
    y = b0 * x + z1
    return y, b1 * x - a1 * y + z2, b2 * x - a2 * y


def lowpass(signal: npt.ArrayLike, cutoff_hz: float, dt: float = DT) -> np.ndarray:
    """A whole signal through the filter of :class:`PIHydraulicFiltered`, starting at rest on its first
    sample."""
    x = np.asarray(signal, dtype=float)
    c = lowpass_coefficients(cutoff_hz, dt)
    z1, z2 = lowpass_rest(x[0], c)
    out = np.empty_like(x)
    for i, xi in enumerate(x):
        out[i], z1, z2 = lowpass_step(xi, z1, z2, c)
    return out


class PIHydraulicFiltered(PIHydraulic):
    """The paper's PI and valve logic, with the valve logic fed a low-passed error torque (not the paper's).

    The PI is :class:`PIFixed`'s, on the raw error torque, unchanged. Only the hydraulic logic differs: it
    sees the error torque through a second-order Butterworth low-pass at ``cutoff_hz`` (default 0.5 Hz),
    below the pitch oscillation that T_arms contains (T_arms = I_b θ̈ − the springs' moment): 1.5-1.7 Hz in
    closed loop on the paper's scenario (the base's open-loop pitch mode is 2.28 Hz), attenuated about
    10-fold at 1.6 Hz and 21-fold at 2.3 Hz. So the valves follow the slow imbalance that the bellows can
    correct and stop chasing the pitch oscillation. The deadband and the detect-increase/decrease tests
    are the paper's, applied to the filtered signal.
    """

    name = "pi-hydraulic-lp"
    gains_class = PIHydraulicFilteredGains
    state_size = 5  # [q3_start, integral of e, previous filtered e, filter state z1, z2]

    def _coeffs(self, n: int) -> LowpassCoeffs:
        return lowpass_coefficients(self.g("cutoff_hz", n))

    def initial_state(self, r: Readings) -> np.ndarray:
        s = super().initial_state(r)   # s[:, 2] = e at the start (the filter starts at rest on it)
        s[:, 3], s[:, 4] = lowpass_rest(r.error_torque, self._coeffs(r.n))
        return s

    def _act(self, r: Readings, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = r.n
        tau = self._pi(r, state)
        ef, state[:, 3], state[:, 4] = lowpass_step(r.error_torque, state[:, 3], state[:, 4], self._coeffs(n))
        valve = detect_valves(ef, state[:, 2], self.g("deadband", n))
        state[:, 2] = ef
        return tau, valve, state


class _PayloadModel(TypedDict):
    """:class:`ModelBased`'s model for one payload estimate: its parameter array and LQR gains by
    (env row, relinearisation)."""

    p: np.ndarray
    K: dict[tuple[int, int], np.ndarray]


class ModelBased(Controller):
    """LQR about the moving balanced equilibrium, with the main arm's planned moment fed forward.

    Uses :mod:`balarm_env.physics` (the environment's own kernel) as its model, on the nominal parameters
    except the payload, which it reads off the vertical arm force at the start of the episode (at rest,
    ``F_arm = -(arm masses + payload) g``):

    1. **Target.** For the main arm's planned configuration ``lead`` seconds ahead (from the preview), the
       balanced equilibrium: level base, T_comp = -T_main, the arm at its start angle and the bellows
       filled to balance (or, if the bellows cannot, the fill at its limit and the arm turned to balance).
       The references move towards it at most ``max_rate`` rad/s and ``fill_rate`` x the pumps' flow.
    2. **Feedback.** A discrete LQR on the state [y, theta, q3, rates, fluid, valve opening] about that
       equilibrium, from the kernel's linearisation (finite differences of its right-hand side, 100 Hz
       zero-order hold). The weights mirror the reward (pitch, bounce, torque, valve) plus ``q3_weight``
       and ``fluid_weight`` on the distance from the equilibrium. Relinearised every ``relin_steps``.
    3. **Feed-forward.** The main arm's inertial reaction from the planned accelerations (second
       differences of the preview) is cancelled by the compensating motor's reaction torque, scaled by
       ``ff_gain``.

    The LQR trades the motor's reaction torque (fast, but it pushes the base) against moving weight with
    the arm and the bellows (slow, but reaction-free) as the weights say.
    """

    name = "model-based"
    gains_class = ModelBasedGains
    state_size = 5  # [q3_start, payload estimate, steps since start, q3 reference, fill reference]

    def __init__(self, action_dim: int = 2, params: Params | None = None, **gains: npt.ArrayLike) -> None:
        super().__init__(action_dim, params, **gains)
        self._gains_cache: dict[float, _PayloadModel] = {}   # by the payload estimate (to 1 g)

    def initial_state(self, r: Readings) -> np.ndarray:
        s = np.zeros((r.n, self.state_size))
        s[:, 0] = r.q3
        g = self.params.gravity
        arm = self.params.link1_mass + self.params.link2_mass + self.params.comp_mass + self.params.tip_dry_mass
        s[:, 1] = np.clip(-r.arm_force / g - arm - r.fluid_mass, 0.0, None)
        s[:, 3] = r.q3
        s[:, 4] = r.fluid_mass
        return s

    # -- model pieces (all from the physics kernel) --
    def _params_array(self, payload: float) -> np.ndarray:
        key = round(float(payload), 3)
        if key not in self._gains_cache:
            self._gains_cache[key] = {"p": self.params.replace(payload_mass=key).to_array(), "K": {}}
        return self._gains_cache[key]["p"]

    def _equilibrium(self, p: np.ndarray, q1: float, q2: float, q3_start: float) -> tuple[float, float, float]:
        """(q3*, m*, tau3*) of the balanced equilibrium (level base) for main-arm angles q1, q2."""
        fmax = p[K.P_MFMAX]
        one = lambda q3, mf: static_loads(p, 0.0, [q1], [q2], [q3], mf)[0]  # noqa: E731
        t_main = one(q3_start, 0.0)[K.ST_TMAIN]
        c0 = one(q3_start, 0.0)[K.ST_TCOMP]
        c1 = one(q3_start, fmax)[K.ST_TCOMP]
        m = (-t_main - c0) / (c1 - c0) * fmax if c1 != c0 else 0.0
        q3 = q3_start
        if not 0.0 <= m <= fmax:
            m = min(max(m, 0.0), fmax)
            for _ in range(8):  # Newton on q3 with the fill at its limit
                a = one(q3, m)[K.ST_TCOMP]
                b = one(q3 + 1e-5, m)[K.ST_TCOMP]
                slope = (b - a) / 1e-5
                if abs(slope) < 1e-6:
                    break
                q3 = float(np.clip(q3 + (-t_main - a) / slope, p[K.P_Q3MIN] + 0.05, p[K.P_Q3MAX] - 0.05))
        tau = one(q3, m)[K.ST_HOLD]
        return q3, m, tau

    def _lqr(self, p: np.ndarray, q1: float, q2: float, x_eq: np.ndarray, tau_eq: float,
             gw: Callable[[str], float]) -> np.ndarray:
        from scipy.linalg import expm, solve_discrete_are
        plan = np.zeros((2, 1, 5))
        plan[0, 0] = (np.inf, np.inf, q1, q1, 0.0)
        plan[1, 0] = (np.inf, np.inf, q2, q2, 0.0)
        nx, nu = 8, 2
        f = np.empty(nx)

        def rhs(x: np.ndarray, u: np.ndarray) -> np.ndarray:
            K.derivative(0.0, x, u[0], u[1], plan, p, f)
            return f.copy()

        u0 = np.array([tau_eq, 0.0])
        A = np.empty((nx, nx))
        B = np.empty((nx, nu))
        for j in range(nx):
            d = np.zeros(nx)
            d[j] = 1e-6 * max(1.0, abs(x_eq[j]))
            A[:, j] = (rhs(x_eq + d, u0) - rhs(x_eq - d, u0)) / (2 * d[j])
        for j in range(nu):
            d = np.zeros(nu)
            d[j] = 1e-4
            B[:, j] = (rhs(x_eq, u0 + d) - rhs(x_eq, u0 - d)) / 2e-4
        M = np.zeros((nx + nu, nx + nu))
        M[:nx, :nx] = A * DT
        M[:nx, nx:] = B * DT
        E = expm(M)
        Ad, Bd = E[:nx, :nx], E[:nx, nx:]
        Q = np.diag([_REWARD.bounce_weight / _REWARD.bounce_scale ** 2, _REWARD.pitch_weight / _REWARD.pitch_scale ** 2,
                     gw("q3_weight"), 0.0, gw("rate_weight"),
                     gw("rate_weight"), gw("fluid_weight"), 0.0]) * DT
        Q[3, 3] = 1e-6
        R = np.diag([gw("torque_weight") / p[K.P_TAUMAX] ** 2, gw("valve_weight")]) * DT
        try:
            P = solve_discrete_are(Ad, Bd, Q, R)
        except (np.linalg.LinAlgError, ValueError):
            return np.zeros((nu, nx))
        return np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)

    def _act(self, r: Readings, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = r.n
        tau = np.zeros(n)
        valve = np.zeros(n)
        h = np.array((0.0, *PREVIEW_TIMES))
        hp = PREVIEW_TIMES[0]   # spacing of the preview samples (uniform, from t) [s]
        q1p = np.column_stack([r.q1, r.preview_q1])
        q2p = np.column_stack([r.q2, r.preview_q2])
        lead = np.clip(self.g("lead", n), 0.0, PREVIEW_TIMES[-1])
        relin = np.maximum(1, self.g("relin_steps", n).astype(np.int64))
        for i in range(n):
            p = self._params_array(state[i, 1])
            q1l = float(np.interp(lead[i], h, q1p[i]))
            q2l = float(np.interp(lead[i], h, q2p[i]))
            q3s, ms, _ = self._equilibrium(p, q1l, q2l, state[i, 0])
            # move the references towards the balanced equilibrium no faster than the arm and pumps should
            rate = self.g("max_rate", n)[i] * DT
            state[i, 3] += np.clip(q3s - state[i, 3], -rate, rate)
            flow = self.g("fill_rate", n)[i] * p[K.P_QMAX] * DT
            state[i, 4] += np.clip(ms - state[i, 4], -flow, flow)
            q3s, ms = state[i, 3], state[i, 4]
            taus = static_loads(p, 0.0, [q1l], [q2l], [q3s], ms)[0, K.ST_HOLD]
            y_s = 0.0  # the observation's bounce is already the deviation from static equilibrium
            x = np.array([r.bounce_dev[i], r.pitch[i], r.q3[i], r.bounce_rate[i], r.pitch_rate[i], r.q3_rate[i],
                          r.fluid_mass[i], r.valve_opening[i]])
            x_eq = np.array([y_s, 0.0, q3s, 0.0, 0.0, 0.0, ms, 0.0])
            step = int(state[i, 2])
            key = (i, int(step // relin[i]))
            cache = self._gains_cache[round(float(state[i, 1]), 3)]["K"]
            if key not in cache:
                if len(cache) > 4 * n + 16:
                    cache.clear()
                x_lin = x_eq.copy()
                x_lin[0] = -self.params.total_mass * self.params.gravity / (p[K.P_K1] + p[K.P_K2])
                weights = {k: float(self.g(k, n)[i]) for k in ("q3_weight", "fluid_weight", "torque_weight",
                                                                "valve_weight", "rate_weight")}
                cache[key] = self._lqr(p, q1l, q2l, x_lin, taus, weights.__getitem__)
            Kg = cache[key]
            u = np.array([taus, 0.0]) - Kg @ (x - x_eq)
            # feed-forward of the main arm's planned inertial reaction (second differences of the preview)
            qdd1 = (q1p[i, 2] - 2 * q1p[i, 1] + q1p[i, 0]) / (hp * hp)
            qdd2 = (q2p[i, 2] - 2 * q2p[i, 1] + q2p[i, 0]) / (hp * hp)
            qd1 = (q1p[i, 1] - q1p[i, 0]) / hp
            qd2 = (q2p[i, 1] - q2p[i, 0]) / hp
            qq = np.array([0.0, r.pitch[i], r.q1[i], r.q2[i], r.q3[i]])
            t_dyn = K.arm_loads(qq, np.array([0.0, 0.0, qd1, qd2, 0.0]), np.array([0.0, 0.0, qdd1, qdd2, 0.0]),
                                r.fluid_mass[i], p)[0]
            t_stat = K.arm_loads(qq, np.zeros(5), np.zeros(5), r.fluid_mass[i], p)[0]
            tau[i] = u[0] + self.g("ff_gain", n)[i] * (t_dyn - t_stat)
            valve[i] = u[1]
            state[i, 2] += 1
        return tau, valve, state

"""The BalArm Gymnasium environments: BalArm-v0, BalArmFixedMass-v0 and BalArmRandom-v0.

:class:`BalArmBaseEnv` holds the plumbing (action checks, the batched engine, info, rendering); each
task class only says which task it resets to and which action it takes.
"""
from __future__ import annotations

import textwrap
from typing import TYPE_CHECKING, Any, NamedTuple

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium import spaces

from ..physics import Params
from .condition_specs import ROUGH_V1, arguments_rows
from .conditions import CONDITION_KEYWORDS, Levels, RoughLevels
from .conditions import rough_table as rough_table  # (the Rough table: generated from the conditions' table)
from .config import episode_seed
from .core import FAILURE_NONE, BatchEngine, EnvConfig, Task
from .observation import markdown_table, shown_fields
from .tasks import RandomTaskRanges, check_options, draw_random_task, paper_task

if TYPE_CHECKING:
    from .rendering import Renderer

__all__ = ["BalArmBaseEnv", "BalArmEnv", "BalArmFixedMassEnv", "BalArmRandomEnv", "OracleState", "check_action"]


def check_action(action: npt.ArrayLike, shape: tuple[int, ...]) -> np.ndarray:
    """The action as an array of the given shape; ValueError for a wrong shape or a non-numeric action.

    Finiteness is checked, and clipping to [-1, 1] done, by the compiled step (before it steps).
    """
    if type(action) is not np.ndarray:
        try:
            action = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action must be a numeric array of shape {shape}, got {action!r}") from None
    if action.shape != shape:
        raise ValueError(f"action must have shape {shape}, got shape {action.shape}")
    if action.dtype.kind not in "fiu":
        raise ValueError(f"action must be numeric, got dtype {action.dtype}")
    return action


class OracleState(NamedTuple):
    """The true system as a privileged controller may read it (:attr:`BalArmBaseEnv.oracle_state`).

    The arrays are read-only copies (kernel layouts, ``balarm_env.physics.kernel``); ``task`` is the
    episode's (frozen) :class:`~balarm_env.envs.core.Task`."""

    state: np.ndarray       # the physics state now, (NX,) in the order X_* (y, theta, q3, rates, fill, opening)
    time: float             # the simulation time now [s], on the plan's clock
    static_bounce: float    # the base's bounce y at the start's static equilibrium [m] (where bounce = 0)
    action: np.ndarray      # the normalised action last applied, (2,) [tau3 / tau_max, valve]; after a
                            # reset, the torque that holds the start (valve 0)
    params: np.ndarray      # the task's parameters, (NP,) in the order P_* (Params.to_array())
    plan: np.ndarray        # the task's whole main-arm plan, (2, segments, 5) (MotionPlan.padded)
    task: Task              # the task itself (parameters, plan, q3_start, fluid_start)
    levels: Levels          # the episode's real conditions (conditions.Levels)
    disturbance: np.ndarray  # the episode's disturbance row (layout kernel.D_*): the whole road ahead, the bump,
                             # the push pulse acting now
    pending: np.ndarray     # the commands still in the action_delay queue, oldest first, (action_delay, 2)
    applied_torque: float   # the torque acting on the compensating joint now [N m] (with torque_lag: the lag's state)


def _read_only(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


class BalArmBaseEnv(gym.Env[np.ndarray, np.ndarray]):
    """Shared machinery of the BalArm environments (not registered itself)."""

    # (gymnasium.Env declares metadata an instance attribute: ClassVar here would contradict it)
    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}  # noqa: RUF012
    hydraulics = True
    draws_roads = False   # True where _make_levels may draw a road (the engine then has room for its table)

    def __init__(self, render_mode: str | None = None, **config: Any) -> None:
        """``config``: the keyword arguments of :class:`EnvConfig` (the Arguments table), validated there."""
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, "
                             f"got {render_mode!r}")
        self.render_mode = render_mode
        self.config = EnvConfig.from_kwargs(type(self).__name__, config)
        self.config = self.config.replace(params=self._adapt_params(self.config.params))
        n_act = 2 if self.hydraulics else 1
        self.action_space: spaces.Box = spaces.Box(-1.0, 1.0, (n_act,), np.float32)
        shown = shown_fields(self.config.observe_action, self.config.observe_commands, self.config.observe_ground)
        self.observation_space = spaces.Box(np.array([f.low for f in shown], dtype=np.float32),
                                            np.array([f.high for f in shown], dtype=np.float32), dtype=np.float32)
        self._engine = BatchEngine(1, self.config, with_road=True if self.draws_roads else None)
        self.levels: Levels = self.config.levels
        self._renderer: Renderer | None = None
        self.task: Task | None = None
        self._ended = False      # the episode terminated: step() needs a reset() first
        self._closed = False

    # ---- what a task class provides ----
    def _adapt_params(self, params: Params) -> Params:
        return params

    def _make_task(self, options: dict[str, Any] | None, rng: np.random.Generator) -> Task:
        """The task of the next episode; every random draw comes from ``rng``."""
        raise NotImplementedError

    def _make_levels(self, rng: np.random.Generator) -> Levels:
        """The real conditions of the next episode, drawn after its task (here: the keywords' fixed levels,
        nothing drawn)."""
        return self.config.levels

    # ---- Gymnasium API ----
    def _check_open(self, what: str) -> None:
        if self._closed:
            raise gym.error.ClosedEnvironmentError(f"{what}() called after close(); make a new env "
                                                   "(gym.make) to go on")

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        self._check_open("reset")
        super().reset(seed=seed)
        self.task = self._make_task(options, self.np_random)
        e = self._engine
        self.levels = self._make_levels(self.np_random)
        e.reset_row(0, self.task, episode_seed(self.levels, self.np_random), self.levels)
        self._ended = False
        info = e.info_row(0)
        if self.render_mode == "human":
            self.render()
        return e.obs[0].astype(np.float32), info

    def step(self, action: npt.ArrayLike) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._check_open("step")
        if self.task is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        if self._ended:   # the base has left its limits (or diverged): what would follow has no meaning
            raise gym.error.ResetNeeded("step() called after this episode terminated; call reset() to start "
                                        "the next one")
        a = check_action(action, self.action_space.shape)
        e = self._engine
        if self.hydraulics:
            e.act[0] = a
        else:
            e.act[0, 0] = a[0]
            e.act[0, 1] = 0.0
        if not e.step():
            raise ValueError(f"action contains NaN or infinite values: {np.asarray(action).tolist()}; actions "
                             "must be finite (values outside [-1, 1] are clipped)")
        info = e.info_row(0)
        reward = float(e.reward[0])
        terminated = e.status[0] != FAILURE_NONE
        self._ended = terminated
        if self.render_mode == "human":
            self.render()
        return e.obs[0].astype(np.float32), reward, bool(terminated), False, info

    @property
    def oracle_state(self) -> OracleState:
        """The true task and state (read-only copies) for privileged controllers and teachers (see the
        env's "Oracle access"); not part of the observation. ``ResetNeeded`` before the first reset."""
        if self.task is None:
            raise gym.error.ResetNeeded("call reset() before reading oracle_state")
        e = self._engine
        return OracleState(state=_read_only(e.X[0]), time=float(e.T[0]), static_bounce=float(e.Y0[0]),
                           action=_read_only(e.act[0]), params=_read_only(e.P[0]), plan=_read_only(e.plans[0]),
                           task=self.task, levels=self.levels, disturbance=_read_only(e.D[0]),
                           pending=_read_only(e.pending(0)), applied_torque=e.applied_torque(0))

    # gymnasium types Env.render's result with a TypeVar (RenderFrame) bound to no argument, which no concrete
    # return type matches
    def render(self) -> np.ndarray | None:  # type: ignore[override]
        self._check_open("render")
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if self.task is None:   # (nothing to draw: the renderer would fail on the missing task)
            raise gym.error.ResetNeeded("call reset() before render()")
        if self._renderer is None:
            from .rendering import Renderer
            self._renderer = Renderer(self.render_mode, self.metadata["render_fps"])
        e = self._engine
        return self._renderer.draw(self.task, e.X[0], e.S[0], e.T[0], e.act[0])

    def close(self) -> None:
        """Release the renderer; the env cannot be used after it (reset, step and render raise)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._closed = True

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state


class BalArmEnv(BalArmBaseEnv):
    """
    ## Description
    The paper's arrangement: a base on two spring-damper pairs (bounce and pitch), a two-link main arm with
    a 10 kg payload, and a one-link compensating arm whose tip mass is a hydraulic bellows. The main arm
    follows the paper's mission (the SRM turns +50° in 3 s from t = 0.5 s, cycloidal). The agent drives the
    compensating joint and the bellows' valves to keep the base level and still. Physics: docs/model.md, one
    compiled kernel (`balarm_env.physics`); 100 Hz control, RK4 with 2.5 ms substeps.

    ## Action Space
    `Box(-1, 1, (2,), float32)`. Finite actions outside [-1, 1] are clipped, as in Gymnasium's continuous
    environments; NaN or infinite actions raise `ValueError`.

    | Num | Action | Min | Max | Unit after scaling |
    |-----|--------|-----|-----|--------------------|
    | 0 | compensating joint torque τ3 / τ_max (τ_max = 80 N·m) | -1 | 1 | N·m |
    | 1 | valve command u (u > 0 charges the bellows); bang-bang mode thresholds it to {-1, 0, +1} at ±1/3 | -1 | 1 | - |

    ## Observation Space
    `Box(low, high, (24,), float32)`: each entry is a sensor reading divided by its scale, kept inside
    [Min, Max] (a safety net: the pitch limit terminates at 5). With `observe_action=True`, 26 entries:
    the controller's own last command follows (what a memoryless policy needs to act smoothly). With
    `observe_commands=k` too, 26 + 2k: the last k commands it sent follow. With `observe_ground=True`, 13
    more after all of those: a road sensor's view of the ground under the supports, now and up to 0.5 s ahead.

    <observation table>

    ## Rewards
    `r = −(w_pitch·(θ/θ_scale)² + w_bounce·min((Δy/y_scale)², (bounce_cap/y_scale)²) + w_torque·(τ3/τ_max)² +
    w_valve·u²) − failure`, with `failure = failure_penalty + failure_horizon·b` on the step that ends the
    episode by failure, else 0. `b = w_pitch·(pitch_limit/θ_scale)² + w_bounce·(bounce_cap/y_scale)² +
    w_torque + w_valve` is the most a step can cost while the base stays within the pitch limit (6875.02 with
    the defaults). In v1 `failure_horizon` is 1000, the time limit, and `bounce_cap` 5 mm (above every
    surviving episode's bounce measured, about 4 mm at most): a failed episode returns less than −1000·b, a
    surviving one more, so ending an episode early never pays, and a surviving episode's return is the same
    as in v0. In v0 the failure costs `failure_penalty` (100) alone and the bounce term has no cap. `info` carries
    each part: `reward_pitch`, `reward_bounce`, `reward_torque`, `reward_valve`, `reward_failure`; they
    sum to the reward. With `reward_log_scale=c > 0` (a keyword for learners; every id's default is 0) a step
    of cost k (the four terms) pays `c·ln(1 + k/c)` instead, each part its share of it, and a failure costs
    `failure_penalty + failure_horizon·c·ln(1 + b/c)`: the same for costs far below c, and the order of
    episodes kept (the transform increases), with a v1 failure about 8 900 rather than 6.9 × 10⁶ at c = 1. With the defaults, the passive arm on the paper's scenario costs about 0.9 per step at the start (0.27 per step over the whole episode)
    (its static pitch is about −1.9 mrad).

    ## Starting State
    The paper's start: q1 = +20° (link 1 vertical), q2 = −90°, q3 = 0, 5 kg in the bellows, valves
    closed, the base at rest at the static equilibrium of that configuration (y ≈ −3.62 mm,
    θ ≈ −1.90 mrad). This task is deterministic; `reset(options=...)` can change it (keys: `plan`,
    `q3_start`, `fluid_start`, `payload_mass`, `stiffness_scale`).

    ## Episode End
    - Termination: |θ| > `pitch_limit`, a non-finite simulation state, or a state beyond the model's
      physical range (`info["failure_code"]` is 1, 2 or 3, else 0). A non-finite or diverged state never
      reaches the observation (the last valid one is returned); its reward is the failure penalty alone.
    - Truncation: 1000 steps (10 s), by the `TimeLimit` wrapper of the registration.
      `gym.make(id, max_episode_steps=N)` sets another limit: a positive integer (Gymnasium's
      `TimeLimit` refuses 0 with an `AssertionError` naming the value), or −1, Gymnasium's rule for no
      limit at all (episodes then end only by termination).
    - After termination, `step()` raises `gymnasium.error.ResetNeeded`: call `reset()`. After
      `close()`, `reset()`, `step()` and `render()` raise `gymnasium.error.ClosedEnvironmentError`.

    ## Info
    Every value is a number (so batched clients such as torchrl's can build specs from it), the same keys
    after `reset` and `step`: the reward parts above; `pitch` [rad], `bounce` [m, from the static
    equilibrium], `t_arms`, `t_main`, `t_comp` (error torque and its split [N·m]), `fluid_mass` [kg],
    `valve_opening`, `tau3`, `tau1`, `tau2` [N·m], `q3` [rad], `q3_rate` [rad/s], `arm_force` [N], `time` [s];
    the real conditions as the plant met them at the step's end, all 0 on the ideal plant: `ground_front`,
    `ground_rear` [m] (the ground's height under the front support, x = +h1, and the rear one, x = −h2),
    `ground_front_rate`, `ground_rear_rate` [m/s] and `push_torque` [N·m] (the push acting on the base);
    and `failure_code` (int):

    | failure_code | `balarm_env.envs.FAILURES[code]` | meaning |
    |---|---|---|
    | 0 | `""` | no failure |
    | 1 | `"pitch_limit"` | θ beyond ±`pitch_limit` |
    | 2 | `"non_finite"` | the simulation state turned NaN or infinite |
    | 3 | `"diverged"` | the state left the model's physical range (θ beyond ±π/2, bounce beyond ±1 m, a rate beyond ±1e4) |

    ## Oracle access
    `env.unwrapped.oracle_state` (an `OracleState`) gives privileged controllers and teachers (the
    `mpc-oracle` upper bound, the distillation teacher) the true system: the physics state, the time, the
    start's static bounce, the action last applied, and the task (its parameter array, its whole main-arm
    plan, the `Task` itself), as read-only copies. It is not part of the observation: a fair controller
    acts on the observation alone. It raises `ResetNeeded` before the first `reset()`.

    ## Arguments
    | Parameter | Type | Default | Description |
    |-----------|------|---------|-------------|
    | `render_mode` | str or None | None | `"rgb_array"` or `"human"` (pygame; extra `[render]`) |
    | `params` | Params or dict | `Params()` | physics parameters (a dict is applied to the defaults) |
    | `valve_mode` | str | `"proportional"` | or `"bang_bang"` (the paper's direction control valves) |
    | `pitch_weight` | float | 1.0 | w_pitch |
    | `bounce_weight` | float | 0.1 | w_bounce |
    | `torque_weight` | float | 0.01 | w_torque |
    | `valve_weight` | float | 0.01 | w_valve |
    | `pitch_scale` | float | 2e-3 | θ_scale [rad] |
    | `bounce_scale` | float | 2e-5 | y_scale [m] |
    | `pitch_limit` | float | 0.05 | termination threshold on |θ| [rad] |
    | `failure_penalty` | float | 100.0 | reward subtracted on a failure |
    | `bounce_cap` | float or None | None | the bounce term's cap [m] (Rewards); the v1 ids register 5e-3 (v0: None, no cap) |
    | `failure_horizon` | int | 0 | a failure also costs this many control steps at the bound `b` of a step's cost (Rewards); the v1 ids register 1000, their time limit (v0: 0); 0–10⁷ steps. Set it to the episode's length when you change `max_episode_steps` |
    | `reward_log_scale` | float | 0.0 | c ≥ 0: each step pays `c·ln(1 + k/c)` of its cost k, and a failure's horizon steps the same of `b` (Rewards): for learners (the returns' spread shrinks from 10⁶ to 10⁴; the order of episodes holds). 0: the cost itself |
    | `substep` | float | 0.0025 | RK4 substep [s]; must divide the 10 ms control period |
    | `observe_action` | bool | False | append the last applied action (2 entries) to the observation |
    | `observe_commands` | int | 0 | with `observe_action=True`: append the last k commands sent (2 entries each, newest first; 0–10): under an `action_delay` a memoryless policy then sees what is still queued |
    | `observe_ground` | bool | False | append a road sensor's reading (13 entries, exact): the ground's slope and rates under the supports, and its height ahead under each, 0.1–0.5 s (the front's from a look-ahead sensor, the rear's the front's recorded past) |
    <condition arguments>
    | `random_streams` | str | `"shared"` | `"per_condition"`: the sensor noise, the bias and the pushes each draw from a random stream of their own, keyed by the episode's seed (the road and the bump from another), so that changing one condition leaves the others' draws as they were; the v1 ids register it. `"shared"` (v0): one stream, drawn in turn |
    | `split_bump_edges` | bool | False | split an RK4 substep where a support meets or leaves a bump (the ground's rate jumps there): fourth-order accurate through the bump instead of first order at its edges; the v1 ids register True (v0: False, its bits) |

    Unknown keyword arguments raise `TypeError`; invalid values raise `ValueError` naming the field. The
    real conditions' ranges are a real machine's (`balarm_env.envs.conditions.CONDITION_RANGES`); a value
    outside its range raises `ValueError` naming the keyword, the value, the range and its unit.

    The real conditions (`sensor_noise` to `road_sensor_noise`) are off by default, and then the transitions are
    exactly those without them. They are computed in the compiled step, seeded from the env's generator (a
    seed gives the same episode; each reset draws one seed after the task, only when noise, bias, ground or
    pushes are set), the same in the single and the vector env; in v1 each condition draws from its own
    stream of that seed (`random_streams`), so the sensors' levels leave the plant, `info` and the reward bit
    for bit as they are, with the pushes on too (in v0 only without pushes). Noise and bias touch only
    the observation's sensor entries 0–13, before the clipping: the planned-motion entries (a plan) and
    the action entries (the agent's own command) stay exact, and `info` keeps the true values. With a
    delay, the applied action (what the physics, the reward's torque and valve parts, entries 24–25 and
    `oracle_state.action` see) is the command given `action_delay` steps before. With a lag, the torque
    follows the applied command as `τ(t) = τ_cmd + (τ_0 − τ_cmd)·exp(−t/torque_lag)`, evaluated exactly at
    each RK4 stage; `info["tau3"]` is the torque at the step's end, and at reset the holding torque.
    Moving ground: the ground ends of the springs and dampers follow a road profile (ISO 8608's
    displacement PSD G_d(n) = G_d(0.1)·(n/0.1)⁻², summed harmonics over 0.011–2.83 cycles/m with random
    phases, repeating after 204.8 m), faded in over the first second of travel so that the start is at rest;
    Bounce (observation entry 0, the reward, `info["bounce"]`) is then measured from the ground under the
    base COM, (h2·g1 + h1·g2)/(h1 + h2), as a displacement sensor on the base reads it and the springs feel
    it; pitch stays absolute, the base's tilt in the world (an inclinometer's).
    Pushes add to the pitch moment on the base; the error torque `t_arms` stays the arms' moment alone.

    ## Version History
    - v1: a failure also costs `failure_horizon=1000` steps at the bound of a step's cost, the bounce term
      capped at `bounce_cap=5e-3` m so that the bound is one (Rewards): under v0 a crash within tens of
      steps scored above the passive arm's whole episode on about half the random tasks, so a
      return-maximising agent had reason to crash early. Every surviving episode whose bounce stays within
      5 mm (every one measured), and so every benchmark number of a controller that never fails, is the same
      as in v0. Each real condition draws from its own random stream (`random_streams="per_condition"`): in
      v0 the pushes and the sensor noise and bias shared one, so that a change of the sensors changed the
      pushes, and the plant (a seed's draws with the conditions on differ from v0's; the ideal plant's are
      the same). A substep is split where a support meets or leaves a bump (`split_bump_edges=True`): the
      ground's rate jumps there, and a substep straddling the instant integrated it to first order (pitch
      errors of about 5e-4 of the largest pitch through a bump, 4e-8 split).
    - v0: initial version. Within v0 (no change of the dynamics, the observation or any valid
      episode's reward): diverged states end with `failure_code` 3 and the failure penalty as their
      reward (before: a reward of about −1e11); tasks that the integrator cannot run stably are refused
      at reset; `info["failure"]` (a string) became `info["failure_code"]` (an int, names in
      `balarm_env.envs.FAILURES`); the native vector env's infos follow Gymnasium's (masks, same-step
      `final_info`, truncation also on a terminating last step); the `observe_action` keyword (off by
      default: the 24 entries are unchanged); a step after termination raises `ResetNeeded` (before: a
      warning, then rewards of about −3000), and a closed env raises `ClosedEnvironmentError`; a number
      given as a string (`stiffness_scale='2'`) is refused like every other; added `sensor_noise`,
      `sensor_bias`, `action_delay`, `torque_lag`, `road_class`, `speed`, `bump_height`, `bump_length`,
      `push_torque` (off by default; transitions unchanged); `oracle_state` gained `levels`, `disturbance`,
      `pending` and `applied_torque`; the `observe_commands` and `observe_ground` keywords (off by default);
      the condition keywords are refused outside their physical ranges (the Arguments table; before:
      `speed=1e300` or a push of 1e300 N·m were accepted); `info` gained the ground under the supports, its
      rates and the push torque; the `ground_offset_front`, `ground_offset_rear` and `road_sensor_noise`
      keywords (off by default; transitions unchanged).
    """

    def _make_task(self, options: dict[str, Any] | None, rng: np.random.Generator) -> Task:
        return paper_task(self.config.params, check_options(options))


class BalArmFixedMassEnv(BalArmBaseEnv):
    """
    ## Description
    `BalArm-v0` with the hydraulics removed: the bellows holds a fixed 5 kg (the paper's "tip mass
    fixed" case), and the agent drives only the compensating joint. Everything else — task, observation,
    reward, episode end, arguments — is as in `BalArm-v0`; the observation keeps the same entries (the
    fluid mass reads 5/6 and the valve opening 0 throughout), so controllers transfer between the two.

    ## Action Space
    `Box(-1, 1, (1,), float32)`: [τ3 / τ_max]. Clipping and errors as in `BalArm-v0`.

    ## Observation Space
    As `BalArm-v0` (the same NOBS = 24 entries; 26 with `observe_action=True`, the valve entry then 0).

    ## Rewards
    As `BalArm-v0`; `reward_valve` is always 0.

    ## Starting State
    As `BalArm-v0`, with 5 kg in the bellows. `reset(options=...)` takes `plan`, `q3_start`,
    `payload_mass`, `stiffness_scale`.

    ## Episode End
    As `BalArm-v0`.

    ## Arguments
    As `BalArm-v0` (`valve_mode` has no effect: `params.max_flow` is set to 0).

    ## Version History
    - v1: the failure's cost as in `BalArm-v1`.
    - v0: initial version; `info` changed as in `BalArm-v0`'s history.
    """

    hydraulics = False

    def _adapt_params(self, params: Params) -> Params:
        return params.replace(max_flow=0.0)

    def _make_task(self, options: dict[str, Any] | None, rng: np.random.Generator) -> Task:
        options = check_options(options, ("plan", "q3_start", "payload_mass", "stiffness_scale"))
        return paper_task(self.config.params, {**options, "fluid_start": 5.0})


class BalArmRandomEnv(BalArmBaseEnv):
    """
    ## Description
    `BalArm-v0` on randomised tasks and parameters, for policies that generalise. Each reset draws:

    | quantity | distribution |
    |----------|--------------|
    | payload mass | U(0, 15) kg |
    | spring stiffness k1, k2 | each U(0.8, 1.2) × 40 kN/m, independently |
    | initial bellows fluid | U(2, 6) kg |
    | main-arm plan | start q1 ~ U(−30°, 50°), q2 ~ U(−150°, 30°); 1–3 moves of both joints, first from U(0.2, 1.5) s, pauses U(0, 1) s, each U(1, 5) s long (quintic), each joint turning to a uniform target within ±60° and its range; moves end by 10 s |
    | compensating joint start | q3 = 0 |

    A draw is accepted only if the compensating arm could statically balance the main arm along the
    whole plan (some q3 in its travel and some fill in [0, 6] kg give T_comp = −T_main with the holding
    torque within τ_max), and the start's static pitch is at most half the pitch limit; otherwise it is
    drawn again. `reset(options=...)` fixes any of `plan` (a `MotionPlan` or waypoints
    `{"times", "q1", "q2"}` in s and rad), `q3_start`, `fluid_start`, `payload_mass`, `stiffness_scale`
    (one factor or a pair), so an evaluation can name its tasks exactly.

    ## Action Space
    As `BalArm-v0`.

    ## Observation Space
    As `BalArm-v0`.

    ## Rewards
    As `BalArm-v0`.

    ## Starting State
    The drawn task's start, the base at rest at its static equilibrium.

    ## Episode End
    As `BalArm-v0`.

    ## Arguments
    As `BalArm-v0`, plus:

    | Parameter | Type | Default | Description |
    |-----------|------|---------|-------------|
    | `task_ranges` | RandomTaskRanges or dict | `RandomTaskRanges()` | the distribution above |

    ## Version History
    - v1: the failure's cost as in `BalArm-v1`.
    - v0: initial version; `info` changed as in `BalArm-v0`'s history.
    """

    def __init__(self, render_mode: str | None = None, *, task_ranges: RandomTaskRanges | dict[str, Any] | None = None,
                 **kwargs: Any) -> None:
        super().__init__(render_mode, **kwargs)
        if task_ranges is None:
            task_ranges = RandomTaskRanges()
        elif isinstance(task_ranges, dict):
            task_ranges = RandomTaskRanges.from_dict(task_ranges)
        elif not isinstance(task_ranges, RandomTaskRanges):
            raise TypeError(f"task_ranges must be a RandomTaskRanges or a dict, got {type(task_ranges).__name__}")
        self.task_ranges = task_ranges

    def _make_task(self, options: dict[str, Any] | None, rng: np.random.Generator) -> Task:
        return draw_random_task(rng, self.config.params, self.task_ranges, check_options(options),
                                self.config.pitch_limit)


class BalArmRoughEnv(BalArmRandomEnv):
    """
    ## Description
    `BalArmRandom-v0`'s tasks under real conditions: each reset draws the task, then a level of every
    condition, each independently, up to what a real machine has:

    <rough table>

    Sensor noise and bias act on the observation's entries 0–13 (per entry, in units of its scale: the
    table's physical figure over the entry's scale); one uniform factor per episode scales the whole noise
    vector, another the bias vector. A controller sees only the observation; `info` and
    `oracle_state` keep the truth (`oracle_state.levels` is the episode's draw).

    ## Action Space
    As `BalArm-v0`.

    ## Observation Space
    As `BalArm-v0` (noisy and biased entries 0–13).

    ## Rewards
    As `BalArm-v0`: the pitch is the base's tilt in the world, the bounce its height over the ground under
    it (so the ground's own heave, which no arm can cancel, is not charged).

    ## Starting State
    As `BalArmRandom-v0`: the ground is flat at the start and the road fades in over the first second.

    ## Episode End
    As `BalArm-v0`.

    ## Arguments
    As `BalArmRandom-v0` without the fixed condition keywords (`sensor_noise` ... `push_torque`: this id
    draws them), plus:

    | Parameter | Type | Default | Description |
    |-----------|------|---------|-------------|
    | `condition_scale` | float | 1.0 | multiplies every top level above (0: `BalArmRandom-v0`'s ideal plant; the delay's top is rounded to whole steps); range 0–5: at 5 the delay's top is the queue's 10 steps, and every draw stays inside its keyword's range |

    ## Version History
    - v1: the failure's cost and the random streams as in `BalArm-v1`; the road sensor (`observe_ground`) is
      drawn a noise level of its own too (the table's last row; v0's road sensor stays exact, its draws v0's).
    - v0: initial version. Within v0: `condition_scale` is refused above 5 (before: above 5 a delay beyond the
      queue's 10 slots could be drawn, which corrupted the episode or crashed the process).
    """

    draws_roads = True

    def __init__(self, render_mode: str | None = None, *, condition_scale: float = 1.0,
                 task_ranges: RandomTaskRanges | dict[str, Any] | None = None, **kwargs: Any) -> None:
        fixed = sorted(k for k in kwargs if k in CONDITION_KEYWORDS)
        if fixed:
            raise ValueError(f"BalArmRough draws {fixed} per episode (condition_scale scales the levels); "
                             "for fixed levels use BalArmRandom-v1 with those keywords")
        # the v1 ids (each condition its own stream) also draw the road sensor's noise; v0 keeps its own draws
        v1 = ROUGH_V1 if kwargs.get("random_streams") == "per_condition" else {}
        self.rough = RoughLevels(scale=condition_scale, **v1)
        super().__init__(render_mode, task_ranges=task_ranges, **kwargs)

    def _make_levels(self, rng: np.random.Generator) -> Levels:
        return self.rough.draw(rng)


# The observation table is generated from the one layout (observation.OBS_FIELDS), the conditions' Arguments
# rows and the Rough table from the conditions' table (condition_specs.CONDITION_SPECS), never written by hand.
if BalArmEnv.__doc__:   # (None under python -OO)
    BalArmEnv.__doc__ = BalArmEnv.__doc__.replace("    <observation table>", textwrap.indent(markdown_table(), "    "))
    BalArmEnv.__doc__ = BalArmEnv.__doc__.replace("    <condition arguments>", textwrap.indent(arguments_rows(), "    "))
if BalArmRoughEnv.__doc__:
    BalArmRoughEnv.__doc__ = BalArmRoughEnv.__doc__.replace("    <rough table>", textwrap.indent(rough_table(), "    "))

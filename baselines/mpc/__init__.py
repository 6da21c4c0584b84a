"""Model-predictive control of BalArm: box-constrained iLQR on the environment's own physics kernel.

Two controllers share one compiled solver:

* ``mpc-oracle`` (:class:`MPCOracle`) reads the *true* task and state from the env it is bound to
  (parameters, the whole main-arm plan, the exact physics state: the env's read-only ``oracle_state``). It
  knows what no real controller knows, so it is an **upper bound** — the floor of the benchmark — never a
  fair baseline.
* ``mpc`` (:class:`MPC`) acts from the observation only, like every other baseline: nominal parameters,
  the payload read off the arm force at rest (as ``model-based`` does), the spring asymmetry fitted to the
  start's static pitch and then tracked online from one-step prediction errors, and the main-arm plan
  fitted to the observation's preview (one rest-to-rest quintic or cycloidal move of both joints, the
  profile family of the env's plans; it is extrapolated beyond the preview to the move's end).

Under the env's real conditions (``sensor_noise`` ... ``push_torque``, ``BalArmRough-v0``; with them off both
act bit for bit as on the ideal plant):

* ``mpc-oracle`` keeps perfect information: the true state (no noise, no bias), the true parameters, and
  in its rollouts the episode's true disturbance row (the road ahead, the bump, the push pulse acting
  now). With an ``action_delay`` of k steps it steps the true state through the k queued commands
  (``oracle_state.pending``, the torque lag followed exactly) and solves from t + k dt. Its rollouts apply
  each command at once (no torque lag: at 10 ms, BalArmRough-v0's top, the lag costs it about 2 % of RMS
  pitch). Its cost measures the bounce from the ground under the base, as the env's reward does (the
  ground's own heave is not charged): on road A at 0.3 m/s it holds 2.75 mrad RMS pitch over 3 s of
  ``BalArm-v0`` against 7.72 for the same oracle on an ideal plant model (``pi-hydraulic``: 8.93).
* ``mpc`` knows a data sheet: the episode's
  <data sheet> levels
  (the conditions' table marks them: ``balarm_env.envs.condition_specs.MPC_DATA_SHEET``; its bound env's
  ``levels`` at each episode start; none unbound), not the bias, the noise's realisation, the road or the
  pushes. It filters the measured state with a fixed-gain predictor-corrector (x = x_pred + L (x_meas -
  x_pred), x_pred its one-step model prediction; on the main joints' angles and rates the previous plan
  fit's; L the steady-state Kalman gain of the model's measured one-step error against the data sheet's
  noise), remembers the last k commands it issued and steps its filtered estimate through them with its own
  model before it solves.

One module per job:

* :mod:`.solver` — the compiled iLQR (cost layout, linearisation, box QP, backward pass, line search,
  :func:`mpc_solve`): one RK4 step of the control period (``physics.DEFAULT_DT``) of
  :func:`balarm_env.physics.kernel.step_batch_disturbed` per MPC step (the env uses ``EnvConfig.substep``
  substeps), horizon ``horizon`` steps (default 100 = 1 s), one iteration per control step warm-started by
  the previous solution shifted by one step;
* :mod:`.config` — :class:`MPCConfig` / :class:`SensorMPCConfig`, the frozen, validated settings, and the
  solver's cost array they make. The cost: the env's reward terms (pitch, bounce, torque, valve; the bound
  env's weights and scales by default), plus a terminal cost on pitch, bounce and their rates (at the base's
  frequencies from the linear model, :func:`base_frequencies`) and the compensating joint's rate, a small
  cost on the change of the action from step to step (``action_rate_weight``: without it the optimiser
  chatters the torque at 100 Hz against the bounce term once the pitch is cancelled; it is not part of the
  reward), and a terminal cost on the compensating joint's distance from its start angle
  (``q3_home_weight``). The bellows fill moves at most 0.5 kg/s, too slowly for a 1 s horizon to plan;
  without this term the MPC balances with the arm alone, drives it onto its end stop on some random tasks
  and is stuck there (RMS pitch above pi-hydraulic's on seeds 12, 35 and 36). With it, the static balance
  shifts to the bellows;
* :mod:`.plan_fit` — :func:`fit_plan`, the main-arm plan from the preview;
* :mod:`.estimator` — the estimator of ``mpc`` (:class:`~.estimator.SensorEstimator`: payload and springs,
  the predictor-corrector, the command queue of the delay) and the layout of its state row
  (:class:`~.estimator.StateLayout`), apart from the controller;
* :mod:`.controllers` — :class:`MPCOracle`, and :class:`MPC`, which runs its estimator and solves;
* :mod:`.bench` — :func:`benchmark`, :func:`demo_table` and the command line (``python -m baselines.mpc
  --bench`` prints the time per control step).
"""
from __future__ import annotations

from balarm_env.envs.condition_specs import MPC_DATA_SHEET, keyword_list

from .bench import benchmark, demo_table, main
from .config import MPCConfig, OracleMPCConfig, SensorMPCConfig, base_frequencies
from .controllers import MPC, MPCOracle
from .plan_fit import fit_plan
from .solver import mpc_solve

if __doc__:   # (the data sheet's conditions, from the conditions' table; None under python -OO)
    __doc__ = __doc__.replace("<data sheet>", keyword_list(MPC_DATA_SHEET, "``"))

__all__ = ["MPC", "MPCOracle", "MPCConfig", "OracleMPCConfig", "SensorMPCConfig", "base_frequencies", "fit_plan",
           "mpc_solve", "benchmark", "demo_table", "main"]

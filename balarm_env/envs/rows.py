"""The engine's row layout: each env is one float64 row of :class:`~.core.BatchEngine`'s array (one array
crosses into the compiled step), its blocks at the ``R_*`` offsets; the reward's parts, the info block and
the failure codes by name."""
from __future__ import annotations

import math
from typing import SupportsInt

from ..physics import kernel as K
from .conditions import N_SENSORS
from .config import MAX_ACTION_DELAY
from .observation import MAX_COMMANDS, NOBS_ALL

# the reward's named parts (they sum to the reward); the compiled step writes them by these indices
REWARD_PARTS = ("reward_pitch", "reward_bounce", "reward_torque", "reward_valve", "reward_failure")
RW_PITCH, RW_BOUNCE, RW_TORQUE, RW_VALVE, RW_FAILURE = range(NRW := len(REWARD_PARTS))
# info["failure_code"] k means FAILURES[k]: 0 none, 1 |pitch| > pitch_limit, 2 non-finite state, 3 diverged;
FAILURES = ("", "pitch_limit", "non_finite", "diverged")   # the codes by name: what a row's R_STATUS holds
FAILURE_NONE, FAILURE_PITCH_LIMIT, FAILURE_NON_FINITE, FAILURE_DIVERGED = range(len(FAILURES))


def failure_name(code: SupportsInt) -> str:
    """The name of an ``info["failure_code"]`` (``""`` for none), e.g. ``failure_name(1) == "pitch_limit"``."""
    return FAILURES[int(code)]


# a state beyond these has left the model's physical range (the linear half car, one arm turn): "diverged"
DIVERGED_PITCH = 0.5 * math.pi   # [rad]
DIVERGED_BOUNCE = 1.0            # deviation from the static bounce [m]
DIVERGED_RATE = 1e4              # any rate [m/s, rad/s]


# ---- the engine's row layout: one float64 row per env (one array crosses into compiled code) ----
INFO_KEYS = (*REWARD_PARTS, "pitch", "bounce", "t_arms", "t_main", "t_comp", "fluid_mass", "valve_opening",
             "tau3", "q3", "q3_rate", "tau1", "tau2", "arm_force", "time",
             # the real conditions as the plant met them at the step's end (0 on the ideal plant): the ground's
             # height [m] and rate [m/s] under the front (x = +h1) and the rear (x = -h2) support, the push [N m]
             "ground_front", "ground_front_rate", "ground_rear", "ground_rear_rate", "push_torque")
R_X = 0                                   # physics state (kernel layout), NX
R_T = R_X + K.NX                          # time [s]
R_Y0 = R_T + 1                            # static bounce of the task's start [m]
R_ACT = R_Y0 + 1                          # normalised action [tau3/tau_max, valve], 2
R_S = R_ACT + 2                           # sensors (kernel layout), NS
R_STATUS = R_S + K.NS                     # index into FAILURES: the FAILURE_* codes (0 ok)
R_REWARD = R_STATUS + 1                   # the reward: the sum of its parts
R_INFO = R_REWARD + 1                     # info block (INFO_KEYS), the reward parts (RW_*) first
R_OBS = R_INFO + len(INFO_KEYS)           # observation (observation.ALL_FIELDS), NOBS_ALL (the env shows its part)
# the real conditions' random streams (EnvConfig.random_streams): the sensor noise, the bias drawn at a reset, the
# pushes, the road sensor's noise; the road and the bump draw from a generator of their own
# (conditions.disturbance_row)
S_NOISE, S_BIAS, S_PUSH, S_ROAD = range(NSTREAMS := 4)
# (the real conditions' slots: those every step reads first, the episode's levels next, each contiguous, the
# queue, the bias and the commands, read only with their condition on, last)
R_RANDOM = R_OBS + NOBS_ALL               # the episode's levels (conditions.Levels): 1.0 if it draws (noise, bias)
R_DELAY = R_RANDOM + 1                    # action_delay [control steps]
R_LAG = R_DELAY + 1                       # torque_lag [s]
R_GROUND = R_LAG + 1                      # the ground's height under the base COM now [m] (0 on a still ground)
R_TAUA = R_GROUND + 1                     # the applied torque [N m] (with torque_lag: the lag's state)
R_SEED = R_TAUA + 1                       # the random streams' keys, integers < 2**53 (splitmix64), NSTREAMS
R_CTR = R_SEED + NSTREAMS                 # draws made from each so far (splitmix64 counters), NSTREAMS
R_STREAMS = R_CTR + NSTREAMS              # 1.0: each condition draws from its own stream (S_*); 0.0: all from S_NOISE's
R_QHEAD = R_STREAMS + 1                   # action_delay queue: the slot of the oldest command
R_SIG = R_QHEAD + 1                       # sensor_noise per sensor entry [scaled units], N_SENSORS
R_BSIG = R_SIG + N_SENSORS                # sensor_bias per sensor entry [scaled units], N_SENSORS
R_RSIG = R_BSIG + N_SENSORS               # road_sensor_noise [scaled units]: on every ground entry
R_QUEUE = R_RSIG + 1                      # the queue: MAX_ACTION_DELAY (torque, valve) pairs, action_delay in use
R_BIAS = R_QUEUE + 2 * MAX_ACTION_DELAY   # the episode's sensor bias [scaled units], N_SENSORS
R_CMDS = R_BIAS + N_SENSORS               # the last observe_commands (torque, valve) commands sent, newest first
NR = R_CMDS + 2 * MAX_COMMANDS

# info block entries after the reward parts, by name
(I_PITCH, I_BOUNCE, I_T_ARMS, I_T_MAIN, I_T_COMP, I_FLUID, I_OPENING, I_TAU3, I_Q3, I_Q3_RATE, I_TAU1, I_TAU2,
 I_ARM_FORCE, I_TIME, I_GROUND_FRONT, I_GROUND_FRONT_RATE, I_GROUND_REAR, I_GROUND_REAR_RATE,
 I_PUSH) = range(NRW, len(INFO_KEYS))

"""BalArm: a reinforcement-learning environment for base-disturbance control of long-reach manipulators.

Importing the package registers the environments with Gymnasium:

| id | task | action |
|---|---|---|
| ``BalArm-v0`` | the paper's scenario, variable tip mass | ``Box(-1, 1, (2,))``: [τ3/τ_max, valve] |
| ``BalArmFixedMass-v0`` | the same with the hydraulics removed (5 kg tip) | ``Box(-1, 1, (1,))`` |
| ``BalArmRandom-v0`` | randomised tasks and parameters | ``Box(-1, 1, (2,))`` |
"""
from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

ENV_IDS = ("BalArm-v0", "BalArmFixedMass-v0", "BalArmRandom-v0")
_ENTRY = {"BalArm-v0": "BalArmEnv", "BalArmFixedMass-v0": "BalArmFixedMassEnv",
          "BalArmRandom-v0": "BalArmRandomEnv"}

for _id in ENV_IDS:
    if _id not in registry:
        register(id=_id, entry_point=f"balarm_env.envs.balarm:{_ENTRY[_id]}", max_episode_steps=1000)

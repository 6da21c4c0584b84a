"""BalArm Gymnasium environments."""
from .balarm import BalArmBaseEnv, BalArmEnv, BalArmFixedMassEnv, BalArmRandomEnv
from .core import OBS_NAMES, REWARD_PARTS, EnvConfig, Task
from .tasks import RandomTaskRanges

__all__ = ["BalArmBaseEnv", "BalArmEnv", "BalArmFixedMassEnv", "BalArmRandomEnv", "EnvConfig", "Task",
           "RandomTaskRanges", "OBS_NAMES", "REWARD_PARTS"]

"""BalArm Gymnasium environments."""
from .balarm import BalArmBaseEnv, BalArmEnv, BalArmFixedMassEnv, BalArmRandomEnv, BalArmRoughEnv
from .conditions import Levels, RoughLevels
from .core import FAILURES, REWARD_PARTS, EnvConfig, Task, failure_name
from .observation import OBS_FIELDS, OBS_NAMES, decode
from .tasks import RandomTaskRanges

__all__ = ["BalArmBaseEnv", "BalArmEnv", "BalArmFixedMassEnv", "BalArmRandomEnv", "BalArmRoughEnv", "EnvConfig", "Task",
           "Levels", "RoughLevels",
           "RandomTaskRanges", "OBS_FIELDS", "OBS_NAMES", "REWARD_PARTS", "FAILURES", "failure_name", "decode"]

"""The TorchRL environment, its configuration and the shared observation / reward code."""

from atc_torchrl.envs.atc_env import STAT_KEYS, ATCEnv, make_env
from atc_torchrl.envs.config import EnvConfig

__all__ = ["ATCEnv", "EnvConfig", "make_env", "STAT_KEYS"]

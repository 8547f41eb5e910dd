"""The TorchRL environment, its configuration and the shared observation / reward code."""

from atc_torchrl.envs.atc_env import ATCEnv, make_env
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.envs.layout import STAT_KEYS

__all__ = ["ATCEnv", "EnvConfig", "make_env", "STAT_KEYS"]

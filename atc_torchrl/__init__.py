"""atc-torchrl: deep multi-agent RL for autonomous separation assurance (D2MAV-A) on TorchRL."""

import os

os.environ.setdefault("TORCHRL_CONSOLE_STREAM", "stderr")  # stdout carries only the result JSON

from atc_torchrl.envs import ATCEnv, EnvConfig, make_env  # noqa: E402

__all__ = ["ATCEnv", "EnvConfig", "make_env"]

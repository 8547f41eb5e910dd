"""atc-torchrl: deep multi-agent RL for autonomous separation assurance (D2MAV-A) on TorchRL."""

from atc_torchrl.envs import ATCEnv, EnvConfig, make_env

__all__ = ["ATCEnv", "EnvConfig", "make_env"]

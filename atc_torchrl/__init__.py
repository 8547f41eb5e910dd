"""atc-torchrl: deep multi-agent RL for autonomous separation assurance (D2MAV-A) on TorchRL."""

import os

os.environ.setdefault("TORCHRL_CONSOLE_STREAM", "stderr")  # stdout carries only the result JSON

__all__ = ["ATCEnv", "EnvConfig", "make_env"]


def __getattr__(name):
    """The environment on first use (PEP 562): importing a light submodule (errors, the experiments' process
    pool in a spawned worker) does not pay torch's and torchrl's import, 3-4 s a process."""
    if name in __all__:
        from atc_torchrl import envs

        return getattr(envs, name)
    raise AttributeError(f"module 'atc_torchrl' has no attribute {name!r}")

# The environment: EnvConfig in atc_torchrl/envs/config.py documents every field and holds its default.
# e.g. env.simulator=bluesky, env.los_mode=instant_relevant, env.on_los=continue, +env.dynamics.accel_ms2=0.4
defaults:
  - base_env
  - _self_

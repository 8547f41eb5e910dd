# The environment: EnvConfig in atc_torchrl/envs/config.py documents every field and holds its default.
# e.g. env.simulator=bluesky, env.los_mode=instant_relevant, env.on_los=continue, +env.dynamics.accel_ms2=0.4
# advisory levers (docs/advisories.md), all off by default: env.reward.change_psi=0.01,
# env.advisory_min_interval_s=60, env.advisory=clearance env.advisory_step_kt=20
defaults:
  - base_env
  - _self_

env:
  simulator: vector
  case: generated
  aircraft: 30
  step_s: 12.0
  arrival_min_s: 180.0
  arrival_max_s: 360.0
  traffic:
  - 1.0
  - 3.0
  goal_radius_nm: 5.0
  los_nm: 3.0
  los_mode: continuous
  on_los: remove
  max_intruders: 20
  features: relative
  performance: legacy
  dynamics: {}
  compile: auto
  sync_free: auto
  advisory: step
  advisory_step_kt: 20.0
  advisory_min_interval_s: 0.0
  reward:
    alpha: 0.1
    delta: 0.05
    psi: 0.001
    radius_nm: 10.0
    change_psi: 0.01
  selection:
    radius_nm: 10.0
    same_route_max: null
    range_nm: null
  bluesky:
    dt_s: 1.0
    workdir: null
    resolution: none
model:
  name: d2mav_a
  enc_dim: 128
  hidden_dim: 256
  attn_dim: null
  lstm_dim: 128
  n_closest: 5
algo:
  lr: 0.001
  gamma: 0.99
  gae_lambda: 0.95
  clip_epsilon: 0.2
  entropy_coef: 0.0001
  critic_coef: 0.5
  critic_loss: l2
  epochs: 4
  minibatch_size: 4096
  max_grad_norm: 1.0
  bf16: false
  max_bad_steps: 5
  kickstart: rules
  kickstart_coef: 1.0
  kickstart_episodes: 2000
  kickstart_final: 0.2
  imitation_episodes: 0
  imitation_rounds: 1
  imitation_epochs: 10
  imitation_envs: 16
  imitation_objective: time
collector:
  workers: 0
  parallel_episodes: 30
  envs_per_worker: null
  steps: 128
  whole_episodes: false
  backend: local
  ray_address: null
  ray_num_cpus: null
  threads: 1
  start_method: auto
logger:
  csv: true
  tensorboard: false
  wandb:
    enabled: false
    mode: offline
    project: atc-torchrl
    timeout_s: 30.0
train:
  episodes: 30000
  iterations: null
  minutes: null
  eval_episodes: 0
convergence:
  window: 150
  stop: false
checkpoint:
  every: 10
  select_every: 1000
  select_episodes: 50
seed: 0
threads: 1
device: cpu
resume: experiments/runs/generalist_kick_s0/checkpoints/last.pt
init_from: null

# Every figure and hyperparameter published in the D2MAV-A paper (Brittain, Yang & Wei), as data: read it
# with yaml.safe_load to put the paper's numbers beside a run's. A copy of the project's reference file
# (shared/reference/paper_results.yaml); route geometry and rules are in docs/reference/case_studies.md.
# Score = aircraft per episode that reach their goal with no loss of separation; 30 aircraft per episode.
paper: "A Deep Multi-Agent Reinforcement Learning Approach to Autonomous Separation Assurance (Brittain, Yang, Wei)"
aircraft_per_episode: 30
evaluation_episodes: 200
training_episodes_per_variant: 100000
convergence_rule: "first episode at which the 150-episode rolling mean of the score reaches the optimum (30)"

policy_performance:          # Table "Performance of the policy tested for 200 independent episodes"
  D2MAV-A:    {A: {mean: 29.99, std: 0.141, median: 30}, B: {mean: 30.0,  std: 0.0,   median: 30}, C: {mean: 30.0,  std: 0.0,   median: 30}}
  D2MAV:      {A: {mean: 29.95, std: 0.312, median: 30}, B: {mean: 29.61, std: 0.865, median: 30}, C: {mean: 29.57, std: 0.997, median: 30}}
  D2MA:       {A: {mean: 29.88, std: 0.475, median: 30}, B: {mean: 29.93, std: 0.368, median: 30}, C: {mean: 28.76, std: 1.56,  median: 30}}
  D2MAV-Time: {A: {mean: 29.97, std: 0.243, median: 30}, B: {mean: 29.32, std: 1.21,  median: 30}, C: {mean: 29.36, std: 1.18,  median: 30}}
  D2MA-Time:  {A: {mean: 29.84, std: 0.578, median: 30}, B: {mean: 29.94, std: 0.395, median: 30}, C: {mean: 28.52, std: 1.70,  median: 28}}
  Random:     {A: {mean: 17.77, std: 2.86,  median: 18}, B: {mean: 10.36, std: 3.10,  median: 10}, C: {mean: 17.45, std: 2.80,  median: 18}}

episodes_to_convergence:     # Table "Number of episodes until convergence"; null = did not converge in 100k
  D2MAV-A:    {A: 3994,  B: 17390, C: 68912}
  D2MAV:      {A: 80398, B: null,  C: null}
  D2MA:       {A: 35459, B: 44278, C: null}
  D2MAV-Time: {A: 43745, B: null,  C: null}
  D2MA-Time:  {A: 50233, B: 79962, C: null}

transfer_case_D:             # Table "Number of episodes until convergence for case study D"
  transfer_from_C: 908
  scratch: 37172

wall_clock:
  hardware: "1x RTX 2080 Ti, AMD Threadripper 2950X (16 cores, 32 threads)"
  D2MAV-A_100k_episodes_hours: [3, 5]         # 30 parallel workers
  D2MAV_or_D2MA_100k_episodes_days: [5, 8]    # sequential collection
  transfer_908_episodes_minutes: [15, 20]

scaling:                     # Figure "Normalized performance": same model, 10..100 aircraft per episode,
  aircraft: [10, 100]        # 200 episodes each, mean score / aircraft; reported flat at ~1.0 for D2MAV-A

hyperparameters:             # Table "Finalized hyperparameters for D2MAV-A" and the text
  learning_rate: 0.0001
  gamma: 0.99
  gae_lambda: 0.95
  clip_epsilon: 0.2
  reward_alpha: 0.1
  reward_delta: 0.05
  reward_psi: 0.001
  entropy_coef: 0.0001
  parallel_workers: 30
  leaky_relu_slope: 0.2
  preprocess_units: 128      # ownship and intruder encoders
  attention_units: 128       # bilinear score (the text's 'linear activation'); a_s = tanh(W2 c_s) per the equation
  hidden_units: [256, 256]
  optimizer: Adam
  action_interval_s: 12
  los_distance_nm: 3
  d2ma_n_closest: 5

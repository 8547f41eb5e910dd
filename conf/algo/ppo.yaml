# PPO. The paper's values (shared/reference/paper_results.yaml) unless marked "ours" (the paper gives none).
lr: 1.0e-4
gamma: 0.99
gae_lambda: 0.95
clip_epsilon: 0.2
entropy_coef: 1.0e-4
critic_coef: 0.5        # ours: 1.0 destabilised case A after ~900 episodes (README, Results)
critic_loss: l2         # the paper's squared advantage
epochs: 2               # ours: 4 epochs collapsed on case A; 2 reached 29.8 in 2,068 episodes
minibatch_size: 4096    # ours: agent-steps per minibatch
max_grad_norm: 1.0      # ours
bf16: false             # bfloat16 autocast for the network in the update (ours)

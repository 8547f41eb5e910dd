# @package _global_
# The paper's settings (Table "Finalized hyperparameters for D2MAV-A" and its text), to compare our defaults
# against: lr 1e-4, the critic loss A^2 added to the actor loss with weight 1, and each update on 30 whole
# episodes collected side by side. The paper gives no epochs or minibatch size: those stay ours.
#   python train.py algo=paper
algo:
  lr: 1.0e-4
  critic_coef: 1.0
  epochs: 2
collector:
  parallel_episodes: 30
  whole_episodes: true
  workers: 0

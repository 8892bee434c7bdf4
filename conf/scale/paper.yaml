# @package _global_
# The paper's settings (1000 environments, its networks, iteration counts and recipes), meant for a
# GPU: python train.py algo=bptt obs=features scale=paper device=cuda
defaults:
  - override /algo_obs: ${algo}_${obs}_paper

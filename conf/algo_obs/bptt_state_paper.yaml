# @package _global_
# The paper's state-based BPTT (scale=paper): MLP 27-512-512-4, Adam 1e-2 with cosine decay over
# 1000 iterations of 1000 environments, the paper's simple-model surrogate gradients (the laptop
# default's lagged surrogate is algo.grad=lagged).
num_envs: 1000
iterations: 1000
policy:
  hidden: [512, 512]
  activation: relu
  out_init_scale: 0.01
algo:
  lr: 1.0e-2
  grad: simple
  grad_full_from: null
pretrain:
  enabled: false

# @package _global_
# BPTT from the state (paper: MLP 27-512-512-4, Adam 1e-2 with cosine decay).
policy:
  hidden: [512, 512]
  activation: relu
  out_init_scale: 0.01
algo:
  lr: 1.0e-2
  # surrogate gradients first (fast), then full-model gradients: on this simulator the surrogate
  # alone reaches about -6 and falls back to about -7.5, the switch reaches about -4.7
  # (docs/results.md, gradient ablation). null: surrogate gradients throughout.
  grad_full_from: 30
pretrain:
  enabled: false

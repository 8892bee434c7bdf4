# @package _global_
# BPTT from the state (paper: MLP 27-512-512-4, Adam 1e-2 with cosine decay).
policy:
  hidden: [512, 512]
  activation: relu
  out_init_scale: 0.01
algo:
  lr: 1.0e-2
pretrain:
  enabled: false

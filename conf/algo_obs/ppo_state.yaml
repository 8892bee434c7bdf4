# @package _global_
policy:
  hidden: [512, 512]
  activation: tanh
  out_init_scale: 0.01
pretrain:
  enabled: false

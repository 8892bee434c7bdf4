# @package _global_
# BPTT from visual features (paper: MLP 82-1024-1024-4, Adam 1e-3, state-representation pretraining).
policy:
  hidden: [1024, 1024]
  activation: relu
  out_init_scale: 0.01
algo:
  lr: 1.0e-3
pretrain:
  enabled: true
  envs: 100             # environments collecting the dataset in parallel
  steps: 1000           # steps per environment: envs x steps pairs (100 x 1000 in the paper)
  init: throw           # initial distribution of the dataset (automatic resets)
  epochs: 500
  batch_size: 1024
  lr: 1.0e-3

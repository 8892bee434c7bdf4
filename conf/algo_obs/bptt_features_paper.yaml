# @package _global_
# The paper's recipe for BPTT from visual features (scale=paper): MLP 82-1024-1024-4, Adam 1e-3 with
# cosine decay, simple-model surrogate gradients, 1000 environments, 2000 iterations, after
# state-representation pretraining on 100 x 1000 pairs for 500 epochs; meant for device=cuda.
num_envs: 1000
iterations: 2000
policy:
  hidden: [1024, 1024]
  activation: relu
  out_init_scale: 0.01
algo:
  lr: 1.0e-3
  grad: simple
pretrain:
  enabled: true
  envs: 100             # environments collecting the dataset in parallel
  steps: 1000           # steps per environment: envs x steps pairs (100 x 1000 in the paper)
  init: throw           # initial distribution of the dataset (automatic resets)
  epochs: 500
  batch_size: 1024
  lr: 1.0e-3
teacher:
  enabled: false

# @package _global_
# BPTT from the state (paper: MLP 27-512-512-4, Adam 1e-2 with cosine decay).
policy:
  hidden: [512, 512]
  activation: relu
  out_init_scale: 0.01
algo:
  lr: 1.0e-2
  # surrogate gradients of the lagged simple model (rate loop and rotor lag): they reach the
  # full-model gradients' final return at the surrogate's cost, while the paper's simple model
  # falls back (docs/results.md, gradient ablation). The paper's setting is
  # algo.grad=simple; algo.grad_full_from=N switches to full-model gradients from iteration N.
  grad: lagged
  grad_full_from: null
  # auxiliary cost near the world box's faces: with episodes from throws too (task.init below), it
  # teaches braking before the ground, which the crash cost (no gradient) cannot (docs/results.md)
  boundary:
    weight: 10.0
task:
  init: mix               # training episodes from the default and the throw distributions (task.init_mix)
  init_mix:               # 3 in 4 from throws (docs/results.md, throw recovery)
    default: 0.25
    throw: 0.75
pretrain:
  enabled: false

# @package _global_
# Training for robustness (`python train.py realism=robust`, features too): the observation noise,
# thrust range and wind at the middle level of the robustness sweep (conf/eval/default.yaml, sweep),
# each drawn per step or per episode from the training's seeded generators. Evaluate with
# `python -m quadtorch.evaluate checkpoint=PATH sweep=true`; docs/results.md compares it with the
# nominal policy.
task:
  noise:
    position: 0.02       # m        (state policies)
    attitude: 0.02       # rad
    velocity: 0.1        # m/s
    pixel: 2.0           # px       (feature policies)
    dropout: 0.05
    outlier: 0.02
  randomization:
    thrust_scale: [0.85, 1.15]
  wind:
    force_std: 0.1       # N
    gust_std: 0.1        # N

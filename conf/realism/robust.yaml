# @package _global_
# Training for robustness (`python train.py realism=robust`, features too): the observation noise,
# thrust and mass ranges and the constant wind at the middle level of the robustness sweep
# (conf/eval/default.yaml, sweep), gusts one and a half times it, the other vehicle parameters
# randomised too, each drawn per step or per episode from the training's seeded generators. A
# command delay drawn per episode is one more switch (task.randomization.delay=[0.03,0.06], in s;
# not set here: the state and feature tasks differ).
# Evaluate with `python -m quadtorch.evaluate checkpoint=PATH sweep=true`; docs/results.md compares
# it with the nominal policy.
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
    mass_scale: [0.8, 1.2]
    inertia_scale: [0.8, 1.2]
    motor_time_constant_scale: [0.8, 1.25]
    rate_gain_scale: [0.8, 1.2]
  wind:
    force_std: 0.1       # N
    gust_std: 0.15       # N: above the sweep's middle level (docs/results.md, robustness: why)
  feature_gate:          # feature policies: lost and implausible readings keep their previous value
    hold: true           # (what the onboard detector pipeline must do too, docs/deploy.md)
    max_jump: 0.3        # normalised units per frame

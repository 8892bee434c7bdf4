# @package _global_
# Surrogate-model against full-model gradients (python -m quadtorch.bench.ablation_gradient).
scale: cpu
device: cpu
seeds: [0, 1]
modes: [simple, lagged, full]   # gradient modes compared; "full" is the reference and must be listed
extra: []
interleaved_iterations: 10   # training iterations per mode timed after the runs, modes taking turns (bench.iteration_cost; 0: skip)
out: results/ablation_gradient_${scale}
scales:
  cpu:
    # the paper's setting: 200 iterations, 100 envs, state task, episodes from the default distribution
    common: ["obs=state", "algo=bptt", "algo.grad_full_from=null", "num_envs=100", "iterations=200", "eval.every=10", "checkpoint_every=1000", "task.init=default", "algo.boundary.weight=0"]
  paper:
    common: ["obs=state", "algo=bptt", "algo.grad_full_from=null", "num_envs=100", "iterations=200", "eval.every=10", "task.init=default", "algo.boundary.weight=0"]
hydra:
  run:
    dir: ${out}/hydra
  job:
    chdir: false

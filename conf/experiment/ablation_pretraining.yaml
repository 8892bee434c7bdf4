# @package _global_
# Feature-based BPTT with and without pretraining (python -m quadtorch.bench.ablation_pretraining).
scale: cpu
device: cpu
seeds: [0, 1]
extra: []
out: results/ablation_pretraining_${scale}
scales:
  cpu:
    common: ["num_envs=100", "iterations=150", "eval.every=10", "checkpoint_every=1000", "policy.hidden=[256,256]", "pretrain.envs=100", "pretrain.steps=300", "pretrain.epochs=30"]
  paper:
    common: ["num_envs=1000", "iterations=2000", "eval.every=20"]
hydra:
  run:
    dir: ${out}/hydra
  job:
    chdir: false

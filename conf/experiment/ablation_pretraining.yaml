# @package _global_
# Feature-based BPTT with and without pretraining (python -m quadtorch.bench.ablation_pretraining):
# the paper's recipe (scale=paper in every run), at the CPU budget below or at the paper's.
scale: cpu
device: cpu
seeds: [0, 1]
extra: []
out: results/ablation_pretraining_${scale}
scales:
  cpu:
    common: ["scale=paper", "num_envs=100", "iterations=150", "eval.every=10", "checkpoint_every=1000", "policy.hidden=[256,256]", "pretrain.envs=100", "pretrain.steps=300", "pretrain.epochs=30"]
  paper:
    common: ["scale=paper", "eval.every=20"]
hydra:
  run:
    dir: ${out}/hydra
  job:
    chdir: false

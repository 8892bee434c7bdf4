# @package _global_
# Does the feature observation carry a good controller? DAgger a feature-based student from a
# state-based teacher (python -m quadtorch.bench.feature_probe teacher=PATH/policy.pt).
teacher: ???               # policy.pt exported by a state-based run (python train.py)
device: cpu
seed: 0
num_envs: 256              # environments flying each DAgger round (one 3 s episode each)
rounds: 6
epochs: 20                 # epochs over the aggregated dataset after every round
batch_size: 1024
lr: 1.0e-3
extra: ["policy.hidden=[256,256]", "compile=false", "task.init=default"]   # overrides of the feature task and the student
out: results/feature_probe
hydra:
  run:
    dir: ${out}/hydra
  job:
    chdir: false

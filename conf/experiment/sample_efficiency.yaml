# @package _global_
# BPTT against PPO: samples and wall time to reward targets (python -m quadtorch.bench.sample_efficiency).
defaults:
  - /obs: state            # obs=state | obs=features (the observation group of conf/obs)
  - _self_

scale: cpu                 # cpu (this 2-core machine) | paper (1000 envs, the paper's networks, a GPU)
device: cpu
seeds: [0, 1]
algos: null               # the methods that run; null: methods_by_obs of the observation
methods:                   # name -> train.py overrides
  ppo: ["algo=ppo"]
  bptt: ["algo=bptt"]      # the default recipe (features: privileged teacher, DAgger, BPTT on features)
  bptt_paper: ["algo=bptt", "scale=paper"]   # the paper's recipe (pretraining, then BPTT) at this scale's budget
methods_by_obs:
  state: [ppo, bptt]
  features: [ppo, bptt, bptt_paper]
targets: [-15.0, -11.0, -7.0, -5.3]
extra: []                  # overrides passed to every training run
out: results/sample_efficiency_${obs.type}_${scale}
scales:
  cpu:
    state:
      common: ["num_envs=256", "eval.every=5", "checkpoint_every=1000"]
      bptt: ["iterations=100", "task.init=default", "algo.boundary.weight=0"]   # as measured in docs/results.md
      ppo: ["iterations=250", "policy.hidden=[256,256]", "algo.critic_hidden=[256,256]"]
    features:
      common: ["eval.every=5", "checkpoint_every=1000", "policy.hidden=[256,256]"]
      bptt: []               # the default recipe as it is (its BPTT stage: 100 envs, 100 iterations)
      bptt_paper: ["num_envs=256", "iterations=150", "pretrain.envs=100", "pretrain.steps=300", "pretrain.epochs=30"]
      ppo: ["num_envs=256", "iterations=150", "algo.critic_hidden=[256,256]"]
  paper:
    state:
      common: ["num_envs=1000", "eval.every=10"]
      bptt: ["iterations=1000"]
      ppo: ["iterations=1000"]
    features:
      common: ["num_envs=1000", "eval.every=10"]
      bptt: []
      bptt_paper: ["iterations=2000"]
      ppo: ["iterations=2000"]
hydra:
  run:
    dir: ${out}/hydra
  job:
    chdir: false

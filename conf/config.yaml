# quadtorch: top-level configuration. Every physical constant and hyperparameter lives in the
# YAML files of the groups below; `python train.py key=value` overrides any of them.
defaults:
  - _self_               # first: the groups below may set top-level keys (num_envs, iterations)
  - quadrotor: example
  - camera: example
  - task: hover
  - obs: state
  - algo: bptt
  # obs-specific settings of the algorithm (network width, learning rate, ...)
  - algo_obs: ${algo}_${obs}
  - eval: default
  # none (default): the paper's task | robust: observation noise and a wider thrust range (conf/realism/)
  - realism: none
  # laptop (default): minutes on a CPU | paper: the paper's settings, for a GPU (conf/scale/)
  - scale: laptop

seed: 0
device: cpu            # cpu | cuda | cuda:N
dtype: float32         # float32 | float64
num_envs: 100          # parallel environments
iterations: 150        # training iterations (BPTT: one rollout + one gradient step each)
compile: true          # torch.compile the simulator step (reward, observation, resets); BPTT's with the policy inside
native: auto           # the full model in a C++ kernel on the CPU (grad=full: with its backward), and the policy's ReLU
                       # layers in BPTT's compiled per-step graph: auto (where a C++ compiler builds it, else the torch code with a
                       # warning) | true (required) | false (torch code)
products: auto         # the policy's matrix products in native's op (BPTT's compiled step; with oneDNN also the one-call
                       # rollout): auto (oneDNN on x86 CPUs that are not Intel's, where MKL takes a slower path; else
                       # BLAS) | onednn | blas
threads: null          # torch.set_num_threads; null keeps torch's default
time_limit_s: null     # stop training once its wall time (evaluation excluded) exceeds this
resume: null           # path of a checkpoint to continue from
init_policy: null      # BPTT: start from the policy of a run's checkpoint.pt (fine-tuning: optimizer, schedule and
                       # iterations start anew; the network and observation must match)
checkpoint_every: 50   # iterations between checkpoints (the last one is always written)
export: true           # export the trained policy (TorchScript, observation scaling inside)
export_formats: [pt2, onnx, c]   # with export: also policy.pt2 (torch.export), policy.onnx, policy.h (C); docs/deploy.md
progress: true         # progress bar

hydra:
  run:
    # run_id: process id and a random token, so that runs started in the same second (a shell
    # loop, a cluster array) never share a folder
    dir: outputs/${algo.name}_${obs.type}${task_suffix:${task.name}}/${now:%Y-%m-%d_%H-%M-%S}_${run_id:}
  sweep:
    dir: multirun/${algo.name}_${obs.type}${task_suffix:${task.name}}/${now:%Y-%m-%d_%H-%M-%S}_${run_id:}
    subdir: ${hydra.job.num}_seed${seed}
  job:
    chdir: false

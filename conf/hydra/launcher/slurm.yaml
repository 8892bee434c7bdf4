# @package hydra.launcher
# SLURM sweeps through submitit, one GPU per job:
#   python train.py -m hydra/launcher=slurm device=cuda num_envs=1000 seed=0,1,2,3 \
#       hydra.launcher.partition=gpu hydra.launcher.account=myproject
defaults:
  - submitit_slurm
timeout_min: 120
nodes: 1
tasks_per_node: 1
cpus_per_task: 8
gpus_per_node: 1
mem_gb: 32
partition: null
account: null
array_parallelism: 64
setup: []            # shell lines run before each job, e.g. ["source ~/venvs/quadtorch/bin/activate"]

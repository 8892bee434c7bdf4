# @package hydra.launcher
# Local parallel sweeps through joblib: python train.py -m hydra/launcher=local seed=0,1,2,3
defaults:
  - joblib
n_jobs: 2            # parallel jobs on this machine (each job's torch threads: threads=...)
backend: loky

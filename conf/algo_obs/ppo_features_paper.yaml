# @package _global_
# PPO from the features at the paper's scale (scale=paper): 1000 environments x 150 steps per iteration,
# 2000 iterations, 512x512 actor and critic.
num_envs: 1000
iterations: 2000
policy:
  hidden: [512, 512]
  activation: tanh
  out_init_scale: 0.01
algo:
  critic_hidden: [512, 512]
pretrain:
  enabled: false

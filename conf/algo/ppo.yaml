# PPO through torchrl (ClipPPOLoss, GAE, SyncDataCollector, replay buffer) on the same simulator.
name: ppo
grad: none              # PPO needs no simulator gradients
lr: 3.0e-4
lr_schedule: constant   # constant | cosine
lr_decay_iterations: ${iterations}
lr_final: 0.0
frames_per_env: 150     # steps of every environment per iteration (1000 x 150 in the paper)
epochs: 4               # optimisation epochs per iteration
minibatches: 20         # minibatches per epoch
gamma: 0.99
gae_lambda: 0.95
clip_epsilon: 0.2
value_coef: 0.5
entropy_coef: 0.01
init_std: 0.5           # initial std of the Gaussian before squashing (actions in [-1, 1])
min_std: 0.05           # std floor
grad_clip: 1.0
normalize_advantage: true
critic_hidden: [512, 512]

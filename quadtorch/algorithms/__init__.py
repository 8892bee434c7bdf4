"""Training algorithms: BPTT (differentiable simulation), PPO (torchrl), state-representation pretraining."""

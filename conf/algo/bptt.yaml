# Back-propagation through time in the differentiable simulator (paper, "Policy Optimization").
name: bptt
grad: simple            # simple: surrogate gradients of the paper's simple model | lagged: surrogate gradients of
                        # the simple model with rate loop and rotor lag | full: autodiff through the 1 kHz model
grad_full_from: null    # switch to full-model gradients from this iteration on (null: never)
lr: 1.0e-2              # Adam learning rate (obs-specific value in algo_obs/)
lr_schedule: cosine     # cosine | constant
lr_decay_iterations: ${iterations}   # cosine decay length
lr_final: 0.0           # learning rate at the end of the cosine
betas: [0.9, 0.999]
weight_decay: 0.0
grad_clip: null         # max global gradient norm; null disables clipping
boundary:               # auxiliary training cost dt * weight * sum relu(1 - d / margin)^2 of the distances d
  weight: 0.0           # to the world box's faces (not in the evaluation return); 0 disables it
  margin: 0.5           # m
loop: auto              # step: one compiled call per policy step | block: the whole window as one compiled
                        # loop, forward and backward (faster at small batches, longer to compile; docs/benchmarks.md)
                        # | auto: block where it runs faster (compiled, the CPU, 1-2 envs, chunk 1), else step
chunk: 1                # loop=step or auto, compiled: policy steps per compiled call (must divide the window); above 1 the
                        # steps are one region compiled once: less overhead per step, a longer compile (docs/benchmarks.md)
window: null            # BPTT window in policy steps; null = the training episode (task.episode_steps)

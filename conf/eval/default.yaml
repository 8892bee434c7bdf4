# Evaluation shared by every algorithm: a fixed, seeded set of initial states, deterministic actions.
num_envs: 256          # initial states of the evaluation set
seed: 12345            # seed of the evaluation set (independent of the training seed)
init: default          # initial distribution of the evaluation set
seconds: 3.0           # main evaluation episode (the paper's reward targets refer to it)
long_seconds: 10.0     # long evaluation episode (success rate reported as success_rate_10s)
compile: false         # torch.compile the evaluation task's step (null: follow `compile`); off because for the
                       # few evaluations of a run a fresh compile costs more than it saves (docs/benchmarks.md)
every: 10              # evaluate every N training iterations (and at the end)
throw: true           # at the end, also fly long_seconds from the throw distribution (the paper's
                      # real-world test): *_throw in summary.json, trajectories_throw.png
long_every_eval: false # also run the long evaluation at every evaluation (else only at the end)
plot_envs: 16          # trajectories drawn in the plots
video: true            # at the end, a video of the long evaluation (trajectories_10s.mp4; a gif without ffmpeg)
video_envs: 4          # vehicles in the video
video_fps: 25          # frames per second of real time
tracking_tol: 0.2      # tasks with a moving target: tracking_share is the share of steps within this (m)
success:               # success: no crash and, at the end of the episode, all of
  position_tol: 0.3    #   |p - goal| below this (m); the +-5% thrust randomisation leaves a
                       #   memoryless policy a steady height offset of up to ~0.25 m
  velocity_tol: 0.2    #   |v| below this (m/s)
  tilt_tol_deg: 15.0   #   angle between body z and world z below this (degrees)

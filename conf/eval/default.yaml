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
sweep:                 # python -m quadtorch.evaluate checkpoint=PATH sweep=true: one perturbation at a time
  seconds: 10.0        # episodes for success and crashes (the return is the eval.seconds one)
  only: null           # a list of perturbations to sweep (null: all of them), e.g. [pixel, delay]
  levels:              # the first level of each is the nominal task; a policy is swept over the keys
                       # of its own observation (state: position, attitude, velocity; features: pixel,
                       # dropout, outlier) and over delay, thrust, mass, wind and gusts
    position: [0.0, 0.01, 0.02, 0.05, 0.1]     # m, std of the position noise
    attitude: [0.0, 0.01, 0.02, 0.05, 0.1]     # rad, std of the attitude noise per axis
    velocity: [0.0, 0.05, 0.1, 0.2, 0.4]       # m/s, std of the velocity noise
    pixel: [0.0, 1.0, 2.0, 4.0, 8.0]           # px, std of the feature noise
    dropout: [0.0, 0.02, 0.05, 0.1, 0.2]       # probability per feature and frame
    outlier: [0.0, 0.01, 0.02, 0.05, 0.1]      # probability per feature and frame
    delay: [0.0, 0.01, 0.02, 0.03, 0.04]       # s added to the command delay of training
    thrust: [0.05, 0.1, 0.15, 0.2, 0.3]        # half-width of the thrust-scale range around 1 (task.randomization.thrust_scale)
    mass: [0.0, 0.1, 0.2, 0.3, 0.4]            # half-width of the mass-scale range around 1 (task.randomization.mass_scale)
    wind: [0.0, 0.05, 0.1, 0.2, 0.4]           # N, std per axis of the episode's constant force (weight: 1.96 N)
    gusts: [0.0, 0.05, 0.1, 0.2, 0.4]          # N, std per axis of the gusts (task.wind.gust_time)

# Hover / recovery task of the reference specification (SPEC.md, "Hover task", "Reward").
name: hover
dt: 0.02                 # policy period, s (50 Hz)
sim_dt: 0.001            # full-model integration step, s (1 kHz)
episode_steps: 150       # training episode, 3 s
delay: ${obs.delay}      # command delay in s: the observation's (0.03 state, 0.05 features)
randomize: true          # per-episode domain randomisation (the ranges below; false: the nominal vehicle)
randomization:           # each episode draws uniformly in [low, high]
  thrust_scale: [0.95, 1.05]
  drag_scale: [0.5, 1.5]  # per axis
  # [1, 1] and null: off (the paper's task); quadtorch/tasks/vehicle.py
  mass_scale: [1.0, 1.0]                 # x mass (the rate controller keeps the nominal mass and inertia)
  inertia_scale: [1.0, 1.0]              # x each principal inertia, per axis
  motor_time_constant_scale: [1.0, 1.0]  # x motor time constant
  rate_gain_scale: [1.0, 1.0]            # x each rate-controller gain, per axis
  delay: null                            # [low, high] s: the command delay per episode, in whole integration
                                         # steps (replaces task.delay in the simulation)
noise:                   # observation noise, drawn each step from the step's generator (0: off, the paper's task)
  position: 0.0          # m, std per axis (state observation)
  attitude: 0.0          # rad, std per axis of a random rotation of R (state observation)
  velocity: 0.0          # m/s, std per axis (state observation)
  pixel: 0.0             # px, std per image coordinate (feature observation)
  dropout: 0.0           # probability per feature and frame that the detector loses it ...
  dropout_value: -1.0    # ... and reports these normalised coordinates instead
  outlier: 0.0           # probability per feature and frame of a wild reading, uniform in the image
feature_gate:            # what the detector pipeline does with a reading before the policy sees it
  hold: false            # true: a feature whose new reading is lost (reads noise.dropout_value) keeps its previous one ...
  max_jump: 0.0          # ... and so does one that moved more than this (normalised units) in one frame (0: no test)
wind:                    # external force on the vehicle (0: none, the paper's task)
  force_std: 0.0         # N, std per world axis of the episode's constant force
  gust_std: 0.0          # N, stationary std per axis of the gusts (Ornstein-Uhlenbeck)
  gust_time: 1.0         # s, correlation time of the gusts
box_low: [-5.0, -5.0, 0.0]
box_high: [5.0, 5.0, 3.0]
goal: [0.0, 0.0, 1.0]
init: default            # initial distribution of training episodes: default | throw | mix
init_mix:                # init: mix draws each episode from one distribution with these weights
  default: 0.5
  throw: 0.5
init_distributions:
  default:
    margin: 0.5          # p ~ U(box shrunk by margin)
    tilt_scale: 0.1      # roll, pitch ~ tilt_scale * U(-pi, pi)
    vel_std: 0.1
    omega_std: 0.1
  throw:
    margin: 0.5
    tilt_scale: 0.3
    vel_std: 2.0
    omega_std: 2.0
# action bounds are the vehicle's: body rates quadrotor.rate_limits, collective thrust
# [4 f_min/m, 4 f_max/m] from its rotors
obs_velocity_bound: 10.0        # m/s, velocity scaling of the state observation
feature_frames: 5               # current + 4 previous frames in the feature observation
# How the policy sees those frames (the same 70 values, linearly re-expressed):
#   frames:      newest first, as they are;
#   differences: the newest frame, then feature_difference_gain * (frame_k - frame_k+1),
#                so that image motion is an input of its own (docs/design.md).
feature_history: differences
feature_difference_gain: 10.0
action_history: 3               # last actions in the observation
features:                       # ground points (x, y), z = 0
  - [0.5, 0.5]
  - [0.5, -0.5]
  - [-0.5, -0.5]
  - [-0.5, 0.5]
  - [-0.5, 0.0]
  - [0.0, 0.5]
  - [0.5, 0.0]
reward:
  position: 0.2
  position_scale: 5.0
  velocity: 0.1
  body_rate: 0.1
  action: 0.5
  action_change: 0.01
  huber_delta: 1.0
  crash_penalty: true     # crash adds step cost x time left (no gradient)
check_finite: true        # raise on NaN/Inf actions (one host sync per step)

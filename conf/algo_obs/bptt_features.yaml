# @package _global_
# BPTT from visual features at laptop scale (the default; the paper's recipe is scale=paper):
#   1. teacher: state-based BPTT on the same vehicle, task and command delay (privileged: it sees
#      position, attitude and velocity), its own run in <run dir>/teacher/;
#   2. distill: DAgger of the teacher into the feature policy, which sees only the 82 feature
#      values (5 frames of 7 features, last 3 actions) through a fixed geometric input layer
#      (policy.geometry: the pose and velocity the features imply, quadtorch/policies/geometry.py);
#   3. BPTT on features from the distilled policy (`iterations` below; 0: the distilled policy is
#      the result; with the geometric layer, BPTT on features lowered the return, docs/results.md).
# Training episodes come from a mix of the default and the throw distributions (task.init_mix).
# DAgger and BPTT fly episodes longer than the 3 s evaluation (DAgger 10 s, BPTT 6 s in 3 s
# windows): on 3 s episodes the student only ever learns the approach, and it then drifts around
# the goal at hover (docs/results.md).
num_envs: 100
iterations: 0
policy:
  hidden: [256, 256]
  activation: relu
  out_init_scale: 0.01
  geometry:                 # fixed input layer: pose and velocity from the features (no parameters)
    enabled: true
    max_residual: 0.02      # rad: a frame whose fitted pose misses a bearing by more is not trusted (flag 0)
    frames: 3               # newest frames solved for the pose (and the velocity)
    refine: 0               # Gauss-Newton steps on the bearing error after the linear pose solve (pixel noise)
    velocity: difference    # difference: backward difference of the 3 newest poses | fit: least-squares slope over `frames`
    detach: true            # BPTT's gradient does not flow back through the layer
algo:
  lr: 3.0e-4
  grad: lagged
  window: 150               # BPTT window (3 s); the episodes go on across windows
  boundary:                 # auxiliary cost near the box faces (teacher and BPTT): braking before the ground
    weight: 10.0
task:
  init: mix
  init_mix:                 # DAgger and BPTT episodes: 3 in 4 from throws (the teacher keeps 1 in 2)
    default: 0.25
    throw: 0.75
  episode_steps: 300        # 6 s training episodes of the BPTT stage
pretrain:
  enabled: false
teacher:
  enabled: true
  policy: null              # an exported state policy (policy.pt) to distil instead of training one;
                            # it must have been trained with this delay (obs.delay of the features)
  warm_start:               # train the teacher on the paper's task first (<run dir>/teacher_nominal/), then
    enabled: false          # fine-tune it on this run's task (teacher.config plus these); realism runs
    iterations: 250         # (conf/realism/robust_features.yaml): the robustness at less nominal return
    lr: 5.0e-3
  config:                   # merged onto this run's config for the teacher's own run
    obs:
      type: state
    num_envs: 100
    iterations: 150
    policy:
      hidden: [512, 512]
      activation: relu
      out_init_scale: 0.01
      geometry:
        enabled: false
    algo:
      lr: 1.0e-2
      grad: lagged
      window: null          # whole episodes
    task:
      episode_steps: 150    # the 3 s episodes of the state recipe
      init_mix:
        default: 0.5
        throw: 0.5
    eval:
      every: 50
distill:
  num_envs: 128             # environments flying each DAgger round (one episode each)
  episode_steps: 500        # 10 s DAgger episodes (null: the task's): the student's own hover is labelled too
  init: mix                 # initial distribution of the DAgger episodes
  compile: false            # torch.compile the DAgger task's step (null: follow `compile`)
  rounds: 5                 # DAgger rounds, round 0 flown by the teacher (docs/results.md: rounds and throws)
  beta: 0.0                 # round r >= 1: the teacher flies an environment with probability beta^r
  epochs: 20                # fitting epochs after every round
  max_fit_pairs: 250000     # each epoch over a random sample of at most this many aggregated pairs
  batch_size: 1024
  lr: 1.0e-3
  lr_final: null            # cosine decay over the rounds to this; null: constant

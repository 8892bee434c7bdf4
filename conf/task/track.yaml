# Trajectory tracking: the hover task's vehicle, box, delay, reward and randomisation, with the
# fixed goal replaced by a reference trajectory (conf/task/reference/: figure8 | circle | waypoints,
# chosen with task/reference=<name>). The reward is the hover reward on the tracking error:
# position and velocity relative to the reference (quadtorch/tasks/track.py).
defaults:
  - hover
  - reference: figure8
  - _self_

name: track
start_spread: 0.1          # m, episodes start uniformly within +-start_spread of the reference's start (per axis)
                           # (the initial distribution's attitude, velocity noise and body rates as for hover)
preview: [0.0, 0.2, 0.5]   # s ahead: the observation holds the reference position at these times relative to the vehicle
obs_position_bound: 2.0    # m, scale of the reference offsets in the observation
reward:
  position: 0.5            # the hover reward's form and other weights; a stiffer position term than hover's 0.2
                           # (docs/results.md, "Trajectory tracking")

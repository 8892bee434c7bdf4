# @package _global_
# Training feature policies for robustness (`python train.py obs=features realism=robust_features`):
# realism=robust (vehicle randomisation, wind and gusts for teacher and student, the feature gate)
# with the settings the feature recipe measured best against the robustness sweep (docs/results.md,
# robustness, feature policies of sessions 15 and 16): a teacher that learns the paper's task
# first and is fine-tuned on the robust one from there (trained from scratch with gusts it gave up
# nominal return), the refined geometric layer, and feature dropouts as the only observation noise
# of DAgger (pixel noise and outliers in the student's training cost more nominal return than they
# add: with the refined layer and the gate, dropout training holds them too).
defaults:
  - robust
  - _self_
task:
  noise:
    pixel: 0.0
    dropout: 0.02
    outlier: 0.0
teacher:
  warm_start:
    enabled: true           # the teacher learns the paper's task first, then the realism from there
policy:
  geometry:
    enabled: true           # refuses a state run (the layer reads features)
    frames: 5
    refine: 3
    velocity: fit

# Double-sphere camera (Usenko, Demmel, Cremers, 3DV 2018) of the reference specification.
name: example
xi: -0.0075
alpha: 0.6
fx: 600.0
fy: 450.0
cx: 630.0
cy: 390.0
width: 1280
height: 1280
# Rotation body -> camera (rows): camera looks down, x_c = -y_b, y_c = -x_b, z_c = -z_b.
R_cam_body:
  - [0.0, -1.0, 0.0]
  - [-1.0, 0.0, 0.0]
  - [0.0, 0.0, -1.0]
# What the observation holds for a feature outside the image (or behind the camera):
#   project: its double-sphere projection all the same (finite and bounded for alpha > 0.5,
#            about [-2.1, 2.1] here), as the authors' reference code observes;
#   mask:    invalid_value, as a real feature detector would report (no gradient).
out_of_view: project
project_bound: 4.0       # |normalised coordinate| clip of the projected values
invalid_value: -1.0      # value of a masked feature (both coordinates)

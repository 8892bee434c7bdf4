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
# Value given to both normalised coordinates of a feature that is not visible.
invalid_value: -1.0

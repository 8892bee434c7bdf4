# A second, heavier vehicle: an example of adding a quadrotor by adding only a YAML file.
# (Values are illustrative of a 0.75 kg racing-class frame, not a measured vehicle.)
name: heavy
mass: 0.75
inertia: [2.5e-3, 2.5e-3, 4.3e-3]
rotor_positions:
  - [0.075, -0.10]
  - [-0.075, 0.10]
  - [-0.075, -0.10]
  - [0.075, 0.10]
rotor_directions: [-1, -1, 1, 1]
thrust_coefficient: 1.56e-6
motor_speed_min: 150.0
motor_speed_max: 2800.0
motor_time_constant: 0.033
rotor_inertia: 6.0e-6
kappa: 0.022
thrust_min: null
thrust_max: 8.5
rate_gains: [20.0, 20.0, 41.0]
rate_limits: [6.0, 6.0, 4.0] # rad/s, the body rates a policy may command (wx, wy, wz)
drag:
  air_density: 1.2
  drag_coefficients: [1.04, 1.04, 1.04]
  frontal_areas: [4.0e-3, 4.0e-3, 1.5e-2]
gravity: 9.81

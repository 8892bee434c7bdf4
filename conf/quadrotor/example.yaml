# The "example" quadrotor of the reference specification (SPEC.md, "Vehicle").
# Rotor order everywhere: fr, bl, br, fl.
name: example
mass: 0.2                       # kg
inertia: [1.4e-4, 1.6e-4, 2.0e-4]   # kg m^2, diagonal of J
rotor_positions:                # (x, y) in the body frame, m
  - [0.04, -0.04]               # fr
  - [-0.04, 0.04]               # bl
  - [-0.04, -0.04]              # br
  - [0.04, 0.04]                # fl
rotor_directions: [-1, -1, 1, 1]   # spin directions for yaw torque and rotor reaction torque
thrust_coefficient: 2.0e-7      # k_f, N/(rad/s)^2: f_i = k_f w_i^2
motor_speed_min: 150.0          # rad/s
motor_speed_max: 4400.0         # rad/s
motor_time_constant: 0.033      # s, first order
rotor_inertia: 2.6e-7           # kg m^2
kappa: 0.008                    # m, yaw torque per thrust
thrust_min: null                # N per rotor; null means k_f * motor_speed_min^2
thrust_max: 3.5                 # N per rotor
rate_gains: [20.0, 20.0, 41.0]  # K of the body-rate controller, 1/s
rate_limits: [6.0, 6.0, 4.0] # rad/s, the body rates a policy may command (wx, wy, wz)
drag:
  air_density: 1.2              # kg/m^3
  drag_coefficients: [1.04, 1.04, 1.04]
  frontal_areas: [1.0e-3, 1.0e-3, 1.0e-2]   # m^2, body x, y, z
gravity: 9.81                   # m/s^2, along -z world

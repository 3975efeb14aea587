# The section V path on a rover with real limits: motors with 50 ms lag, a
# 1.5 m/s wheel speed limit and 2 m/s^2 acceleration, slip, a 4096-count
# encoder with noise, and the pose dead-reckoned from those encoders.
name: realistic-discrete
description: "V path, realistic rover: 1.5 m/s wheels, 2 m/s^2, 50 ms motor lag, slip and encoder noise, odometry"
dt_s: 0.01
duration_s: 60.0
goal_tolerance_m: 0.1
controller: {kind: discrete, k2: 2.0, k3: 2.0, A: 10.0, B: 3.0, D: 3.0}
reference:
  kind: waypoints
  file: ../paths/paper-discrete.yaml
  v0_mps: 1.0
  tau_s: 0.5
  tau2_m: 0.5
  profile: paper   # section V exactly
initial_pose: {x_m: 5.0, y_m: 5.0, theta_rad: 0.0}
rover:
  wheel_radius_m: 0.1
  track_width_m: 0.5
  limits: {max_speed_mps: 1.2, max_wheel_speed_mps: 1.5, max_accel_mps2: 2.0, max_ang_accel_radps2: 6.0}
plant:
  motor_time_constant_s: 0.05
  max_wheel_speed_mps: 1.5
  max_wheel_accel_mps2: 2.5
  slip_fraction: 0.01
  slip_std: 0.005
  encoder_counts_per_rev: 4096
  encoder_noise_rad: 0.0005
  seed: 7
odometry: true

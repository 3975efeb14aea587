# A real rover: two ODrive axes (firmware 0.6, CANSimple) on can0, pose from
# wheel odometry. Check every value against your hardware before driving:
# node ids, which motor is mirrored, gear ratio, wheel radius, track width.
rover:
  wheel_radius_m: 0.0825
  track_width_m: 0.42
  limits:
    max_speed_mps: 1.0
    max_turn_rate_radps: 1.5
    max_wheel_speed_mps: 1.2
    max_accel_mps2: 0.8
    max_ang_accel_radps2: 2.0
control:
  rate_hz: 100
  # Tuned for this rover by `neurotrack tune --config config/rover-can.yaml` (2000 candidates,
  # before the pose predictor: the worst cross-track max over the benchmark paths and four rover
  # variations 0.076 m, against 0.352 m for the paper's A=10, k2=k3=2, which also missed the goal
  # in one run, at the same per-step dv and jerk). Re-tuned with the predictor on (10000
  # candidates, seed 0): still the best found; its worst case there is cross-track max 0.089 m,
  # RMS 0.020 m, dv 0.008 m/s per step, peak jerk 63.3 m/s^3. Re-tune after changing the limits
  # or the lag.
  controller: {kind: discrete, A: 7.6, B: 4.74, D: 4.74, k2: 7.74, k3: 10.3}
  path: {kind: waypoints, file: paths/demo.yaml, v0_mps: 0.6, tau_s: 0.5, tau2_m: 0.5}
  goal_tolerance_m: 0.1
pose_source: {kind: wheel_odometry, initial_pose: {x_m: 0.0, y_m: 0.0, theta_rad: 0.0}}
actuator: {kind: odrive}
can:
  interface: socketcan
  channel: can0
  dbc: odrive_cansimple.dbc
  left: {node_id: 0, direction: 1}
  right: {node_id: 1, direction: -1}
  gear_ratio: 1.0
  heartbeat_timeout_s: 0.5
  arm_timeout_s: 3.0
failsafe:
  pose_stale_s: 0.25
  wheel_follow_tolerance_mps: 0.3
  wheel_follow_time_s: 0.5
recorder:
  enabled: true
  directory: /var/log/neurotrack
  stop_on_error: false

# A companion computer on an ArduPilot Rover: pose from the autopilot, guided
# velocity + yaw-rate targets back to it, the autopilot's mission as the path.
# Against SITL or `neurotrack sim --mavlink udpout:127.0.0.1:14550`.
rover:
  wheel_radius_m: 0.1
  track_width_m: 0.5
  limits: {max_speed_mps: 1.5, max_turn_rate_radps: 1.5, max_wheel_speed_mps: 2.0, max_accel_mps2: 1.0,
           max_ang_accel_radps2: 2.0}
  # ArduPilot's turn-rate controller follows a guided target with about this lag (measured on Rover
  # SITL, skid-steer: a 0.5 rad/s yaw-rate step is at 10 % after 0.14 s and at 90 % after 0.28 s, a
  # dead time of about 0.13 s and a 0.065 s rise: a mean delay of 0.2 s; a speed step starts after
  # about 0.2 s and then ramps at its acceleration limit; `python bench/sitl_step_response.py`).
  # The pose is predicted over it.
  actuator_lag_s: 0.2
control:
  rate_hz: 20   # the autopilot streams pose at up to 40 Hz
  # Tuned for this rover by `neurotrack tune --config config/ardupilot-guided.yaml` (2000 candidates,
  # at 20 Hz with ArduPilot's 0.25 s lag, before the pose predictor): the worst cross-track max over
  # the benchmark paths and four rover variations 0.342 m, against 0.910 m for the paper's A=10,
  # k2=k3=2 (which also missed the goal in one run), at the same per-step dv and jerk; with the
  # corners' arcs within 0.1 m. Re-tuned with the predictor on (10000 candidates, seed 0, lag
  # 0.2 s): still the best found; its worst case there is cross-track max 0.119 m, RMS 0.033 m,
  # dv 0.050 m/s per step (20 Hz), peak jerk 9.2 m/s^3.
  controller: {kind: discrete, A: 9.85, B: 3.8, D: 3.8, k2: 2.42, k3: 5.3}
  path: {kind: mission, v0_mps: 1.0, tau_s: 0.5, corner_tolerance_m: 0.1}
  goal_tolerance_m: 0.05
pose_source: {kind: mavlink}
actuator: {kind: mavlink}
mavlink:
  endpoint: udpin:127.0.0.1:14550
  target_system: 1
  stream_rate_hz: 20
  set_guided_and_arm: false   # wait for the pilot to switch to GUIDED and arm
  hold_on_stop: true
  # On a shared network, sign (see the README, "MAVLink on a shared field network"):
  # signing_key_file: /etc/neurotrack/mavlink.key   # chmod 600, owned by the daemon's user
  # peer_address: 192.168.1.10:14550                # the vehicle's own address, if it is fixed
failsafe:
  pose_stale_s: 0.5
  startup_timeout_s: 120

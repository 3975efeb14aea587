# Section V, the comparison: the same discrete path with the backstepping controller.
name: paper-discrete-backstepping
description: "V: the same polyline with backstepping (12)-(13), c1=10, c2=c3=2"
dt_s: 0.01
duration_s: 40.0
controller: {kind: backstepping, c1: 10.0, c2: 2.0, c3: 2.0}
reference:
  kind: waypoints
  file: ../paths/paper-discrete.yaml
  v0_mps: 1.0
  tau_s: 0.5
  tau2_m: 0.5
  profile: paper   # section V exactly
initial_pose: {x_m: 5.0, y_m: 5.0, theta_rad: 0.0}

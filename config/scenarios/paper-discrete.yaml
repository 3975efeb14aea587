# Section V: the discrete-path controller (27)-(30) on a polyline with corners.
name: paper-discrete
description: "V: polyline (5,5) to (10,15); A_c=10, B_c=D_c=3, k2=k3=2, v0=1, tau=tau2=0.5"
dt_s: 0.01
duration_s: 40.0
controller: {kind: discrete, k2: 2.0, k3: 2.0, A: 10.0, B: 3.0, D: 3.0}
reference:
  kind: waypoints
  file: ../paths/paper-discrete.yaml
  v0_mps: 1.0
  tau_s: 0.5
  tau2_m: 0.5
  profile: paper   # section V exactly
initial_pose: {x_m: 5.0, y_m: 5.0, theta_rad: 0.0}

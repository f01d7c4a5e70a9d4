# Seed 003's Table II: the velocity MPC's look-ahead (horizon steps at 20 Hz), the paper's best weights
# (0.75, 0.25) and v_max 2 m/s, on both gate scenarios, five runs each (as gates_table1.yaml).
#   mpcflight sweep sweeps/gates_table2.yaml                 # 100 flights
name: gates_table2
description: "Seed 003 Table II: velocity MPC look-ahead through the gates"
trials: 5
set:
  controller.type: velocity_mpc
  controller.velocity_mpc.approach: none
  trajectory.max_speed_mps: 2.0
  trajectory.max_acc_mps2: 2.0
  end_hold_s: 10.0
  # light Dryden turbulence, drawn per trial seed: five runs differ, as the paper's five Gazebo runs did
  plant.wind.gusts: {sigma_uvw_mps: [0.3, 0.3, 0.15], length_uvw_m: [10.0, 10.0, 5.0]}
  land: false
grid:
  controller.velocity_mpc.smooth: [size, change]   # eq. 1 as printed (|u|^2), and its text's |u_k - u_k-1|^2
  controller.horizon_steps: [20, 40, 60, 80, 100]
  mission: [../missions/gates.yaml, ../missions/gates_hard.yaml]
table:
  rows: controller.horizon_steps
  cols: mission
  metric: global_error_m
  also: [step_error_m, velocity_error_sum_mps, flight_time_s, gates_passed, rmse_cm]
paper: 003_table2

# Seed 003's Table III: the velocity MPC's speed bound v_max (per axis, m/s), the paper's best weights and
# look-ahead, on both gate scenarios, five runs each (as gates_table1.yaml). Below the trajectory's speed the
# vehicle falls behind and completes late (the flight time runs to the end point after the last gate).
#   mpcflight sweep sweeps/gates_table3.yaml                 # 80 flights
name: gates_table3
description: "Seed 003 Table III: velocity MPC speed bound through the gates"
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
  controller.velocity_mpc.v_max_mps: [1.0, 1.5, 2.0, 2.5]
  mission: [../missions/gates.yaml, ../missions/gates_hard.yaml]
table:
  rows: controller.velocity_mpc.v_max_mps
  cols: mission
  metric: global_error_m
  also: [step_error_m, velocity_error_sum_mps, flight_time_s, gates_passed, rmse_cm]
paper: 003_table3

# Seed 003's Table I: the velocity MPC's weights (w_pos, w_smooth) and "No MPC" (the reference velocity sent as
# is), on the easy (4 gates) and hard (5 gates) scenarios, five runs each, flown all on velocity targets
# (approach: none, as the paper). The gates are timed for the paper's speeds (up to 2 m/s, its 2 m/s^2
# acceleration bound) so that the velocity box of Table III binds. The first table is the global error; the
# step error, the velocity error (its sum: the paper's column), the flight time to completion and the gates
# passed follow, each beside the paper's easy-scenario value (docs/velocity_mpc.md, "The paper's tables").
#   mpcflight sweep sweeps/gates_table1.yaml                 # 80 flights (~3 min on 2 cores)
name: gates_table1
description: "Seed 003 Table I: velocity MPC weights and No MPC through the gates"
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
  variant:
    - {name: "No MPC", set: {controller.type: feedforward}}
    - {name: "(0.75, 0.25)", set: {controller.velocity_mpc.w_pos: 0.75, controller.velocity_mpc.w_smooth: 0.25}}
    - {name: "(0.5, 0.5)", set: {controller.velocity_mpc.w_pos: 0.5, controller.velocity_mpc.w_smooth: 0.5}}
    - {name: "(0.25, 0.75)", set: {controller.velocity_mpc.w_pos: 0.25, controller.velocity_mpc.w_smooth: 0.75}}
  mission: [../missions/gates.yaml, ../missions/gates_hard.yaml]
table:
  rows: variant
  cols: mission
  metric: global_error_m
  also: [step_error_m, velocity_error_sum_mps, flight_time_s, gates_passed, rmse_cm]
paper: 003_table1

# Issue 18's comparison: seed 003's velocity MPC (eq. 2 as printed and with its text's smoothness; and with the
# autopilot's velocity lag in its prediction), its "No MPC", and the LMPC and the NMPC (attitude and thrust
# targets) on the same gates as shipped (1 m/s, 1.5 m/s^2), easy and hard, five runs each in light turbulence.
# The velocity kinds fly everything on velocity targets (approach: none). The table is seed 003's global error;
# its other metrics, the RMSE and the gates passed follow (docs/velocity_mpc.md).
#   mpcflight sweep sweeps/gates_controllers.yaml            # 70 flights
name: gates_controllers
description: "Velocity MPC, No MPC, LMPC and NMPC on the same gates: seed 003's metrics"
trials: 5
set:
  controller.velocity_mpc.approach: none
  end_hold_s: 10.0
  land: false
  plant.wind.gusts: {sigma_uvw_mps: [0.3, 0.3, 0.15], length_uvw_m: [10.0, 10.0, 5.0]}
grid:
  variant:
    - {name: "No MPC", set: {controller.type: feedforward}}
    - {name: "velocity MPC, size (eq. 1)", set: {controller.type: velocity_mpc, controller.velocity_mpc.smooth: size}}
    - {name: "velocity MPC, change", set: {controller.type: velocity_mpc}}
    - {name: "velocity MPC, change, lag", set: {controller.type: velocity_mpc, controller.velocity_mpc.vel_tau_s: 0.5,
                                               controller.velocity_mpc.vel_tau_z_s: 0.25}}
    - {name: "velocity MPC, size, lag", set: {controller.type: velocity_mpc, controller.velocity_mpc.smooth: size,
                                             controller.velocity_mpc.vel_tau_s: 0.5,
                                             controller.velocity_mpc.vel_tau_z_s: 0.25}}
    - {name: "LMPC", set: {controller.type: lmpc}}
    - {name: "NMPC", set: {controller.type: nmpc}}
  mission: [../missions/gates.yaml, ../missions/gates_hard.yaml]
table:
  rows: variant
  cols: mission
  metric: global_error_m
  also: [step_error_m, velocity_error_mps, flight_time_s, gates_passed, rmse_cm]

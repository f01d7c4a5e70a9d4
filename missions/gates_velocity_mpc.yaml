# missions/gates.yaml (paper 003's "easy" scenario: four gates, minimum-snap, 1 m/s) flown by paper 003's velocity
# MPC (controller: velocity_mpc, docs/velocity_mpc.md): velocity targets that the autopilot's own velocity loop flies
# (SET_POSITION_TARGET_LOCAL_NED), the paper's best setting (w_pos 0.75, w_smooth 0.25, look-ahead 50, v_max 2 m/s).
name: gates_velocity_mpc
description: "The four gates flown by seed 003's velocity MPC on the autopilot's velocity loop"
vehicle_model: default_quad
controller:
  type: velocity_mpc
  # The autopilots' velocity loops answer a velocity setpoint ~0.4-0.65 s late horizontally and ~0.25-0.3 s
  # vertically (fitted on PX4 SIH, ArduCopter SITL and the plant: docs/velocity_mpc.md). Eq. 2 alone (the vehicle's
  # velocity is the command) rang against PX4's loop and missed gate 1; the first-order response in the
  # prediction (v+ = v + dt/tau (u - v)) is off by default, set here.
  velocity_mpc: {vel_tau_s: 0.5, vel_tau_z_s: 0.25}
trajectory:
  type: gates
  start_enu_m: [-1.1, -1.1, 1.2]
  gates:
    - {centre_enu_m: [0.0, -1.1, 1.3], yaw_rad: 0.0}          # cross heading east
    - {centre_enu_m: [1.1, 0.0, 1.6], yaw_rad: 1.5707963268}  # north
    - {centre_enu_m: [0.0, 1.1, 1.3], yaw_rad: 3.1415926536}  # west
    - {centre_enu_m: [-1.1, 0.0, 1.0], yaw_rad: -1.5707963268} # south
  max_speed_mps: 1.0
  max_acc_mps2: 1.5
takeoff_altitude_m: 1.0
start_hold_s: 2.0
end_hold_s: 2.0
plant:
  airframe: default_quad
  seed: 1

# Gates in the spirit of paper 003 ("easy" scenario: four gates): a minimum-snap path from the start through
# four gate centres, crossing each along its normal, and back to the start. Timed so that the max speed is
# 1.0 m/s (the acceleration limit 1.5 m/s² is not reached: max‖a‖ = 0.82 m/s²); 12.9 s per lap.
name: gates
description: "Four gates around the room, minimum-snap, one lap"
vehicle_model: default_quad
controller:
  type: auto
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

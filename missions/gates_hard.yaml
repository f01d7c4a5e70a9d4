# Gates in the spirit of paper 003's "hard" scenario (five gates): as missions/gates.yaml, a minimum-snap path from
# the start through the gate centres, crossing each along its normal, and back, but five gates at three heights
# with a zig-zag through the middle of the room (the third gate is crossed westwards between the second and the
# fourth). Timed for 1.0 m/s at most, as the easy one.
name: gates_hard
description: "Five gates at three heights, minimum-snap, one lap (paper 003's hard scenario)"
vehicle_model: default_quad
controller:
  type: auto
trajectory:
  type: gates
  start_enu_m: [-1.1, -1.1, 1.2]
  gates:
    - {centre_enu_m: [0.0, -1.1, 1.0], yaw_rad: 0.0}           # east, low
    - {centre_enu_m: [1.1, -0.3, 1.8], yaw_rad: 1.5707963268}  # north, high
    - {centre_enu_m: [0.2, 0.4, 1.3], yaw_rad: 3.1415926536}   # west, through the middle
    - {centre_enu_m: [-0.6, 1.1, 1.8], yaw_rad: 3.1415926536}  # west, high
    - {centre_enu_m: [-1.1, 0.0, 1.0], yaw_rad: -1.5707963268} # south, low
  max_speed_mps: 1.0
  max_acc_mps2: 1.5
takeoff_altitude_m: 1.0
start_hold_s: 2.0
end_hold_s: 2.0
plant:
  airframe: default_quad
  seed: 1

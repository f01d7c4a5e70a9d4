# Zigzag of the LMPC/NMPC paper, Table V: a_max 10.11 m/s², v_max 0.47 m/s, continuous (no stops).
# Constant 0.47 m/s along four legs; each sharp corner (and the start and the stop) changes velocity at
# exactly 10.11 m/s² (89 ms per corner, 47 ms to start and stop), so max‖a‖ = 10.11 and max‖v‖ = 0.47
# exactly; each corner is cut by about 1 cm.
name: zigzag
description: "Paper Table V Zigzag: four legs at 0.47 m/s, sharp corners"
vehicle_model: default_quad
controller:
  type: auto
trajectory:
  type: zigzag
  vertices:
    - [-1.2, -1.0, 1.2]
    - [-0.6, 1.0, 1.8]
    - [0.0, -1.0, 1.2]
    - [0.6, 1.0, 1.8]
    - [1.2, -1.0, 1.2]
  speed_mps: 0.47
  corner_acc_mps2: 10.11
  profile: trapezoid
takeoff_altitude_m: 1.0
start_hold_s: 2.0
end_hold_s: 2.0
plant:
  airframe: default_quad
  seed: 1

# Polygon (agile) of the LMPC/NMPC paper, Table V: a_max 10.1 m/s², v_max 1.1 m/s, a 2 s stop at every vertex.
# Table V's a_max comes from near-instant speed changes; we reproduce it honestly with a trapezoidal speed
# profile whose ramps accelerate at exactly 10.1 m/s² (109 ms each), so max‖a‖ = 10.1 and max‖v‖ = 1.1 exactly.
name: polygon_agile
description: "Paper Table V Polygon (agile): 4 straight segments at 1.1 m/s, 2 s stops at the corners"
vehicle_model: default_quad
controller:
  type: auto
trajectory:
  type: polygon
  vertices:
    - [-1.0, -1.0, 1.0]
    - [1.0, -1.0, 1.5]
    - [1.0, 1.0, 1.0]
    - [-1.0, 1.0, 1.5]
  closed: true
  speed_mps: 1.1
  acc_mps2: 10.1
  stop_s: 2.0
  profile: trapezoid
takeoff_altitude_m: 1.0
start_hold_s: 2.0
end_hold_s: 2.0
plant:
  airframe: default_quad
  seed: 1

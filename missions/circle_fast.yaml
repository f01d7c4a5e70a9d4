# A fast circle: radius 1 m at 2.2 m/s, centripetal acceleration 4.8 m/s² (issue 14: a_max >= 4 m/s²,
# beyond the LMPC's small-angle bound, so the recipe picks the NMPC).
name: circle_fast
description: radius 1 m at 2.2 m/s (4.8 m/s²), three turns
vehicle_model: default_quad
controller:
  type: auto
trajectory:
  type: circle
  centre_enu_m: [0.0, 0.0, 1.5]
  radius_m: 1.0
  speed_mps: 2.2
  turns: 3
takeoff_altitude_m: 1.5
start_hold_s: 2.0
end_hold_s: 1.0
plant:
  airframe: default_quad
  seed: 1

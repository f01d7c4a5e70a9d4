# Hover at 1 m for 10 s: the simplest check of the loop (disturbance estimate, hover thrust, noise).
name: hover
description: "Hold (0, 0, 1) m ENU for 10 s"
vehicle_model: default_quad
controller:
  type: lmpc
trajectory:
  type: hover
  position_enu_m: [0.0, 0.0, 1.0]
  duration_s: 10.0
takeoff_altitude_m: 1.0
start_hold_s: 1.0
end_hold_s: 1.0
plant:
  airframe: default_quad
  seed: 1

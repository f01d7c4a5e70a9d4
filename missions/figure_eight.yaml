# Figure-eight of paper 002 (x = 4 sin t, y = 4 sin t cos t, z = 4 + 0.8 cos 2t) scaled to the room:
# size 1.2 m (there 4 m), vertical amplitude 0.24 m (0.2 x size, as there), period 12 s (there 2 pi s).
# max‖v‖ = 0.89 m/s, max‖a‖ = 0.70 m/s².
name: figure_eight
description: "Paper 002 figure-eight, scaled to a 3 m room, two 12 s periods"
vehicle_model: default_quad
controller:
  type: auto
trajectory:
  type: figure_eight
  centre_enu_m: [0.0, 0.0, 1.5]
  size_m: 1.2
  period_s: 12.0
  repeats: 2
takeoff_altitude_m: 1.0
start_hold_s: 2.0
end_hold_s: 2.0
plant:
  airframe: default_quad
  seed: 1

# A 3 m x 1 m figure-eight flown by model predictive contouring control (seed 000, `controller: mpcc`):
# x = 1.5 sin(w t), y = 0.5 sin(2 w t), w = 2 pi / 8 s. The time-based trajectory (one 8 s period) is only the
# geometry here: the MPCC flies its arc-length path three laps at its own pace (the track ends when it has
# reached the end and slowed down, at the latest after time_limit_factor x the 24 s of the trajectory), and the
# NMPC flies the take-off, the start and the end hold.
name: figure_eight_mpcc
description: "Figure-eight (3 m x 1 m, 8 s period), three laps by MPCC, NMPC approach"
vehicle_model: default_quad
controller:
  type: mpcc
  mpcc:
    approach: nmpc
    time_limit_factor: 3.0
trajectory:
  type: lissajous
  centre_enu_m: [0.0, 0.0, 1.5]
  amplitude_m: [1.5, 0.5, 0.0]
  omega_radps: [0.7853981634, 1.5707963268, 0.0]
  duration_s: 8.0
  repeats: 3
takeoff_altitude_m: 1.0
start_hold_s: 2.0
end_hold_s: 2.0
land: true
plant:
  airframe: default_quad
  seed: 1
seed: 0

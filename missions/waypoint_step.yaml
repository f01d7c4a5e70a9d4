# Way-point step of the LMPC/NMPC paper (Fig. 9, Table VI): the reference jumps 1 m between two way-points
# and back, five times, for rise time / overshoot / settling time. A step is time-critical and infeasible by
# construction (infinite acceleration), so the recipe picks NMPC. `preview: false`: each jump is a goal change
# the controller learns of when it happens (its horizon holds the current goal), as the paper's way-points.
# `mpcflight compare missions/waypoint_step.yaml` prints Table VI beside the paper's; waypoint_step_lag.yaml
# is the same flight with the plant's attitude loop slower than the companion's model (docs/recipe.md).
name: waypoint_step
description: "Fig. 9 / Table VI: 1 m position steps between two way-points, five times"
vehicle_model: default_quad
controller:
  type: auto
time_critical: true
trajectory:
  type: step
  from_enu_m: [-0.5, 0.0, 1.5]
  to_enu_m: [0.5, 0.0, 1.5]
  step_at_s: 1.0
  back_at_s: 9.0
  duration_s: 16.0
  repeats: 5
  preview: false
takeoff_altitude_m: 1.0
start_hold_s: 2.0
end_hold_s: 2.0
plant:
  airframe: default_quad
  seed: 1

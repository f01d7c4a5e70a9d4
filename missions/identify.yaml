# Identification flight: fly it on your vehicle, then `mpcflight identify LOG --out my_vehicle.yaml`
# (docs/identify.md). Hover at 1.5 m, roll/pitch/yaw/thrust doublets, then 2.5 m legs along x and y centred on
# the take-off point at 1 m/s and a 1 m climb: fits the 3 x 3 x 3 m room of the other missions.
name: identify
description: attitude and thrust doublets, then legs for drag; the log feeds `mpcflight identify`
vehicle_model: default_quad
controller:
  type: lmpc
trajectory:
  type: identify
  position_enu_m: [0.0, 0.0, 1.5]
  axes: [roll, pitch, yaw, thrust]
  signal: doublet
  repeats_per_axis: 3
  leg_m: 2.5
  climb_m: 1.0
  leg_speed_mps: 1.0
takeoff_altitude_m: 1.5
start_hold_s: 2.0
end_hold_s: 1.0
plant:
  airframe: default_quad
  seed: 0

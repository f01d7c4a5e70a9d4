# Screw (agile) of the LMPC/NMPC paper, Table V: a_max 0.73 m/s², v_max 1.05 m/s.
# One constant-speed turn of radius 1.45 m climbing 1.8575 m (8.86 s): speed 1.05 m/s along the helix and
# centripetal acceleration r w² = 0.73 m/s² (companion/mission/design.py). The reference starts and ends
# with its cruise speed (a helix has no rest); the start and end holds are at rest.
name: screw_agile
description: "Paper Table V Screw (agile): one climbing turn, a_max 0.73 m/s², v_max 1.05 m/s"
vehicle_model: default_quad
controller:
  type: auto
trajectory:
  type: screw
  centre_enu_m: [0.0, 0.0, 0.5]
  radius_m: 1.45
  climb_m: 1.8575
  turns: 1.0
  speed_mps: 1.05
  start_angle_rad: 0.0
takeoff_altitude_m: 0.5
start_hold_s: 2.0
end_hold_s: 2.0
plant:
  airframe: default_quad
  seed: 1

# Screw (mild) of the LMPC/NMPC paper, Table V: a_max 0.35 m/s², v_max 0.73 m/s.
# One constant-speed turn of radius 1.45 m climbing 2.0382 m (12.79 s): speed 0.73 m/s along the helix and
# centripetal acceleration r w² = 0.35 m/s² (companion/mission/design.py). The reference starts and ends
# with its cruise speed (a helix has no rest); the start and end holds are at rest.
name: screw_mild
description: "Paper Table V Screw (mild): one climbing turn, a_max 0.35 m/s², v_max 0.73 m/s"
vehicle_model: default_quad
controller:
  type: auto
trajectory:
  type: screw
  centre_enu_m: [0.0, 0.0, 0.5]
  radius_m: 1.45
  climb_m: 2.0382
  turns: 1.0
  speed_mps: 0.73
  start_angle_rad: 0.0
takeoff_altitude_m: 0.5
start_hold_s: 2.0
end_hold_s: 2.0
plant:
  airframe: default_quad
  seed: 1

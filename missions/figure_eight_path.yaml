# The room's 3 m x 1 m figure-eight (x = 1.5 sin u, y = 0.5 sin 2u, as missions/figure_eight_mpcc.yaml) as a path:
# 32 way-points of it joined by a closed cubic spline (within 0.3 mm of the curve), re-parameterised by arc length
# (7.74 m a lap). A path has no timing of its own: MPCC flies it at its own pace (controller: mpcc), the time-based
# controllers at speed_mps along it (a trapezoid in s at acc_mps2, laps without stopping). 1.8 m/s is the NMPC's
# fastest constant speed that the recipe finds feasible and the plant flies (docs/mpcc.md, "Against the NMPC").
name: figure_eight_path
description: "Figure-eight (3 m x 1 m) as a 32-point path, three laps"
vehicle_model: default_quad
controller:
  type: nmpc
trajectory:
  type: path
  closed: true
  speed_mps: 1.8
  acc_mps2: 2.0
  repeats: 3
  waypoints_enu_m:
    - [0.0000, 0.0000, 1.5]
    - [0.2926, 0.1913, 1.5]
    - [0.5740, 0.3536, 1.5]
    - [0.8334, 0.4619, 1.5]
    - [1.0607, 0.5000, 1.5]
    - [1.2472, 0.4619, 1.5]
    - [1.3858, 0.3536, 1.5]
    - [1.4712, 0.1913, 1.5]
    - [1.5000, 0.0000, 1.5]
    - [1.4712, -0.1913, 1.5]
    - [1.3858, -0.3536, 1.5]
    - [1.2472, -0.4619, 1.5]
    - [1.0607, -0.5000, 1.5]
    - [0.8334, -0.4619, 1.5]
    - [0.5740, -0.3536, 1.5]
    - [0.2926, -0.1913, 1.5]
    - [0.0000, 0.0000, 1.5]
    - [-0.2926, 0.1913, 1.5]
    - [-0.5740, 0.3536, 1.5]
    - [-0.8334, 0.4619, 1.5]
    - [-1.0607, 0.5000, 1.5]
    - [-1.2472, 0.4619, 1.5]
    - [-1.3858, 0.3536, 1.5]
    - [-1.4712, 0.1913, 1.5]
    - [-1.5000, 0.0000, 1.5]
    - [-1.4712, -0.1913, 1.5]
    - [-1.3858, -0.3536, 1.5]
    - [-1.2472, -0.4619, 1.5]
    - [-1.0607, -0.5000, 1.5]
    - [-0.8334, -0.4619, 1.5]
    - [-0.5740, -0.3536, 1.5]
    - [-0.2926, -0.1913, 1.5]
takeoff_altitude_m: 1.0
start_hold_s: 2.0
end_hold_s: 2.0
land: true
plant:
  airframe: default_quad
  seed: 1
seed: 0

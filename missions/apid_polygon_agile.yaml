name: apid_polygon_agile
description: 'Paper Table V Polygon (agile): 4 straight segments at 1.1 m/s, 2 s stops
  at the corners'
vehicle_model: /tmp/ap_identified.yaml
controller:
  type: auto
trajectory:
  type: polygon
  vertices:
  - - -1.0
    - -1.0
    - 1.0
  - - 1.0
    - -1.0
    - 1.5
  - - 1.0
    - 1.0
    - 1.0
  - - -1.0
    - 1.0
    - 1.5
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

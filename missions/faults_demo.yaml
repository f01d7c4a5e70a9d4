# Hover at 1 m through a sequence of plant faults (docs/faults.md); times are mission time (from Offboard).
#   .venv/bin/mpcflight fly missions/faults_demo.yaml
name: faults_demo
description: "Hold (0, 0, 1) m ENU for 20 s through packet loss, latency, a gust, a weak motor and sensor faults"
vehicle_model: default_quad
controller:
  type: lmpc
trajectory:
  type: hover
  position_enu_m: [0.0, 0.0, 1.0]
  duration_s: 20.0
takeoff_altitude_m: 1.0
start_hold_s: 1.0
end_hold_s: 1.0
plant:
  airframe: default_quad
  seed: 5
  faults:
    - {kind: packet_loss, start_s: 4.0, duration_s: 3.0, loss_pct: 20, burst_len: 3}
    - {kind: latency, start_s: 7.5, duration_s: 2.0, delay_ms: 30, jitter_ms: 10, direction: out}
    - {kind: wind_gust, start_s: 10.0, duration_s: 2.0, peak_mps: 2.0, direction_ned: [0, 1, 0]}
    - {kind: weak_motor, start_s: 13.0, duration_s: 2.0, rotor: 0, thrust_loss_pct: 15}
    - {kind: sensor_outliers, start_s: 15.5, duration_s: 2.0, sensor: mocap, prob_pct: 3, magnitude: 0.3}
    - "sensor_dropout@18+2:sensor=flow"
    - "attitude_slow@20.5+1:divisor=2"

# Lissajous (1) of the LMPC/NMPC paper, Table III: a_max 0.17 m/s², v_max 0.49 m/s.
# One family (x:y:z frequencies 1:2:1, amplitudes 1:1:0.4) scaled in space and time to hit both targets
# (companion/mission/design.py): achieved max‖a‖ = 0.1700 m/s², max‖v‖ = 0.4900 m/s, period 32.98 s.
# Fits a 3 m x 3 m x 3 m room centred on (0, 0, 1.5) m ENU.
name: lissajous_1
description: "Paper Table III Lissajous (1): a_max 0.17 m/s², v_max 0.49 m/s, one period"
vehicle_model: default_quad
controller:
  type: lmpc
  rate_hz: 40
  horizon_steps: 70
trajectory:
  type: lissajous
  centre_enu_m: [0.0, 0.0, 1.5]
  amplitude_m: [1.1503, 1.1503, 0.4601]
  omega_radps: [0.19051, 0.38102, 0.19051]
  phase_rad: [0.7853981634, 1.5707963268, 2.3561944902]
  repeats: 1
takeoff_altitude_m: 1.0
start_hold_s: 2.0
end_hold_s: 2.0
land: true
plant:
  airframe: default_quad
  seed: 1
seed: 0

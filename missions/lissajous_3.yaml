# Lissajous (3) of the LMPC/NMPC paper, Table III: a_max 0.76 m/s², v_max 1.05 m/s.
# One family (x:y:z frequencies 1:2:1, amplitudes 1:1:0.4) scaled in space and time to hit both targets
# (companion/mission/design.py): achieved max‖a‖ = 0.7600 m/s², max‖v‖ = 1.0500 m/s, period 15.81 s.
# Fits a 3 m x 3 m x 3 m room centred on (0, 0, 1.5) m ENU.
name: lissajous_3
description: "Paper Table III Lissajous (3): a_max 0.76 m/s², v_max 1.05 m/s, one period"
vehicle_model: default_quad
controller:
  type: lmpc
  rate_hz: 40
  horizon_steps: 70
trajectory:
  type: lissajous
  centre_enu_m: [0.0, 0.0, 1.5]
  amplitude_m: [1.1815, 1.1815, 0.4726]
  omega_radps: [0.39745, 0.7949, 0.39745]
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

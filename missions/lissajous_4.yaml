# Lissajous (4) of the LMPC/NMPC paper, Table III: a_max 1.48 m/s², v_max 1.47 m/s.
# One family (x:y:z frequencies 1:2:1, amplitudes 1:1:0.4) scaled in space and time to hit both targets
# (companion/mission/design.py): achieved max‖a‖ = 1.4799 m/s², max‖v‖ = 1.4700 m/s, period 11.37 s.
# Fits a 3 m x 3 m x 3 m room centred on (0, 0, 1.5) m ENU.
name: lissajous_4
description: "Paper Table III Lissajous (4): a_max 1.48 m/s², v_max 1.47 m/s, one period"
vehicle_model: default_quad
controller:
  type: lmpc
  rate_hz: 40
  horizon_steps: 70
trajectory:
  type: lissajous
  centre_enu_m: [0.0, 0.0, 1.5]
  amplitude_m: [1.1891, 1.1891, 0.4757]
  omega_radps: [0.55284, 1.10568, 0.55284]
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

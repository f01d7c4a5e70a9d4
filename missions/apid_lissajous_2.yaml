name: apid_lissajous_2
description: "Paper Table III Lissajous (2): a_max 0.37 m/s\xB2, v_max 0.74 m/s, one\
  \ period"
vehicle_model: /tmp/ap_identified.yaml
controller:
  type: lmpc
  rate_hz: 40
  horizon_steps: 70
trajectory:
  type: lissajous
  centre_enu_m:
  - 0.0
  - 0.0
  - 1.5
  amplitude_m:
  - 1.2054
  - 1.2054
  - 0.4821
  omega_radps:
  - 0.27455
  - 0.5491
  - 0.27455
  phase_rad:
  - 0.7853981634
  - 1.5707963268
  - 2.3561944902
  repeats: 1
takeoff_altitude_m: 1.0
start_hold_s: 2.0
end_hold_s: 2.0
land: true
plant:
  airframe: default_quad
  seed: 1
seed: 0

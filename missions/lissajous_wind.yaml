# Lissajous (wind) of the LMPC/NMPC paper, Table V: Lissajous (2) (a_max 0.37 m/s², v_max 0.74 m/s) in wind.
# One family (x:y:z frequencies 1:2:1, amplitudes 1:1:0.4) scaled in space and time to hit both targets
# (companion/mission/design.py): achieved max‖a‖ = 0.3700 m/s², max‖v‖ = 0.7400 m/s, period 22.89 s.
# Fits a 3 m x 3 m x 3 m room centred on (0, 0, 1.5) m ENU.
name: lissajous_wind
description: "Paper Table V Lissajous (wind): Lissajous (2) in a steady ~1.2 m/s wind"
vehicle_model: default_quad
controller:
  type: lmpc
  rate_hz: 40
  horizon_steps: 70
trajectory:
  type: lissajous
  centre_enu_m: [0.0, 0.0, 1.5]
  amplitude_m: [1.2054, 1.2054, 0.4821]
  omega_radps: [0.27455, 0.5491, 0.27455]
  phase_rad: [0.7853981634, 1.5707963268, 2.3561944902]
  repeats: 1
takeoff_altitude_m: 1.0
start_hold_s: 2.0
end_hold_s: 2.0
land: true
plant:
  airframe: default_quad
  seed: 1
  wind:
    mean_ned_mps: [1.2, 0.0, 0.0]  # 1.2 m/s along north (NED x): the paper's ~1.2 m/s emulated wind
seed: 0

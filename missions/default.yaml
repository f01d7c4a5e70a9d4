# The mission `make fly` flies: Lissajous (2) of the LMPC/NMPC paper (Table III: a_max 0.37 m/s², v_max 0.74 m/s),
# one 22.9 s period, short holds: about 32 s from takeoff to the end hold (takeoff ~7 s at 0.8 m/s).
name: default
description: "Lissajous (2), one period: the quick demonstration flight"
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
takeoff_altitude_m: 1.0
start_hold_s: 1.0
end_hold_s: 1.0
land: true
plant:
  airframe: default_quad
  seed: 1
seed: 0

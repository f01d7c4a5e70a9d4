# The sweep mission of Table I / II: Lissajous (2) of the paper (Table III: a_max 0.37 m/s², v_max 0.74 m/s),
# sized down for a 300-flight sweep. The first 10 s of its 22.9 s period reach both maxima; the centre is
# shifted so that the start point is straight above home (take-off is one vertical climb, no transit leg);
# no end hold and no landing (the flight ends with the track). The paper tuned with "position" references
# (only the position reference, everything else at hover), which is what makes short horizons lag.
name: lissajous_table1
description: "Lissajous (2), first 10 s, start above home, no landing: the Table I/II sweep flight"
vehicle_model: default_quad
controller:
  type: lmpc
  rate_hz: 40
  horizon_steps: 70
  reference_mode: position
trajectory:
  type: lissajous
  centre_enu_m: [-0.852340, -1.2054, 1.0]
  amplitude_m: [1.2054, 1.2054, 0.4821]
  omega_radps: [0.27455, 0.5491, 0.27455]
  phase_rad: [0.7853981634, 1.5707963268, 2.3561944902]
  duration_s: 10.0
takeoff_altitude_m: 1.3409
start_hold_s: 1.0
end_hold_s: 0.0
land: false
plant:
  airframe: default_quad
  seed: 1
  mismatch: {mass_scale: 1.1, drag_scale: 1.1}
seed: 0

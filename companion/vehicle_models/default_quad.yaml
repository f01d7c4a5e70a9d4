# Identified by mpcflight.identify.step_response from airframe default_quad:
# attitude tau/gain from 5 deg roll, 5 deg pitch, 10 deg yaw steps; drag = secant at 1 m/s (ENU axes).
# mass scale 1, drag scale 1.
name: default_quad
mass_kg: 1.55
hover_thrust: 0.605107
roll:
  tau_s: 0.15278
  gain: 1.01177
pitch:
  tau_s: 0.15278
  gain: 1.01177
yaw:
  tau_s: 0.436695
  gain: 1.042746
drag_lin_n_per_mps:
- 0.716732
- 0.716732
- 0.4
limits:
  max_tilt_rad: 0.785398
  min_thrust_n: 3.0144
  max_thrust_n: 25.12
  max_speed_mps: 10.0

# The way-point step of waypoint_step.yaml on a vehicle whose attitude loop is slower than the companion's
# model believes: MC_ROLL_P / MC_PITCH_P 4.0 instead of PX4's 6.5 give a first-order tau of 0.249 s
# (python -m mpcflight.identify.step_response, 5 deg steps) against the model's identified 0.153 s. Physical
# vehicles drift from their identified model like this (payload, battery sag, retuned gains). On the nominal
# plant the LMPC and NMPC step responses differ only by their tilt limits (rise, settling) and neither
# overshoots; with this lag the LMPC, held to 0.1415 rad of tilt, overshoots and settles late as in Table VI.
name: waypoint_step_lag
description: "Fig. 9 / Table VI steps, the attitude loop 1.6x slower than the companion's model"
vehicle_model: default_quad
controller:
  type: auto
time_critical: true
trajectory:
  type: step
  from_enu_m: [-0.5, 0.0, 1.5]
  to_enu_m: [0.5, 0.0, 1.5]
  step_at_s: 1.0
  back_at_s: 9.0
  duration_s: 16.0
  repeats: 5
  preview: false
takeoff_altitude_m: 1.0
start_hold_s: 2.0
end_hold_s: 2.0
plant:
  airframe: default_quad
  seed: 1
  params:
    MC_ROLL_P: 4.0
    MC_PITCH_P: 4.0

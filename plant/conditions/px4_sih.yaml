# PX4 SITL SIH (sihsim_quadx) as measured for issue 13, on the plant: what the companion meets on a real PX4.
#   python -m plant --conditions px4_sih            (a packaged name: plant/conditions/<name>.yaml; or a path)
#   mission:  plant: {...}  copies these fields (a mission's plant block is this document)
# docs/conditions.md describes every field.

# PX4 lockstep SITL runs at 0.85-0.993 of wall time depending on load (TIMESYNC): 0.9 around which the rate
# wanders by 4 % (redrawn every 2 s), and 2 ms of per-step timing jitter. Real time only.
clock: {rate: 0.9, jitter: 0.04, period_s: 2.0, step_jitter_ms: 2.0}

# LOCAL_POSITION_NED is EKF2's output: smooth position and velocity, 5-14 cm/s apart from each other, the local
# z at rest up to +-0.39 m off the ground (drawn per seed). The horizontal velocity error is SIH's as measured by
# bench/interop.py: biased by up to 0.3-0.5 m/s for seconds while the position held (a 2 s window of position
# against integrated velocity departed by up to 0.87 m/s); the rest are the defaults (docs/conditions.md).
sensors:
  local_position: {source: estimator, vel_error_std_mps: [0.35, 0.35, 0.05], vel_error_tau_s: 4.0}

# PX4 starts facing north: NED yaw 0.
initial: {pos_ned_m: [0.0, 0.0, 0.0], yaw_rad: 0.0}

# SIH hovers at MPC_THR_HOVER 0.5; the packaged vehicle model (and default_quad) says 0.605. More thrust per
# unit command: 0.605 / 0.5. The plant reports MPC_THR_HOVER 0.5 from the scaled airframe.
mismatch: {thrust_scale: 1.21}

params:
  # SIH's attitude loop answers in tau 0.17-0.19 s (the default 0.153 s): a lower attitude P gain gives
  # tau 0.182 s with the scaled thrust (python -m mpcflight.identify.step_response's fit).
  MC_ROLL_P: 5.4
  MC_PITCH_P: 5.4
  # PX4's horizontal velocity loop (mc_pos_control's defaults, read from SIH's ULog; the plant's own defaults,
  # tuned for default_quad, are 3.0 / 1.2 / 0.2 and MPC_XY_P 1.0): a velocity setpoint is answered ~0.6 s late
  # (first order + dead time fitted on gates_velocity_mpc: PX4 SIH 0.56-0.66 s, the plant with these 0.66 s,
  # without them 0.42 s). A velocity-command MPC that ignores the lag rings against it (docs/velocity_mpc.md).
  MPC_XY_P: 0.95
  MPC_XY_VEL_P_ACC: 1.8
  MPC_XY_VEL_I_ACC: 0.4
  MPC_XY_VEL_D_ACC: 0.2
  # ~90 ms of dead time between a setpoint and its effect. The plant applies it in lockstep only
  # (SIM_LKS_DELAY_US); in real time the link's own delay is all there is.
  SIM_LKS_DELAY_US: 90000

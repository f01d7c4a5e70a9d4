# The paper's quadrotor (modified Helipal Storm Drone-4 v3): 1.55 kg, 21 cm centre to propeller, quad X.
# Calibrated, not measured: full collective thrust gives ~6.4 m/s^2 of climb acceleration above hover
# (max_thrust = 4 k_f w_max^2 = 25.12 N, hover_thrust_norm = 0.605), and at full thrust tilted to hold
# altitude the drag limits level speed to ~10.0 m/s (tilt ~48 deg). k_m / k_f = 0.0159 m.
# Near hover the linear drag (body + rotor) is ~0.37 N/(m/s) per kg, a typical identified value.
name: default_quad
mass_kg: 1.55
inertia_kgm2: [0.017, 0.017, 0.029]
arm_length_m: 0.21
# PX4 quad X motor order; spin +1 = CCW seen from above (yaw reaction torque +k_m w^2 about body z, FRD).
# x = y = 0.21 / sqrt(2) = 0.1485 m.
rotors:
  - {position_frd_m: [0.1485, 0.1485, 0.0], spin: 1}    # 1 front-right, CCW
  - {position_frd_m: [-0.1485, -0.1485, 0.0], spin: 1}  # 2 rear-left, CCW
  - {position_frd_m: [0.1485, -0.1485, 0.0], spin: -1}  # 3 front-left, CW
  - {position_frd_m: [-0.1485, 0.1485, 0.0], spin: -1}  # 4 rear-right, CW
thrust_coeff_n_per_radps2: 6.28e-6
torque_coeff_nm_per_radps2: 1.0e-7
motor_tau_s: 0.025
rotor_speed_max_radps: 1000.0
rotor_speed_min_radps: 120.0
drag_lin_n_per_mps: [0.10, 0.10, 0.15]
drag_quad_n_per_mps2: [0.15, 0.15, 0.25]
rotor_drag_coeff: 1.5e-4

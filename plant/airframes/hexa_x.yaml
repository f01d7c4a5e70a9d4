# A hexarotor X (PX4 hexa_x motor order) with the default quad's motors: shows that any rotor count works.
# Rotors at 0.25 m; spin +1 = CCW seen from above. max_thrust = 6 * 6.28e-6 * 1000^2 = 37.7 N.
name: hexa_x
mass_kg: 2.2
inertia_kgm2: [0.03, 0.03, 0.055]
arm_length_m: 0.25
rotors:
  - {position_frd_m: [0.0, 0.25, 0.0], spin: -1}       # 1 right, CW
  - {position_frd_m: [0.0, -0.25, 0.0], spin: 1}       # 2 left, CCW
  - {position_frd_m: [0.2165, -0.125, 0.0], spin: -1}  # 3 front-left, CW
  - {position_frd_m: [-0.2165, 0.125, 0.0], spin: 1}   # 4 rear-right, CCW
  - {position_frd_m: [0.2165, 0.125, 0.0], spin: 1}    # 5 front-right, CCW
  - {position_frd_m: [-0.2165, -0.125, 0.0], spin: -1} # 6 rear-left, CW
thrust_coeff_n_per_radps2: 6.28e-6
torque_coeff_nm_per_radps2: 1.0e-7
motor_tau_s: 0.025
rotor_speed_max_radps: 1000.0
rotor_speed_min_radps: 120.0
drag_lin_n_per_mps: [0.12, 0.12, 0.18]
drag_quad_n_per_mps2: [0.18, 0.18, 0.30]
rotor_drag_coeff: 1.5e-4

# A heavier, slower quad X for model-mismatch runs: 2.4 kg, 25 cm arms, bigger props, slower motors.
# max_thrust = 4 * 1.0e-5 * 1000^2 = 40 N, hover_thrust_norm = 0.588; rotors omitted -> quad X from arm_length_m.
name: heavy_quad
mass_kg: 2.4
inertia_kgm2: [0.032, 0.032, 0.055]
arm_length_m: 0.25
thrust_coeff_n_per_radps2: 1.0e-5
torque_coeff_nm_per_radps2: 1.8e-7
motor_tau_s: 0.04
rotor_speed_max_radps: 1000.0
rotor_speed_min_radps: 110.0
drag_lin_n_per_mps: [0.15, 0.15, 0.22]
drag_quad_n_per_mps2: [0.2, 0.2, 0.33]
rotor_drag_coeff: 2.0e-4

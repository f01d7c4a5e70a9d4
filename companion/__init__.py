"""The onboard companion: MAVLink link, EKF disturbance observer, MPC, missions."""

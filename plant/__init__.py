"""SITL-style plant: emulated PX4-like autopilot, multirotor dynamics, sensors, MAVLink endpoint."""

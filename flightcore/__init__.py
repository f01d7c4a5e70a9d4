"""What plant and companion share: frame conversions, PX4 constants, run-log conventions."""

"""Which tests must run alone: those judged on the wall clock.

``make test`` runs the suite in two passes: everything else on every core (pytest-xdist: lockstep flights and
unit tests do not care how loaded the machine is), then these, one at a time, so that real-time deadlines,
failsafe timings and process kills are measured on a machine that is not also running another flight.
"""

from __future__ import annotations

import pytest
from hypothesis import settings

# Property tests are judged on what they find, never on how fast an example ran: Hypothesis' default 200 ms
# deadline fails them on a busy machine (two CPU-bound processes beside the suite stretch an example 3-10x).
# Hangs are pytest-timeout's to catch.
settings.register_profile("mpcflight", deadline=None)
settings.load_profile("mpcflight")

# Whole files of real-time flights and wall-clock protocol timing.
SERIAL_MODULES = {
    "test_companion_restart.py",  # SIGKILL + failsafe on the wall clock, restart on the same ports
    "test_companion_safety.py",  # Ctrl-C and a dead autopilot in real time
    "test_log_crash.py",  # a process killed a moment into a flight
    "test_plant_failsafe.py",  # failsafe within 1.1 s of the last setpoint
    "test_plant_flight.py",  # MAVSDK and pymavlink flights in real time
    "test_plant_lockstep.py",  # the wall-clock fallback timeout
    "test_plant_protocol.py",  # command retries and stream rates on the wall clock
    "test_plant_robustness.py",
    "test_signing_plant.py",
}
# Single real-time tests in files that are otherwise lockstep.
SERIAL_TESTS = {
    "test_fly_e2e.py::test_realtime_flight_counts_and_logs_every_deadline_miss",
    "test_companion_faults.py::test_real_time_hold_that_cannot_get_through_is_done_by_the_autopilot_failsafe_then_resumed",
    "test_delayed_link_flights.py::test_realtime_latency_on_a_moving_reference_needs_no_ekf_reset",
    # binds PX4 SITL's own ports (14540, 14550, 14580, 18570): alone, so no parallel plant can want them
    "test_plant_defaults.py::test_python_m_plant_with_no_arguments_talks_px4_sitl_on_the_default_ports",
}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        module = item.path.name
        if module in SERIAL_MODULES or f"{module}::{item.name}" in SERIAL_TESTS:
            item.add_marker(pytest.mark.serial)

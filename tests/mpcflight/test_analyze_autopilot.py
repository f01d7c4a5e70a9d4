"""`analyze` on a real autopilot's run log (issue 13, items 5 and 11): the duration is the flight's, not the
autopilot's boot clock, and the modes are named by the autopilot that sent the heartbeat.

The log is what ``mpcflight run`` writes against a PX4 or ArduCopter booted an hour before: the companion's
own log (no plant, no truth), stamped with the autopilot's clock, which the companion does not know before the
first stamped message (its connect event and the first heartbeat are at log time 0, the rest from ~3458 s).
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from companion.control.types import ControlOutput
from companion.flight.log import CompanionLog
from flightcore import px4
from mpcflight.analysis.summary import format_summary, summarize
from tests.mpcflight.test_log_synth import MODEL

BOOT_S = 3458.0  # the autopilot's clock when the companion connected (PX4 SITL booted about an hour before)
FLIGHT_S = 20.0
ARDUPILOT, PX4, GCS = 3, 12, 8
COPTER_GUIDED, COPTER_LAND, COPTER_STABILIZE = 4, 9, 0


def _run_log(tmp_path: Path, autopilot: int, modes: list[tuple[float, int, bool]]) -> Path:
    """A companion-only log: events and a heartbeat at 0, then telemetry and the flight on the autopilot's clock.

    ``modes``: (flight time s, custom mode, armed) from then on, sent as 1 Hz heartbeats."""
    path = tmp_path / "run.mcap"
    log = CompanionLog(path, {"run": {"mission": "hover", "controller": "lmpc", "seed": "0", "lockstep": "False",
                                      "url": "udpin:127.0.0.1:14540"}})

    def heartbeat(t: float) -> mav.MAVLink_heartbeat_message:
        mode, armed = next((m, a) for s, m, a in reversed(modes) if s <= t)
        base = 1 | (128 if armed else 0)
        return mav.MAVLink_heartbeat_message(2, autopilot, base, mode, 4, 3)

    log.event(0.0, "connect", "connected to the autopilot")  # before its clock is known: stamped 0
    log.mavlink(0.0, heartbeat(0.0))
    log.mavlink(0.0, mav.MAVLink_heartbeat_message(6, GCS, 0, 0, 4, 3))  # a ground station: names no modes
    ekf = SimpleNamespace(pos_enu_m=np.array([0.0, 0.0, 1.0]), vel_enu_mps=np.zeros(3), att_rad=np.zeros(3),
                          dist_enu_n=np.zeros(3), P=np.eye(12) * 1e-4,
                          counters=SimpleNamespace(accepted=0, rejected=0), model=MODEL)
    out = ControlOutput(att_cmd_rad=np.zeros(3), thrust_n=15.2, thrust_norm=0.6, predicted_pos_enu_m=None,
                        predicted_inputs=None, status="solved", solver_iterations=5, solve_time_s=0.002,
                        fallback_level=0, fallback_reason="", controller="lmpc")
    for k in range(round(FLIGHT_S / 0.025) + 1):
        tau = k * 0.025
        t = BOOT_S + tau
        ms = round(t * 1000)
        if k % 2 == 0:
            log.mavlink(t, mav.MAVLink_local_position_ned_message(ms, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0))
        if k % 40 == 0:
            log.mavlink(t, heartbeat(tau))
        phase = "track" if 2.0 <= tau < FLIGHT_S - 2.0 else "start_hold"
        window = SimpleNamespace(pos_enu_m=[np.array([0.0, 0.0, 1.0])], vel_enu_mps=[np.zeros(3)],
                                 acc_enu_mps2=[np.zeros(3)], yaw_rad=[0.0], phase=[phase])
        log.reference(t, tau, window)
        log.control(t, out, deadline_miss=False, late_s=0.0)
        log.estimate(t, ekf)
    log.event(BOOT_S + FLIGHT_S, "land", "mission complete: landing")
    log.close()
    return path


def test_a_run_log_on_an_autopilot_clock_an_hour_old_reports_the_flights_duration(tmp_path: Path) -> None:
    s = summarize(_run_log(tmp_path, PX4, [(0.0, px4.OFFBOARD_MODE, True)]))
    assert s.duration_s == pytest.approx(FLIGHT_S, abs=1e-6)  # not 3478 s: the boot clock is no flight
    text = format_summary(s)
    assert "20.00 s" in text and "3478" not in text
    assert [m.mode for m in s.mode_changes] == ["OFFBOARD"]  # PX4's heartbeat: PX4's names


def test_arducopter_modes_are_named_by_arducopter(tmp_path: Path) -> None:
    modes = [(0.0, COPTER_STABILIZE, False), (1.0, COPTER_GUIDED, True), (15.0, COPTER_LAND, True),
             (19.0, COPTER_LAND, False)]
    s = summarize(_run_log(tmp_path, ARDUPILOT, modes))
    assert [(m.mode, m.armed) for m in s.mode_changes] == [
        ("STABILIZE", False), ("GUIDED", True), ("LAND", True), ("LAND", False)]
    assert "STABILIZE (disarmed) → GUIDED → LAND → LAND (disarmed)" in format_summary(s)


def test_mode_names_by_autopilot() -> None:
    from mpcflight.analysis.summary import autopilot_mode_name

    assert autopilot_mode_name(ARDUPILOT, 2, 20) == "GUIDED_NOGPS"
    assert autopilot_mode_name(ARDUPILOT, 2, 17) == "BRAKE"
    assert autopilot_mode_name(ARDUPILOT, 2, 5) == "LOITER"
    assert autopilot_mode_name(ARDUPILOT, 2, 99) == "MODE_99"
    assert autopilot_mode_name(PX4, 2, px4.HOLD_MODE) == "AUTO.LOITER"

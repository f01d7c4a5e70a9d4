"""The companion's flight loop in named parts (issue 16): no class of the loop over 300 lines, no module left
behind at the old paths, and the end of a flight, not its words, deciding the outcome and the exit code."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from companion.flight.outcome import FlightEnd, FlightOutcome
from mpcflight.reporting import report_outcome

REPO = Path(__file__).resolve().parents[2]
FLIGHT = REPO / "companion" / "flight"
MAX_CLASS_LINES = 300


def test_no_class_of_the_flight_loop_is_over_300_lines():
    sizes = {}
    for path in sorted(FLIGHT.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ClassDef):
                sizes[f"{path.name}:{node.name}"] = node.end_lineno - node.lineno + 1
    assert "companion.py:Companion" in sizes
    too_long = {name: n for name, n in sizes.items() if n >= MAX_CLASS_LINES}
    assert not too_long, too_long


def test_the_loop_lives_in_companion_flight_only():
    for old in ("app.py", "flight_log.py", "progress.py"):
        assert not (REPO / "companion" / old).exists(), f"companion/{old} moved to companion/flight/"


@pytest.mark.parametrize(("end", "details", "reason"), [
    (FlightEnd.LANDED, (), "landed and disarmed"),
    (FlightEnd.FAULT_LANDED, ("position stale",), "fault (position stale): landed and disarmed, mission abandoned"),
    (FlightEnd.OFFBOARD_REFUSED_BEFORE_ARMING, (4, "GUIDED"), "offboard refused (MAV_RESULT 4): GUIDED before arming"),
    (FlightEnd.ARMING_REFUSED, (1, ": PreArm: {x}"), "arming refused (MAV_RESULT 1: PreArm: {x})"),
    (FlightEnd.NO_FRESH_STATE, ("link lost",), "no fresh state: link lost"),
])
def test_a_flight_end_reads_as_its_reason(end, details, reason):
    assert end.text(*details) == reason


def test_the_end_decides_the_exit_code():
    codes = {end: end.exit_code for end in FlightEnd}
    assert {end for end, code in codes.items() if code == 0} == {FlightEnd.MISSION_COMPLETE, FlightEnd.LANDED}
    assert codes[FlightEnd.STOPPED_LANDED] == 130
    assert all(code == 1 for end, code in codes.items() if end not in
               (FlightEnd.MISSION_COMPLETE, FlightEnd.LANDED, FlightEnd.STOPPED_LANDED))
    stopped = FlightEnd.STOPPED_LANDED
    assert report_outcome(FlightOutcome(stopped.ok, stopped.text(), end=stopped)) == 130
    assert report_outcome(FlightOutcome(True, "landed and disarmed", end=FlightEnd.LANDED)) == 0
    assert report_outcome(FlightOutcome(False, "the autopilot was not ready within 5 s")) == 1, "an error: 1"

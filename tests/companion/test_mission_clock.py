"""The mission clock (companion/flight/mission_clock.py): the identity for time-based controllers; for a contouring
one the reference's time held inside the track until the MPCC is done or the time limit passes, then the end
hold and the landing on the reference's own time. And the selection of a contouring mission: approach, MPCC over
the track, approach, the MPCC handed the path when it takes over."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from companion.control.types import ReferenceWindow
from companion.flight.mission_clock import MissionClock
from companion.flight.progress import contouring_status
from companion.flight.selection import ControllerSelection
from companion.mission.paths import contouring_path
from companion.mission.reference import mission_reference
from companion.mission.schema import parse_mission
from companion.model.vehicle_model import load_vehicle_model

SQUARE_MPCC = """
name: square_mpcc
controller: {type: mpcc, mpcc: {approach: nmpc, time_limit_factor: 2.0}}
trajectory:
  type: path
  waypoints_enu_m: [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.0], [0.0, 1.0, 1.0]]
  closed: true
  speed_mps: 0.5
  acc_mps2: 0.5
start_hold_s: 1.0
end_hold_s: 1.0
"""


def _reference():
    mission = parse_mission(SQUARE_MPCC)
    return mission, mission_reference(mission)


def test_the_identity_clock_returns_what_it_is_given():
    clock = MissionClock()
    tau = np.array([0.0, 0.05, 0.1])
    assert clock.times(tau) is tau  # the very array: a time-based flight samples what it sampled before
    assert clock.at(12.345) == 12.345 and not clock.holds
    assert clock.note(1e6, done=True) is None and clock.ended is None  # nothing ends a time-based track


def test_the_reference_is_held_inside_the_track_until_the_mpcc_is_done():
    _, ref = _reference()
    t0, t1 = ref.track_start_s, ref.track_end_s
    clock = MissionClock.contouring(t0, t1, 2.0)
    assert clock.at(0.5 * t0) == 0.5 * t0 and clock.at(t0 + 1.0) == t0 + 1.0  # the flight's own time till the end
    late = t1 + 5.0  # the MPCC is slower than the trajectory: still the track
    assert t1 - 1e-9 < clock.at(late) < t1 and ref.phase_at(clock.at(late))[0] == "track"
    horizon = clock.times(late - 1.0 + 0.05 * np.arange(40))
    assert np.all(np.diff(horizon) >= 0.0) and horizon.max() < t1
    assert clock.note(late, done=False) is None
    end = clock.note(late, done=True)
    assert end is not None and end.reason == "done" and end.flown_s == pytest.approx(late - t0)
    assert clock.at(late) == pytest.approx(t1) and ref.phase_at(clock.at(late + 0.05))[0] == "end_hold"
    assert clock.at(late + 0.3) - clock.at(late) == pytest.approx(0.3)  # on from the track's end at one s a s
    assert clock.at(late + ref.duration_s - t1 + 0.01) > ref.duration_s  # the mission's end: landing
    assert clock.note(late + 1.0, done=True) is None and clock.ended is end  # ended once


def test_an_mpcc_done_early_jumps_the_reference_forward():
    _, ref = _reference()
    t0, t1 = ref.track_start_s, ref.track_end_s
    clock = MissionClock.contouring(t0, t1, 2.0)
    tau = t0 + 0.4 * (t1 - t0)
    assert clock.note(tau, done=True) is not None
    assert clock.at(tau + 0.05) == pytest.approx(t1 + 0.05)
    assert list(ref.phase_at(clock.times(tau + 0.05 * np.arange(1, 4)))) == ["end_hold"] * 3


def test_the_time_limit_ends_a_track_the_mpcc_does_not_finish():
    clock = MissionClock.contouring(4.0, 14.0, 3.0)
    assert clock.time_limit_s == pytest.approx(34.0)
    assert clock.note(34.0, done=False) is None and clock.holds
    end = clock.note(34.05, done=False)
    assert end is not None and end.reason == "time limit" and end.flown_s == pytest.approx(30.05)
    assert clock.at(34.05) == pytest.approx(14.0) and not clock.holds


@pytest.mark.parametrize(("t0", "t1", "factor"), [(5.0, 5.0, 2.0), (0.0, math.inf, 2.0), (0.0, 10.0, 0.5)])
def test_a_contouring_clock_refuses_an_empty_track_or_a_limit_below_its_duration(t0, t1, factor):
    with pytest.raises(ValueError):
        MissionClock.contouring(t0, t1, factor)


def test_the_progress_line_says_the_lap_the_distance_into_it_and_the_contour_error():
    state = SimpleNamespace(progress_m=12.9, length_m=8.8, end_m=26.4, lap=1, contour_m=0.032)
    assert contouring_status(state) == "lap 2/3, 4.1 m of 8.8 m, contour 3.2 cm"
    at_end = SimpleNamespace(progress_m=26.4, length_m=8.8, end_m=26.4, lap=3, contour_m=0.0)
    assert contouring_status(at_end).startswith("lap 3/3, 8.8 m of 8.8 m")


def test_a_contouring_mission_flies_approach_mpcc_approach_and_hands_the_mpcc_its_path():
    mission, ref = _reference()
    sel = ControllerSelection(mission, load_vehicle_model(mission.vehicle_model_path()), lockstep=True)
    assert sel.kinds == ("nmpc", "mpcc") and sel.contouring_kind == "mpcc" and sel.active == "nmpc"
    track = ref.pieces[ref.labels.index("track")]
    path = contouring_path(track)
    plan = sel.plan_segments(ref.track_start_s, ref.duration_s, path)
    assert [(s.controller, s.t0_s, s.t1_s) for s in plan] == [
        ("nmpc", 0.0, ref.track_start_s), ("mpcc", ref.track_start_s, pytest.approx(ref.track_end_s)),
        ("nmpc", pytest.approx(ref.track_end_s), ref.duration_s)]
    clock = MissionClock.contouring(ref.track_start_s, ref.track_end_s, 2.0)
    assert sel.wanted_at(clock.at(ref.track_end_s + 3.0)) == "mpcc"  # held: still the MPCC's
    assert sel.contouring_state is None  # the approach flies
    sel.switch("mpcc", 0.0)
    cfg = sel.cfg
    start = ref.sample(ref.track_start_s).pos_enu_m[0]
    window = ReferenceWindow.hover(start, cfg.horizon_steps, cfg.dt_s, t0_s=ref.track_start_s, yaw_rad=0.0)
    x0 = np.array([*start, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    out = sel.chain.solve(x0, np.zeros(3), window)
    assert out.fallback_level == 0, out.fallback_reason  # it has its path: no "no path to follow"
    state = sel.contouring_state
    assert state is not None and state.end_m == pytest.approx(path[1]) and abs(state.progress_m) < 0.05
    sel.switch("nmpc", 0.0)
    assert sel.contouring_state is None


def test_progress_just_behind_the_start_is_the_first_lap():
    behind = SimpleNamespace(progress_m=-0.05, length_m=8.8, end_m=17.6, lap=-1, contour_m=0.01)
    assert contouring_status(behind) == "lap 1/2, -0.1 m of 8.8 m, contour 1.0 cm"

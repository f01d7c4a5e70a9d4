"""Gate passes (mpcflight.analysis.gate_passes): each gate's opening crossed forwards and in order, on synthetic
logs of missions/gates.yaml placed at a take-off point the analysis has to find (a truth 10 cm above the
reference, one bumped over a gate, one flown backwards), and on a short real lockstep flight of that mission."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.mission.schema import MissionError, load_mission, parse_mission
from mpcflight.analysis.gate_passes import GateSpec, gate_passes
from mpcflight.analysis.summary import format_summary, summarize
from mpcflight.cli import main
from mpcflight.fly import FlyOptions, fly_in_process
from tests.mpcflight.test_log_synth import Flight, Reference, Truth, hover_flight, write_flight

ROOT = Path(__file__).resolve().parents[2]
GATES = ROOT / "missions" / "gates.yaml"
TAKEOFF = np.array([0.4, -0.3, 0.02])  # where the vehicle took off: the mission's origin
HOLD = 1.0
ABOVE = 0.1  # the truth flies this far above the reference


def _gates_yaml(opening_m: float | None = None) -> str:
    doc = yaml.safe_load(GATES.read_text())
    if opening_m is not None:
        for gate in doc["trajectory"]["gates"]:
            gate["opening_m"] = opening_m
    return yaml.safe_dump({**doc, "start_hold_s": HOLD, "end_hold_s": HOLD}, sort_keys=False)


def _flight(text: str, truth_of: Callable[[float, Callable[[float], np.ndarray]], np.ndarray]) -> tuple[Flight, list]:
    """The mission's reference placed at TAKEOFF; the truth ``truth_of(t, ref_pos)``. Also: the gate crossing
    instants of the reference (log time)."""
    track = parse_mission(text, check_vehicle_model=False).trajectory_obj()
    end = HOLD + track.duration_s

    def phase(t: float) -> str:
        return "start_hold" if t < HOLD else "track" if t < end else "end_hold"

    def ref_pos(t: float) -> np.ndarray:
        return track.sample(min(max(t - HOLD, 0.0), track.duration_s)).pos_enu_m[0] + TAKEOFF

    def ref(t: float) -> Reference:
        s = track.sample(min(max(t - HOLD, 0.0), track.duration_s))
        return Reference(s.pos_enu_m[0] + TAKEOFF, s.vel_enu_mps[0] if phase(t) == "track" else np.zeros(3),
                         phase(t))

    knots = [HOLD + float(k) for k in track.path.knots_s[1:-1]]  # type: ignore[attr-defined]
    return Flight(end + HOLD, truth=lambda t: Truth(truth_of(t, ref_pos)), reference=ref, mission_yaml=text), knots


def test_a_truth_through_every_gate_passes_them_all_in_order(tmp_path: Path, capsys) -> None:
    flight, knots = _flight(_gates_yaml(), lambda t, ref: ref(t) + np.array([0.0, 0.0, ABOVE]))
    log = write_flight(tmp_path, flight)
    s = summarize(log)
    g = s.gate_passes
    assert g is not None and s.warnings == () and g.source == "plant"
    assert g.offset_enu_m == pytest.approx(tuple(TAKEOFF), abs=1e-3)  # found from the reference alone
    assert (g.passed, g.total, g.in_order) == (4, 4, True)
    for gate, t_knot in zip(g.gates, knots, strict=True):
        assert gate.passed and gate.crossings >= 1
        assert gate.t_s == pytest.approx(t_knot, abs=0.02)
        assert gate.vertical_m == pytest.approx(ABOVE, abs=2e-3) and gate.lateral_m == pytest.approx(0.0, abs=2e-3)
        assert gate.margin_m == pytest.approx(0.3 - ABOVE, abs=2e-3)
    assert g.min_margin_m == pytest.approx(0.3 - ABOVE, abs=2e-3)
    assert re.search(r"^ *gates +4/4 passed in order, min margin 2\d\.\d cm", format_summary(s), re.M)
    # a smaller opening: 10 cm above the centre is outside a 15 cm square
    above, _ = _flight(_gates_yaml(0.15), lambda t, ref: ref(t) + np.array([0.0, 0.0, ABOVE]))
    s = summarize(write_flight(tmp_path / "small", above))
    g = s.gate_passes
    assert g is not None and g.passed == 0 and not g.in_order
    assert all(x.margin_m == pytest.approx(0.075 - ABOVE, abs=2e-3) for x in g.gates)
    out = tmp_path / "a.json"
    assert main(["analyze", str(log), "--json", str(out), "--no-recipe"]) == 0
    run = json.loads(out.read_text())["runs"][0]["summary"]["gate_passes"]
    assert run["in_order"] is True and [x["passed"] for x in run["gates"]] == [True] * 4
    assert "4/4 passed in order" in capsys.readouterr().out


def test_a_gate_missed_by_more_than_its_opening_is_not_passed(tmp_path: Path) -> None:
    _, knots = _flight(_gates_yaml(), lambda t, ref: ref(t))
    bump = knots[2]  # 0.5 m up around the third gate's crossing (the half opening is 0.3 m)

    def truth(t: float, ref: Callable[[float], np.ndarray]) -> np.ndarray:
        return ref(t) + np.array([0.0, 0.0, 0.5 * math.exp(-(((t - bump) / 0.3) ** 2))])

    bumped, _ = _flight(_gates_yaml(), truth)
    s = summarize(write_flight(tmp_path, bumped))
    g = s.gate_passes
    assert g is not None and [x.passed for x in g.gates] == [True, True, False, True]
    assert g.passed == 3 and not g.in_order
    missed = g.gates[2]
    assert missed.vertical_m == pytest.approx(0.5, abs=0.01) and missed.margin_m == pytest.approx(-0.2, abs=0.01)
    assert "3/4 passed, not in order" in format_summary(s) and "(missed: gate 2)" in format_summary(s)
    assert g.completion_time_s is None and s.completion_time_s is None  # a missed gate: not completed
    assert "flight time not completed" in " ".join(format_summary(s).split())


@pytest.mark.parametrize("lag_s", [0.0, 1.5])
def test_the_flight_time_runs_until_the_end_point_after_the_last_gate(tmp_path: Path, lag_s: float) -> None:
    """Seed 003's flight time: a vehicle that lags its reference by lag_s completes lag_s later."""
    flight, knots = _flight(_gates_yaml(), lambda t, ref: ref(t - lag_s))
    s = summarize(write_flight(tmp_path, flight))
    g = s.gate_passes
    assert g is not None and g.in_order and g.completion_time_s is not None
    track_s = parse_mission(_gates_yaml(), check_vehicle_model=False).trajectory_obj().duration_s
    # it enters the arrival ball shortly before the reference's end (the last 0.2 m of a slowing path)
    assert track_s + lag_s - 1.5 < g.completion_time_s < track_s + lag_s
    assert g.completion_time_s > knots[-1] - HOLD + lag_s  # after the last gate
    assert s.completion_time_s == g.completion_time_s


def test_a_crossing_against_the_gate_normal_does_not_count(tmp_path: Path) -> None:
    """The lap flown backwards (the reference still forwards, for the placement): every opening is crossed,
    the wrong way."""
    flight, _ = _flight(_gates_yaml(), lambda t, ref: ref(t))
    end = flight.duration_s
    backwards, _ = _flight(_gates_yaml(), lambda t, ref: ref(end - t))
    g = summarize(write_flight(tmp_path, backwards)).gate_passes
    assert g is not None and g.passed == 0 and not g.in_order
    assert all(x.backward >= 1 and not x.passed for x in g.gates)


def test_crossings_in_order_and_direction_from_positions() -> None:
    """Two gates on the same plane x = 0, one facing east at y = 0, one facing west at y = 2: a loop east
    through the first and back west through the second passes both; flown the other way round, neither."""
    gates = [GateSpec((0.0, 0.0, 1.0), 0.0, 0.6), GateSpec((0.0, 2.0, 1.0), math.pi, 0.6)]
    a = np.linspace(-math.pi / 2 - 0.2, 3 * math.pi / 2 - 0.2, 401)  # radius 1 round (0, 1), anticlockwise
    pos = np.column_stack([np.cos(a), 1.0 + np.sin(a), np.full_like(a, 1.0)])
    t = np.linspace(0.0, 4.0, len(a))
    g = gate_passes(gates, t, pos, np.zeros(3))
    assert g.in_order and g.passed == 2
    assert g.gates[0].t_s == pytest.approx(4.0 * 0.2 / (2 * math.pi), abs=0.01)
    assert g.gates[1].t_s == pytest.approx(2.0 + 4.0 * 0.2 / (2 * math.pi), abs=0.01)
    assert g.gates[1].margin_m == pytest.approx(0.3, abs=1e-3)
    g = gate_passes(gates, t, pos[::-1], np.zeros(3))
    assert g.passed == 0 and not g.in_order and all(x.backward == 1 for x in g.gates)
    g = gate_passes(list(reversed(gates)), t[50:], pos[50:], np.zeros(3))  # the west gate first: then east
    assert g.passed == 1 and not g.in_order  # its east crossing was before the cut


def test_no_gate_passes_for_other_missions_and_opening_is_validated(tmp_path: Path) -> None:
    s = summarize(write_flight(tmp_path, hover_flight(3.0)))
    assert s.gate_passes is None and not re.search(r"^ *gates ", format_summary(s), re.M)
    assert parse_mission(_gates_yaml(1.2), check_vehicle_model=False).trajectory.gates[0].opening_m == 1.2
    assert parse_mission(_gates_yaml(), check_vehicle_model=False).trajectory.gates[0].opening_m == 0.6
    for bad in (0.0, 10.5):
        with pytest.raises(MissionError, match="opening_m"):
            parse_mission(_gates_yaml(bad), check_vehicle_model=False)


@pytest.mark.slow
def test_lockstep_flight_of_the_gates_mission_passes_all_four_in_order(tmp_path: Path) -> None:
    doc = {**yaml.safe_load(GATES.read_text()), "start_hold_s": 1.0, "end_hold_s": 1.0, "land": False}
    path = tmp_path / "gates.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    result = fly_in_process(load_mission(path), path, FlyOptions(log_dir=tmp_path / "logs", progress=False))
    assert result.returncode == 0 and result.summary is not None
    g = result.summary.gate_passes
    assert g is not None and g.source == "plant"
    assert (g.passed, g.total, g.in_order) == (4, 4, True)
    assert g.offset_enu_m == pytest.approx((0.0, 0.0, 0.0), abs=0.02)  # it took off at the local origin
    assert g.min_margin_m is not None and g.min_margin_m > 0.15

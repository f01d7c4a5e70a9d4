"""Path metrics (mpcflight.analysis.path_metrics): contour error, lap times and progress against the mission's
placed path, on synthetic logs whose answers follow from their definition (a circle flown 3 cm outside, placed
at a take-off point the analysis has to find), and on a short real lockstep flight of a closed figure-eight."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from companion.mission.paths import ArcLengthPath
from companion.mission.schema import load_mission, parse_mission
from companion.model.vehicle_model import load_vehicle_model
from companion.recipe.contouring import contouring_plan
from mpcflight.analysis.path_metrics import fit_offset, mission_geometry, project_sequence
from mpcflight.analysis.summary import format_summary, summarize
from mpcflight.analysis.tables import run_row
from mpcflight.cli import main
from mpcflight.fly import FlyOptions, fly_in_process
from tests.mpcflight.test_log_synth import Flight, Reference, Truth, hover_flight, write_flight

ROOT = Path(__file__).resolve().parents[2]
MODEL = load_vehicle_model("default_quad")
RADIUS, PERIOD, LAPS, HOLD = 1.0, 8.0, 2, 1.0
TAKEOFF = np.array([0.4, -0.3, 0.02])  # where the vehicle took off: the mission's origin
OUTSIDE = 0.03  # the truth flies this far outside the circle


def _circle_yaml(**trajectory) -> str:
    doc = {"name": "circle_synth", "vehicle_model": "default_quad", "controller": {"type": "lmpc"},
           "trajectory": {"type": "circle", "centre_enu_m": [0.0, 0.0, 1.5], "radius_m": RADIUS,
                          "period_s": PERIOD, "repeats": LAPS, **trajectory},
           "start_hold_s": HOLD, "end_hold_s": HOLD}
    return yaml.safe_dump(doc, sort_keys=False)


def _circle_flight(contouring: bool = False) -> Flight:
    """The circle's reference placed at TAKEOFF; the truth on the same angle OUTSIDE further out."""
    text = _circle_yaml()
    track = parse_mission(text, check_vehicle_model=False).trajectory_obj()
    centre = np.array([0.0, 0.0, 1.5]) + TAKEOFF
    end = HOLD + track.duration_s
    duration = end + HOLD

    def phase(t: float) -> str:
        return "start_hold" if t < HOLD else "track" if t < end else "end_hold"

    def ref(t: float) -> Reference:
        s = track.sample(min(max(t - HOLD, 0.0), track.duration_s))
        return Reference(s.pos_enu_m[0] + TAKEOFF, s.vel_enu_mps[0] if phase(t) == "track" else np.zeros(3),
                         phase(t))

    def truth(t: float) -> Truth:
        p = ref(t).pos_enu_m
        radial = (p - centre) / np.linalg.norm(p - centre)
        return Truth(p + OUTSIDE * radial, ref(t).vel_enu_mps)

    def state(t: float) -> SimpleNamespace | None:
        if not contouring or phase(t) != "track":
            return None
        length = 2 * math.pi * RADIUS
        s = (t - HOLD) / PERIOD * length
        return SimpleNamespace(progress_m=s, progress_rate_mps=length / PERIOD, contour_m=OUTSIDE,
                               lag_m=0.01 * math.sin(t), lap=int(s // length), point_enu_m=ref(t).pos_enu_m,
                               end_m=LAPS * length, length_m=length, done=t > end - 0.1)

    return Flight(duration, truth=truth, reference=ref, mission_yaml=text, contouring=state)


def test_circle_flown_outside_gives_its_contour_error_lap_times_and_placement(tmp_path: Path) -> None:
    s = summarize(write_flight(tmp_path, _circle_flight()))
    p = s.path_metrics
    assert p is not None and s.contouring is None and s.warnings == ()
    assert p.source == "plant" and p.closed
    assert p.length_m == pytest.approx(2 * math.pi * RADIUS, rel=1e-6)
    assert p.end_m == pytest.approx(LAPS * p.length_m, rel=1e-9)
    assert p.offset_enu_m == pytest.approx(tuple(TAKEOFF), abs=1e-6)  # found from the reference alone
    assert p.reference_off_path_m < 1e-5
    assert p.contour_mean_m == pytest.approx(OUTSIDE, abs=1e-5)
    assert p.contour_std_m < 1e-5 and p.contour_max_m == pytest.approx(OUTSIDE, abs=1e-5)
    # lap k ends at k x length - LAP_TOLERANCE_M (1 cm): the first lap is 1 cm of arc short of the period
    assert p.laps == LAPS
    assert p.lap_times_s[0] == pytest.approx(PERIOD * (1 - 0.01 / p.length_m), abs=2e-3)
    assert p.lap_times_s[1] == pytest.approx(PERIOD, abs=2e-3)
    speed = p.length_m / PERIOD
    assert p.progress_mean_mps == pytest.approx(speed, rel=1e-3)
    assert p.progress_max_mps == pytest.approx(speed, rel=1e-3)
    assert p.progress_m == pytest.approx(speed * p.track_duration_s, rel=1e-4)
    row = run_row(s)
    assert row["laps"] == LAPS and row["lap_time_s"] == pytest.approx(np.mean(p.lap_times_s))
    assert row["contour_mean_cm"] == pytest.approx(100 * OUTSIDE, abs=1e-3)
    assert "path" in format_summary(s) and "2 laps" in format_summary(s)


def test_a_flight_cut_short_before_its_first_lap_has_no_lap_time(tmp_path: Path) -> None:
    """A killed process ends a log mid-lap (tests/flights/test_log_crash.py): contour error, but no lap."""
    short = dataclasses.replace(_circle_flight(), duration_s=HOLD + 0.4 * PERIOD)
    p = summarize(write_flight(tmp_path, short)).path_metrics
    assert p is not None and p.laps == 0 and p.lap_times_s == ()
    assert p.contour_mean_m == pytest.approx(OUTSIDE, abs=1e-5)
    assert run_row(summarize(write_flight(tmp_path / "again", short)))["laps"] == 0


def test_contouring_topic_is_summarised_beside_the_path_metrics(tmp_path: Path) -> None:
    s = summarize(write_flight(tmp_path, _circle_flight(contouring=True)))
    c = s.contouring
    assert c is not None and s.path_metrics is not None
    assert c.contour_mean_m == pytest.approx(OUTSIDE) and c.contour_std_m == pytest.approx(0.0, abs=1e-12)
    assert c.lag_max_abs_m <= 0.01 and c.lag_std_m == pytest.approx(0.01 / math.sqrt(2), rel=0.1)
    assert c.progress_rate_mean_mps == pytest.approx(2 * math.pi * RADIUS / PERIOD)
    assert c.done and c.laps == LAPS - 1 and c.end_m == pytest.approx(LAPS * c.length_m)
    assert run_row(s)["mpcc_contour_mean_cm"] == pytest.approx(100 * OUTSIDE)
    assert "controller's own" in format_summary(s)


def test_analyze_json_carries_the_path_metrics(tmp_path: Path, capsys) -> None:
    log = write_flight(tmp_path, _circle_flight())
    out = tmp_path / "a.json"
    assert main(["analyze", str(log), "--json", str(out), "--no-recipe"]) == 0
    run = json.loads(out.read_text())["runs"][0]
    assert run["row"]["laps"] == LAPS
    assert run["summary"]["path_metrics"]["contour_mean_m"] == pytest.approx(OUTSIDE, abs=1e-5)
    assert len(run["summary"]["path_metrics"]["lap_times_s"]) == LAPS
    assert "contour" in capsys.readouterr().out


def test_no_path_metrics_for_a_hover_or_an_unreadable_mission(tmp_path: Path) -> None:
    s = summarize(write_flight(tmp_path / "a", hover_flight(3.0)))  # its mission.yaml is no mission
    assert s.path_metrics is None and s.contouring is None and s.warnings == ()
    assert "could not be read" in s.path_note
    hover = yaml.safe_dump({"name": "h", "trajectory": {"type": "hover", "position_enu_m": [0, 0, 1],
                                                        "duration_s": 2.0}})
    path, _, why = mission_geometry(parse_mission(hover, check_vehicle_model=False))
    assert path is None and "hover" in why


def test_only_paths_and_closed_shapes_have_a_geometry() -> None:
    def geometry(**trajectory):
        return mission_geometry(parse_mission(_circle_yaml(**trajectory), check_vehicle_model=False))

    path, end, why = geometry()
    assert path is not None and path.closed and why == "" and end == pytest.approx(2 * path.length_m)
    path, _, why = geometry(turns=0.5, repeats=1)  # half a circle does not close
    assert path is None and "does not close" in why
    doc = {"name": "p", "trajectory": {"type": "path", "waypoints_enu_m": [[0, 0, 1], [1, 0, 1], [1, 1, 1.2]]}}
    path, end, _ = mission_geometry(parse_mission(yaml.safe_dump(doc), check_vehicle_model=False))
    assert path is not None and not path.closed and end == pytest.approx(path.length_m)  # an open path counts


def test_projection_stays_on_its_branch_through_a_figure_eight_crossing() -> None:
    w = 2 * math.pi / 8
    t = np.linspace(0.0, 16.0, 1601)  # two laps at 100 Hz, 1 cm beside the path
    pts = np.column_stack([1.5 * np.sin(w * t), 0.5 * np.sin(2 * w * t), np.full_like(t, 1.5)])
    path = ArcLengthPath.from_waypoints(pts[:800], closed=True)
    s = project_sequence(path, pts + np.array([0.0, 0.0, 0.01]))
    assert np.all(np.diff(s) > 0.0)  # never jumps to the other branch at the centre
    assert s[-1] == pytest.approx(2 * path.length_m, abs=0.02)
    offset, left = fit_offset(path, pts[::10] + np.array([0.2, -0.1, 0.05]), np.array([0.21, -0.09, 0.05]))
    assert offset == pytest.approx([0.2, -0.1, 0.05], abs=1e-6) and left < 1e-5


FIGURE_EIGHT = {"type": "lissajous", "centre_enu_m": [0.0, 0.0, 1.2], "amplitude_m": [0.8, 0.3, 0.0],
                "omega_radps": [2 * math.pi / 8, 4 * math.pi / 8, 0.0], "phase_rad": [0.0, 0.0, 0.0]}


@pytest.mark.slow
def test_time_based_flight_of_a_closed_figure_eight_takes_its_period_per_lap(tmp_path: Path) -> None:
    """The LMPC flies one 8 s period of a small figure-eight in lockstep: one lap, its time the period (the
    controller lags its reference by a few cm only), a contour error of a few cm at most."""
    doc = {"name": "eight_lmpc", "vehicle_model": "default_quad", "controller": {"type": "lmpc"},
           "trajectory": FIGURE_EIGHT, "takeoff_altitude_m": 1.2, "start_hold_s": 1.0, "end_hold_s": 1.0,
           "land": False, "plant": {"airframe": "default_quad", "seed": 1}, "seed": 0}
    mission_path = tmp_path / "eight_lmpc.yaml"
    mission_path.write_text(yaml.safe_dump(doc, sort_keys=False))
    result = fly_in_process(load_mission(mission_path), mission_path,
                            FlyOptions(log_dir=tmp_path / "logs", progress=False))
    assert result.returncode == 0 and result.summary is not None
    p = result.summary.path_metrics
    assert p is not None and p.source == "plant" and p.closed
    assert p.reference_off_path_m < 1e-3  # the placement found puts the logged reference on the path
    assert p.offset_enu_m == pytest.approx((0.0, 0.0, 0.0), abs=0.01)  # it took off at the local origin
    assert p.laps == 1 and p.lap_times_s[0] == pytest.approx(8.0, abs=0.3)
    assert p.contour_mean_m < 0.03 and p.contour_max_m < 0.08
    assert p.contour_mean_m <= result.summary.track.mean_m + 1e-9  # distance to the path <= to the reference
    assert p.progress_mean_mps == pytest.approx(p.length_m / 8.0, rel=0.1)


@pytest.mark.slow
def test_mpcc_and_nmpc_on_the_same_figure_eight_compare_on_the_same_terms(tmp_path: Path) -> None:
    """Seed 000's comparison, one lap each of missions/figure_eight_mpcc.yaml: the MPCC at its own pace (capped
    at 1.5 m/s) against the NMPC flying the trajectory's 8 s timing. Both judged by the same path metrics; the
    MPCC's lap no faster than the recipe's lower bound, its own contour error beside the analysis's."""
    base = yaml.safe_load((ROOT / "missions" / "figure_eight_mpcc.yaml").read_text())
    results = {}
    for kind in ("mpcc", "nmpc"):
        doc = {**base, "name": f"eight_{kind}", "start_hold_s": 1.0, "end_hold_s": 1.0, "land": False,
               "trajectory": {**base["trajectory"], "repeats": 1},
               "controller": {**base["controller"], "type": kind}}
        path = tmp_path / f"eight_{kind}.yaml"
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        result = fly_in_process(load_mission(path), path, FlyOptions(log_dir=tmp_path / kind, progress=False))
        assert result.returncode == 0 and result.summary is not None
        results[kind] = result.summary
    mpcc, nmpc = results["mpcc"], results["nmpc"]
    for s in (mpcc, nmpc):
        assert s.path_metrics is not None and s.path_metrics.laps == 1
        assert s.path_metrics.length_m == pytest.approx(mpcc.path_metrics.length_m)
        assert s.path_metrics.reference_off_path_m < 1e-3
    assert nmpc.path_metrics.lap_times_s[0] == pytest.approx(8.0, abs=0.3) and nmpc.contouring is None
    bound = contouring_plan(load_mission(tmp_path / "eight_mpcc.yaml"), MODEL).lap_time_lower_bound_s
    lap = mpcc.path_metrics.lap_times_s[0]
    # faster than the trajectory's timing, not than the path allows (it stays on it within a few cm here)
    assert bound <= lap < nmpc.path_metrics.lap_times_s[0]
    c = mpcc.contouring
    assert c is not None and c.done and c.laps == 1
    assert c.contour_mean_m == pytest.approx(mpcc.path_metrics.contour_mean_m, abs=0.01)
    assert mpcc.path_metrics.contour_mean_m < 0.05 and nmpc.path_metrics.contour_mean_m < 0.05

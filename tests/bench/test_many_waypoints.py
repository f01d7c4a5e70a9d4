"""Issue 15, many waypoints: thousands of waypoints check and fly in seconds; what stays limited is refused by name.

The minimum-snap KKT system is solved sparse (it is banded: each constraint touches at most two neighbouring
segments); the dense solve it replaced is kept here as the reference it must equal. Timings are generous bounds
only (the numbers are in ``bench/bench_waypoints.py``).
"""

from __future__ import annotations

from math import factorial
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from pydantic import ValidationError
from scipy.interpolate import PPoly

from bench.bench_waypoints import survey_mission, survey_path
from companion.mission.minsnap import min_snap_within_limits, rest_to_rest_time_s, solve_min_snap
from companion.mission.schema import (
    MAX_GATES,
    MAX_TRACK_S,
    MAX_WAYPOINTS,
    MissionError,
    build_trajectory,
    parse_mission,
)
from companion.mission.trajectories import PolynomialTrajectory, TrajectoryError, waypoints

N_COEF = 8


# ------------------------------------------------------------------------------------- the dense reference
def _row(order: int, tau: float) -> np.ndarray:
    row = np.zeros(N_COEF)
    for k in range(order, N_COEF):
        row[k] = factorial(k) / factorial(k - order) * tau ** (k - order)
    return row


def dense_min_snap(wp: np.ndarray, dur: np.ndarray, directions: dict[int, np.ndarray] | None = None) -> np.ndarray:
    """The dense KKT solve minsnap.py had before issue 15 (all axes in one system): PPoly coefficients."""
    m, dim = wp.shape[0] - 1, wp.shape[1]
    nv = N_COEF * m
    gram = np.zeros((N_COEF, N_COEF))
    for i in range(4, N_COEF):
        for j in range(4, N_COEF):
            gram[i, j] = (factorial(i) / factorial(i - 4)) * (factorial(j) / factorial(j - 4)) / (i + j - 7)
    w = dur**-7.0
    w = w / w.max()
    cost = np.zeros((dim * nv, dim * nv))
    for a in range(dim):
        for i in range(m):
            s = slice(a * nv + i * N_COEF, a * nv + (i + 1) * N_COEF)
            cost[s, s] = w[i] * gram
    rows, rhs = [], []

    def add(entries: list[tuple[int, int, np.ndarray]], value: float) -> None:
        row = np.zeros(dim * nv)
        for a, i, vec in entries:
            row[a * nv + i * N_COEF : a * nv + (i + 1) * N_COEF] += vec
        rows.append(row)
        rhs.append(value)

    for a in range(dim):
        for i in range(m):
            add([(a, i, _row(0, 0.0))], wp[i, a])
            add([(a, i, _row(0, 1.0))], wp[i + 1, a])
        for r in range(1, 4):
            add([(a, 0, _row(r, 0.0))], 0.0)
            add([(a, m - 1, _row(r, 1.0))], 0.0)
        for i in range(m - 1):
            for r in range(1, 4):
                t_ref = min(dur[i], dur[i + 1])
                left = _row(r, 1.0) * (t_ref / dur[i]) ** r
                right = _row(r, 0.0) * (t_ref / dur[i + 1]) ** r
                add([(a, i, left), (a, i + 1, -right)], 0.0)
    for k, n in (directions or {}).items():
        for e in scipy.linalg.null_space((n / np.linalg.norm(n))[None, :]).T:
            add([(a, k - 1, e[a] * _row(1, 1.0)) for a in range(dim)], 0.0)
    a_eq = np.array(rows)
    kkt = np.block([[2.0 * cost, a_eq.T], [a_eq, np.zeros((len(rows), len(rows)))]])
    sol = scipy.linalg.solve(kkt, np.concatenate([np.zeros(dim * nv), rhs]), assume_a="sym")
    coef = sol[: dim * nv].reshape(dim, m, N_COEF) / dur[None, :, None] ** np.arange(N_COEF)[None, None, :]
    return np.transpose(coef[:, :, ::-1], (2, 1, 0))


@pytest.mark.parametrize(
    ("segments", "with_directions"), [(1, False), (2, False), (3, False), (12, False), (2, True), (7, True)]
)
def test_sparse_solve_equals_the_dense_one(segments: int, with_directions: bool) -> None:
    rng = np.random.default_rng(segments)
    wp = rng.uniform(-3.0, 3.0, (segments + 1, 3))
    dur = rng.uniform(0.2, 4.0, segments)  # ratios up to 20: weights T^-7 over nine decades
    directions = {k: rng.normal(size=3) for k in range(1, segments, 2)} if with_directions else None
    path = solve_min_snap(wp, dur, directions)
    dense = dense_min_snap(wp, dur, directions)
    scale = np.abs(dense).max()
    assert np.abs(path.ppoly.c - dense).max() <= 1e-9 * scale
    t = np.linspace(0.0, path.duration_s, 997)
    ref = PPoly(dense, path.knots_s, extrapolate=False)
    for order in range(4):
        want = ref(t, order)
        np.testing.assert_allclose(path.evaluate(t, order), want, rtol=0, atol=1e-9 * (1.0 + np.abs(want).max()))


def test_derivative_polynomials_are_built_once() -> None:
    path = solve_min_snap(survey_path(200), np.full(199, 0.05))
    assert path.derivative(2) is path.derivative(2)  # cached: evaluating at a tick costs O(log n), not O(n)
    t = np.linspace(0.0, path.duration_s, 50)
    np.testing.assert_allclose(path.evaluate(t, 2), path.derivative(2)(t), rtol=1e-12, atol=1e-12)
    assert np.array_equal(PolynomialTrajectory(path).breakpoints_s(), [0.0, path.duration_s])  # knots are smooth


# -------------------------------------------------------------------------------------- many waypoints
def test_5000_waypoints_check(tmp_path: Path) -> None:
    from mpcflight.cli import main

    path = tmp_path / "survey_5000.yaml"
    path.write_text(survey_mission(5000))
    assert main(["check", str(path)]) == 0  # how long it takes (~3 s): bench/bench_waypoints.py

    mission = parse_mission(path.read_text(), str(path), check_vehicle_model=False)
    traj = mission.trajectory_obj()
    pts = survey_path(5000)
    np.testing.assert_allclose(traj.path.evaluate(traj.path.knots_s), pts, atol=1e-6)  # the file's 6 decimals
    speed, acc = mission.trajectory.max_speed_mps, mission.trajectory.max_acc_mps2
    v, a = traj.max_speed_mps(), traj.max_acc_mps2()
    assert v <= speed * (1 + 2e-3) and a <= acc * (1 + 2e-3)
    assert max(v / speed, a / acc) == pytest.approx(1.0, abs=5e-3)
    # A speed profile along the path, not a stop at each waypoint (that would be over 20 minutes for these 100 m).
    length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
    assert length / speed < traj.duration_s < 2.0 * length / speed


def test_dense_path_timed_by_its_length_few_waypoints_as_before() -> None:
    """The speed profile is one of two timings; the quicker is kept, so a path of a few far-apart waypoints may
    keep its per-segment trapezoids (and the result is never slower than those)."""
    pts = survey_path(1000)
    path = min_snap_within_limits(pts, 2.0, 1.0)
    stops = sum(rest_to_rest_time_s(d, 2.0, 1.0) for d in np.linalg.norm(np.diff(pts, axis=0), axis=1))
    assert path.duration_s < 0.1 * stops
    few = np.array([[0, 0, 1], [1, 0.5, 1.5], [0.5, 1.5, 1.0], [-0.5, 1.0, 2.0]], dtype=float)
    trapezoids = solve_min_snap(few, np.array([rest_to_rest_time_s(d, 1.0, 1.0) for d in
                                               np.linalg.norm(np.diff(few, axis=0), axis=1)]))
    k = max(trapezoids.max_speed() / 1.0, np.sqrt(trapezoids.max_acc() / 1.0))
    assert min_snap_within_limits(few, 1.0, 1.0).duration_s <= trapezoids.duration_s * k + 1e-9


def test_too_many_waypoints_or_gates_refused_by_name() -> None:
    pts = np.zeros((MAX_WAYPOINTS + 1, 3))
    pts[:, 0] = np.arange(MAX_WAYPOINTS + 1) * 0.01
    pts[:, 2] = 1.0
    with pytest.raises(ValidationError, match=f"{MAX_WAYPOINTS + 1} waypoints: at most {MAX_WAYPOINTS:,}"):
        build_trajectory({"type": "waypoints", "waypoints_enu_m": pts.tolist()})
    gates = [{"centre_enu_m": [0.01 * k, 0.0, 1.0]} for k in range(MAX_GATES + 1)]
    with pytest.raises(ValidationError, match=f"{MAX_GATES + 1} gates: at most {MAX_GATES:,}"):
        build_trajectory({"type": "gates", "start_enu_m": [0, 1, 1], "gates": gates})


def test_too_long_a_waypoint_path_refused_at_its_field() -> None:
    text = """name: long
trajectory:
  type: waypoints
  max_speed_mps: 1.0
  waypoints_enu_m:
    - [0, 0, 1]
    - [4000, 0, 1]
"""
    with pytest.raises(MissionError) as info:
        parse_mission(text, "long.yaml", check_vehicle_model=False)
    (p,) = info.value.problems
    assert (p.file, p.line, p.field) == ("long.yaml", 5, "trajectory.waypoints_enu_m")
    assert f"(max {MAX_TRACK_S:g})" in p.message
    assert str(p).startswith("long.yaml:5:3:") and ": trajectory.waypoints_enu_m: the trajectory lasts" in str(p)


def test_repeated_waypoints_named_tiny_segments_flown() -> None:
    pts = survey_path(300)
    lines = "\n".join(f"    - [{x:.6f}, {y:.6f}, {z:.6f}]" for x, y, z in np.insert(pts, 120, pts[120], axis=0))
    text = f"name: repeated\ntrajectory:\n  type: waypoints\n  waypoints_enu_m:\n{lines}\n"
    with pytest.raises(MissionError) as info:
        parse_mission(text, "repeated.yaml", check_vehicle_model=False)
    (p,) = info.value.problems
    assert (p.line, p.field) == (4 + 122, "trajectory.waypoints_enu_m[121]") and "repeats point 120" in p.message
    with pytest.raises(ValueError, match="repeats"):
        min_snap_within_limits(np.insert(pts, 120, pts[120], axis=0), 2.0, 1.0)
    # Given durations, a zero-length segment is a pause, not a singular system.
    hold = solve_min_snap(np.array([[0, 0, 1], [1, 0, 1], [1, 0, 1], [2, 0, 1]], dtype=float), np.ones(3))
    assert np.isfinite(hold.ppoly.c).all()
    np.testing.assert_allclose(hold.evaluate(hold.knots_s), [[0, 0, 1], [1, 0, 1], [1, 0, 1], [2, 0, 1]], atol=1e-9)
    # Two micrometres between two waypoints 2 cm from their neighbours: built, within the limits.
    step = (pts[121] - pts[120]) / np.linalg.norm(pts[121] - pts[120])
    traj = waypoints(np.insert(pts, 121, pts[120] + 2e-6 * step, axis=0), None, 2.0, 1.0)
    assert traj.max_speed_mps() <= 2.0 * (1 + 2e-3) and traj.max_acc_mps2() <= 1.0 * (1 + 2e-3)
    with pytest.raises(TrajectoryError) as err:
        waypoints(np.insert(pts, 121, pts[120] + 1e-7 * step, axis=0), None, 2.0, 1.0)
    assert err.value.loc == ("waypoints_enu_m", 121)


# --------------------------------------------------------------------------------------------- flight
@pytest.mark.slow
def test_many_waypoint_survey_flies_to_completion(tmp_path: Path) -> None:
    """1,000 waypoints 2 cm apart (20 m of survey, 15 s of track), lockstep, to the landing and the report."""
    from companion.mission.schema import load_mission
    from mpcflight.fly import FlyOptions, fly_in_process

    path = tmp_path / "survey_1000.yaml"
    path.write_text(survey_mission(1000))
    mission = load_mission(path)
    assert mission.trajectory_obj().duration_s < 20.0
    result = fly_in_process(mission, path, FlyOptions(log_dir=tmp_path / "logs", progress=False))
    s = result.summary
    assert s is not None and s.log_complete
    messages = [f"{e.kind}: {e.message}" for e in s.events if e.source == "/companion/events"]
    assert result.returncode == 0, messages
    assert "land: mission complete: landing" in messages
    assert not [m for m in messages if m.startswith("fault") or "diverged" in m], messages
    assert s.track is not None and s.track.rmse_m < 0.15 and s.track.max_m < 0.4

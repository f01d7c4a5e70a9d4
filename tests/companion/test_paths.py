"""Arc-length paths (companion/mission/paths.py), the geometry contouring control flies: length and unit speed
against known curves, the lag / contour split against the geometry, the nearest point, laps and ends, and
refused inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.mission.paths import ArcLengthPath, PathTrajectory
from companion.mission.trajectories import TrajectoryError, figure_eight, polygon


def _circle(radius_m: float, n: int, z_m: float = 1.0) -> np.ndarray:
    th = np.linspace(0.0, 2.0 * np.pi, n + 1)[:-1]
    return np.stack([radius_m * np.cos(th), radius_m * np.sin(th), np.full_like(th, z_m)], axis=1)


def test_a_closed_path_through_a_circles_points_has_its_length_unit_speed_and_curvature() -> None:
    path = ArcLengthPath.from_waypoints(_circle(1.5, 64), closed=True)
    assert path.closed
    assert path.length_m == pytest.approx(2.0 * math.pi * 1.5, rel=1e-6)
    assert path.speed_error() < 1e-6  # s is the arc length
    s = np.linspace(0.0, path.length_m, 50)
    assert np.allclose(np.linalg.norm(path.position(s)[:, :2], axis=1), 1.5, atol=1e-5)
    assert np.allclose(path.curvature_per_m(s), 1.0 / 1.5, rtol=1e-3)
    # tangent: unit, and at angle theta it points along (-sin, cos)
    theta = s / 1.5
    assert np.allclose(path.tangent(s)[:, :2], np.stack([-np.sin(theta), np.cos(theta)], axis=1), atol=1e-4)


def test_an_open_straight_path_is_the_segment_at_unit_speed() -> None:
    a, b = np.array([0.0, 0.0, 1.0]), np.array([3.0, 4.0, 1.0])
    path = ArcLengthPath.from_waypoints([a, b])
    assert not path.closed and path.length_m == pytest.approx(5.0, rel=1e-12)
    assert np.allclose(path.position(2.5), a + 0.5 * (b - a), atol=1e-9)
    assert np.allclose(path.tangent(1.0), (b - a) / 5.0, atol=1e-9)
    assert np.allclose(path.curvature_per_m(np.linspace(0.0, 5.0, 11)), 0.0, atol=1e-9)


def test_laps_wrap_on_a_closed_path_and_an_open_path_stops_at_its_ends() -> None:
    ring = ArcLengthPath.from_waypoints(_circle(1.0, 32), closed=True)
    assert np.allclose(ring.position(0.7 + 2 * ring.length_m), ring.position(0.7), atol=1e-12)
    line = ArcLengthPath.from_waypoints([[0, 0, 1], [1, 0, 1], [2, 1, 1]])
    assert np.allclose(line.position(line.length_m + 3.0), [2, 1, 1], atol=1e-9)  # the end holds
    assert np.allclose(line.position(-1.0), [0, 0, 1], atol=1e-9)


def test_a_trajectory_becomes_the_same_geometry_with_its_timing_dropped() -> None:
    f8 = figure_eight([0.0, 0.0, 1.5], 1.5, 8.0, 0.0)
    path = ArcLengthPath.from_trajectory(f8)
    assert path.closed  # it ends where it starts
    dense = f8.sample(np.linspace(0.0, f8.duration_s, 200_001)).pos_enu_m
    assert path.length_m == pytest.approx(np.sum(np.linalg.norm(np.diff(dense, axis=0), axis=1)), rel=1e-6)
    assert path.speed_error() < 1e-5
    # every point of the trajectory is on the path
    probe = f8.sample(np.linspace(0.0, f8.duration_s, 37)).pos_enu_m
    gaps = [np.linalg.norm(path.position(path.nearest_s(p)) - p) for p in probe]
    assert max(gaps) < 1e-5
    # a polygon's stops (rests) drop out: the path is its outline
    square = polygon([[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], 0.5, 1.0, 0.5, True, "smooth")
    outline = ArcLengthPath.from_trajectory(square)
    assert outline.closed and outline.length_m == pytest.approx(4.0, rel=1e-3)


def test_lag_and_contour_errors_split_the_offset_along_and_across_the_path() -> None:
    path = ArcLengthPath.from_waypoints(_circle(2.0, 64), closed=True)
    s = np.array([0.0, 1.0, 2.5, 7.0])
    t = path.tangent(s)
    normal = np.cross(t, [0.0, 0.0, 1.0])
    lag, across, up = np.array([0.3, -0.2, 0.0, 0.05]), np.array([0.1, 0.0, -0.4, 0.2]), np.array([0, 0.1, 0, 0])
    pos = path.position(s) + lag[:, None] * t + across[:, None] * normal + up[:, None] * np.array([0, 0, 1.0])
    err = path.errors(pos, s)
    assert np.allclose(err.lag_m, lag, atol=1e-12)
    assert np.allclose(err.contour_m, np.hypot(across, up), atol=1e-12)
    assert np.allclose(np.einsum("ij,ij->i", err.contour_enu_m, t), 0.0, atol=1e-12)  # across the tangent
    # at the nearest point the lag vanishes and the contour error is the distance to the curve
    p = np.array([2.3, 0.0, 1.0])
    s_near = path.nearest_s(p)
    assert path.errors(p[None], s_near).lag_m[0] == pytest.approx(0.0, abs=1e-7)
    assert path.errors(p[None], s_near).contour_m[0] == pytest.approx(0.3, abs=1e-6)


def test_the_nearest_point_near_a_guess_stays_on_its_branch_at_a_crossing() -> None:
    f8 = ArcLengthPath.from_trajectory(figure_eight([0.0, 0.0, 1.5], 1.5, 8.0, 0.0))
    centre = np.array([0.0, 0.0, 1.5])  # the figure-eight crosses itself here, twice per lap
    crossings = sorted(s for s in np.linspace(0.0, f8.length_m, 2001)
                       if np.linalg.norm(f8.position(s) - centre) < 2e-3)
    first = crossings[0]
    second = next(s for s in crossings if s > first + 0.5)
    near_first = f8.nearest_s(centre + np.array([0.01, 0.0, 0.0]), s_guess_m=first + 0.05, window_m=0.3)
    near_second = f8.nearest_s(centre + np.array([0.01, 0.0, 0.0]), s_guess_m=second - 0.05, window_m=0.3)
    assert abs(near_first - first) < 0.05 and abs(near_second - second) < 0.05


@pytest.mark.parametrize(("points", "closed", "match"), [
    ([[0, 0, 1]], False, "at least 2 distinct points"),
    ([[0, 0, 1], [1, 0, 1]], True, "at least 3 distinct points"),
    ([[0, 0, 1], [0, 0, 1], [1, 0, 1]], False, "points 0 and 1 are the same point"),
    ([[0, 0, 1], [math.nan, 0, 1]], False, "list of \\[x, y, z\\] points"),
    ([[0, 0], [1, 0]], False, "list of \\[x, y, z\\] points"),
])
def test_refused_paths_say_why(points: list, closed: bool, match: str) -> None:
    with pytest.raises(TrajectoryError, match=match) as info:
        ArcLengthPath.from_waypoints(points, closed=closed)
    assert info.value.loc == ("waypoints_enu_m",)


def test_a_closed_path_may_repeat_its_first_point_at_the_end() -> None:
    pts = _circle(1.0, 16)
    once = ArcLengthPath.from_waypoints(pts, closed=True)
    repeated = ArcLengthPath.from_waypoints(np.vstack([pts, pts[:1]]), closed=True)
    assert repeated.length_m == pytest.approx(once.length_m, rel=1e-12)


def test_a_path_flown_in_time_cruises_at_its_speed_with_the_centripetal_acceleration() -> None:
    path = ArcLengthPath.from_waypoints(_circle(1.5, 64), closed=True)
    traj = PathTrajectory(path, speed_mps=1.2, acc_mps2=2.0, laps=2)
    ramp = 1.2 / 2.0
    assert traj.duration_s == pytest.approx(2 * ramp + (2 * path.length_m - 1.2 * ramp) / 1.2, rel=1e-12)
    t = np.linspace(0.0, traj.duration_s, 4001)
    smp = traj.sample(t)
    on_path = [np.linalg.norm(path.position(path.nearest_s(p)) - p) for p in smp.pos_enu_m[::200]]
    assert max(on_path) < 1e-6
    cruise = (t > ramp + 0.01) & (t < traj.duration_s - ramp - 0.01)
    assert np.allclose(np.linalg.norm(smp.vel_enu_mps[cruise], axis=1), 1.2, rtol=1e-5)
    assert np.allclose(np.linalg.norm(smp.acc_enu_mps2[cruise], axis=1), 1.2**2 / 1.5, rtol=1e-3)
    assert np.allclose(smp.vel_enu_mps[[0, -1]], 0.0, atol=1e-12)  # from rest, to rest
    assert np.allclose(smp.pos_enu_m[-1], smp.pos_enu_m[0], atol=1e-6)  # two whole laps
    # velocity and acceleration are the derivatives of position and velocity (no jump at the ramp edges)
    dt = t[1] - t[0]
    assert np.max(np.abs(np.gradient(smp.pos_enu_m, dt, axis=0) - smp.vel_enu_mps)[1:-1]) < 2e-3
    inner = slice(2, -2)
    assert np.max(np.abs(np.gradient(smp.vel_enu_mps, dt, axis=0) - smp.acc_enu_mps2)[inner][cruise[inner]]) < 5e-3


def test_a_short_open_path_is_a_triangle_in_speed_and_its_laps_are_refused() -> None:
    line = ArcLengthPath.from_waypoints([[0, 0, 1], [0.5, 0, 1]])
    traj = PathTrajectory(line, speed_mps=3.0, acc_mps2=1.0)
    assert traj.cruise_mps == pytest.approx(math.sqrt(0.5), rel=1e-12)  # never reaches 3 m/s in 0.5 m
    assert traj.duration_s == pytest.approx(2 * math.sqrt(0.5), rel=1e-12)
    assert np.allclose(traj.end_pos_enu_m, [0.5, 0, 1], atol=1e-9)
    for bad, match in [(dict(laps=2), "laps must be 1 for an open path"), (dict(speed_mps=0.0), "speed_mps"),
                       (dict(acc_mps2=math.inf), "acc_mps2")]:
        with pytest.raises(TrajectoryError, match=match):
            PathTrajectory(line, **{"speed_mps": 1.0, "acc_mps2": 1.0, **bad})

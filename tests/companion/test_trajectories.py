"""Trajectories: analytic derivatives, clipping, repeats, minimum snap, shapes, the mission timeline."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from companion.mission.minsnap import min_snap_within_limits, solve_min_snap
from companion.mission.reference import mission_reference
from companion.mission.schema import build_trajectory, parse_mission
from companion.mission.trajectories import (
    Gate,
    Helix,
    Lissajous,
    Repeated,
    Trajectory,
    TrajectoryError,
    common_period_s,
    gates,
    polygon,
    zigzag,
)

CONFIGS: dict[str, dict] = {
    "hover": {"type": "hover", "position_enu_m": [0.2, -0.1, 1.2], "duration_s": 3.0},
    "lissajous": {
        "type": "lissajous",
        "centre_enu_m": [0.0, 0.0, 1.5],
        "amplitude_m": [1.0, 0.8, 0.3],
        "omega_radps": [0.5, 1.0, 1.5],
        "phase_rad": [0.3, 1.0, 0.0],
        "repeats": 2,
    },
    "figure_eight": {"type": "figure_eight", "centre_enu_m": [0, 0, 1.5], "size_m": 1.2, "period_s": 9.0},
    "circle": {"type": "circle", "centre_enu_m": [0, 0, 1.0], "radius_m": 1.0, "period_s": 7.0, "turns": 1.5},
    "helix": {
        "type": "screw",
        "centre_enu_m": [0, 0, 0.5],
        "radius_m": 1.2,
        "climb_m": 1.5,
        "turns": 2.0,
        "speed_mps": 0.9,
        "clockwise": True,
    },
    "polygon_trapezoid": {
        "type": "polygon",
        "vertices": [[0, 0, 1], [1, 0, 1.2], [1, 1, 1]],
        "speed_mps": [0.5, 0.8, 0.6],
        "acc_mps2": 3.0,
        "stop_s": 1.0,
        "repeats": 2,
    },
    "polygon_smooth": {
        "type": "polygon",
        "vertices": [[0, 0, 1], [1, 0, 1.2], [1, 1, 1]],
        "closed": False,
        "speed_mps": 0.7,
        "acc_mps2": 2.0,
        "profile": "smooth",
    },
    "zigzag": {
        "type": "zigzag",
        "vertices": [[-1, -1, 1], [-0.5, 1, 1.5], [0, -1, 1], [0.5, 1, 1.2]],
        "speed_mps": 0.5,
        "corner_acc_mps2": 5.0,
    },
    "zigzag_smooth": {
        "type": "zigzag",
        "vertices": [[-1, -1, 1], [-0.5, 1, 1.5], [0, -1, 1]],
        "speed_mps": 0.5,
        "corner_acc_mps2": 5.0,
        "profile": "smooth",
    },
    "waypoints": {
        "type": "waypoints",
        "waypoints_enu_m": [[0, 0, 1], [1, 0.5, 1.5], [0.5, 1.5, 1.0], [-0.5, 1.0, 2.0]],
        "max_speed_mps": 1.0,
        "max_acc_mps2": 1.2,
    },
    "waypoints_timed": {
        "type": "waypoints",
        "waypoints_enu_m": [[0, 0, 1], [1, 0, 1], [1, 1, 1.5]],
        "durations_s": [2.0, 3.5],
    },
    "gates": {
        "type": "gates",
        "start_enu_m": [-1, -1, 1],
        "gates": [
            {"centre_enu_m": [1, -1, 1.5], "yaw_rad": 0.0},
            {"centre_enu_m": [0, 1, 1.2], "yaw_rad": 2.5},
        ],
        "max_speed_mps": 1.0,
        "max_acc_mps2": 1.5,
    },
    "step": {
        "type": "step",
        "from_enu_m": [0, 0, 1],
        "to_enu_m": [1, 0, 1],
        "step_at_s": 1.0,
        "back_at_s": 3.0,
        "duration_s": 5.0,
        "repeats": 3,
    },
}


def build(name: str) -> Trajectory:
    return build_trajectory(CONFIGS[name])


def smooth_times(traj: Trajectory, n: int, margin: float, seed: int = 0) -> np.ndarray:
    """Random times inside (0, T) at least ``margin`` away from every breakpoint."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.0, traj.duration_s, 20 * n)
    gap = np.min(np.abs(t[:, None] - traj.breakpoints_s()[None, :]), axis=1)
    t = t[gap > margin]
    assert t.size >= n // 2, "test setup: too few smooth sample times"
    return t[:n]


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_analytic_derivatives_match_finite_differences(name: str) -> None:
    traj = build(name)
    h = 1e-5
    t = smooth_times(traj, 200, margin=3 * h)
    now, ahead, behind = traj.sample(t), traj.sample(t + h), traj.sample(t - h)
    fd_vel = (ahead.pos_enu_m - behind.pos_enu_m) / (2 * h)
    fd_acc = (ahead.vel_enu_mps - behind.vel_enu_mps) / (2 * h)
    np.testing.assert_allclose(now.vel_enu_mps, fd_vel, atol=1e-5 * (1 + np.abs(fd_vel).max()))
    np.testing.assert_allclose(now.acc_enu_mps2, fd_acc, atol=1e-4 * (1 + np.abs(fd_acc).max()))
    assert np.all(np.isfinite(now.yaw_rad)) and now.yaw_rad.shape == t.shape


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_clipped_outside_at_rest_at_the_ends(name: str) -> None:
    traj = build(name)
    s = traj.sample(np.array([-5.0, -1e-3, traj.duration_s + 1e-3, traj.duration_s + 50.0]))
    np.testing.assert_allclose(s.pos_enu_m[:2], np.tile(traj.start_pos_enu_m, (2, 1)), atol=1e-9)
    np.testing.assert_allclose(s.pos_enu_m[2:], np.tile(traj.end_pos_enu_m, (2, 1)), atol=1e-9)
    assert not s.vel_enu_mps.any() and not s.acc_enu_mps2.any()
    single = traj.sample(0.5 * traj.duration_s)
    assert single.pos_enu_m.shape == (1, 3) and single.yaw_rad.shape == (1,)


def test_sample_rejects_non_finite_time() -> None:
    with pytest.raises(ValueError, match="finite"):
        build("hover").sample(np.array([0.0, np.nan]))


def test_repeats_continuous_and_equal_to_the_base() -> None:
    base = Lissajous((0, 0, 1.5), (1.0, 0.8, 0.3), (0.5, 1.0, 1.5), (0.3, 1.0, 0.0))
    rep = Repeated(base, 3)
    period = base.duration_s
    assert rep.duration_s == pytest.approx(3 * period)
    for k in (1, 2):
        eps = 1e-7
        before, after = rep.sample(k * period - eps), rep.sample(k * period + eps)
        np.testing.assert_allclose(before.pos_enu_m, after.pos_enu_m, atol=1e-5)
        np.testing.assert_allclose(before.vel_enu_mps, after.vel_enu_mps, atol=1e-5)
        np.testing.assert_allclose(before.acc_enu_mps2, after.acc_enu_mps2, atol=1e-5)
    t = np.linspace(0.0, period, 37)
    np.testing.assert_allclose(rep.sample(t + 2 * period).pos_enu_m, base.sample(t).pos_enu_m, atol=1e-9)
    # An analytic Lissajous over 3 periods is the same curve: the wrap introduces nothing.
    long = Lissajous((0, 0, 1.5), (1.0, 0.8, 0.3), (0.5, 1.0, 1.5), (0.3, 1.0, 0.0), duration_s=3 * period)
    tt = np.linspace(0.0, 3 * period, 501)
    np.testing.assert_allclose(rep.sample(tt).vel_enu_mps, long.sample(tt).vel_enu_mps, atol=1e-9)


def test_repeats_of_closed_polygon_stop_between_laps() -> None:
    traj = build("polygon_trapezoid")
    lap = traj.duration_s / 2
    s = traj.sample(np.linspace(lap - 0.99, lap, 21))  # the lap ends with its stop_s = 1 s at vertex 0
    np.testing.assert_allclose(s.pos_enu_m, np.tile([0.0, 0.0, 1.0], (21, 1)), atol=1e-12)
    assert not s.vel_enu_mps.any()
    moving = traj.sample(np.array([lap + 0.5])).vel_enu_mps  # the next lap sets off at once
    assert np.linalg.norm(moving) == pytest.approx(0.5)


def test_repeats_refused_for_non_periodic_trajectories() -> None:
    cfg = dict(CONFIGS["polygon_smooth"], repeats=2)
    with pytest.raises(TrajectoryError) as info:
        build_trajectory(cfg)
    assert info.value.loc == ("repeats",)


def test_common_period() -> None:
    assert common_period_s(np.array([0.5, 1.0, 1.5])) == pytest.approx(4 * math.pi)
    assert common_period_s(np.array([2.0, 3.0, 0.0])) == pytest.approx(2 * math.pi)
    with pytest.raises(TrajectoryError, match="duration_s"):
        common_period_s(np.array([1.0, math.sqrt(2.0), 1.0]))
    liss = build("lissajous")
    assert liss.is_periodic()


def test_min_snap_passes_waypoints_rests_at_ends_smooth_at_knots() -> None:
    wp = np.array([[0, 0, 1], [1, 0.5, 1.5], [0.5, 1.5, 1.0], [-0.5, 1.0, 2.0], [0, 0, 1.2]], dtype=float)
    path = solve_min_snap(wp, np.array([2.0, 1.5, 3.0, 2.5]))
    np.testing.assert_allclose(path.evaluate(path.knots_s), wp, atol=1e-9)
    for order in (1, 2, 3):
        np.testing.assert_allclose(path.evaluate(np.array([0.0, path.duration_s]), order), 0.0, atol=1e-9)
    # Only position..jerk are imposed continuous; snap (and up to the 6th derivative) being continuous too is
    # the optimality condition of the minimum-snap problem.
    for order in range(0, 7):
        scale = 1.0 + np.abs(path.evaluate(path.knots_s, order)).max()
        assert np.abs(path.knot_jumps(order)).max() < 1e-7 * scale, order
    # Derivative 7 is piecewise constant and generally jumps: the check above is not vacuous.
    assert np.abs(path.knot_jumps(7)).max() > 1e-6


def _snap_cost(path, n: int = 20001) -> float:
    t = np.linspace(0.0, path.duration_s, n)
    snap = path.evaluate(t, 4)
    return float(np.trapezoid(np.sum(snap**2, axis=1), t))


def test_min_snap_is_minimal_against_a_constrained_alternative() -> None:
    wp = np.array([[0, 0, 1], [1, 0, 1.5], [1, 1, 1.0]], dtype=float)
    dur = np.array([2.0, 2.0])
    free = solve_min_snap(wp, dur)
    forced = solve_min_snap(wp, dur, {1: np.array([0.0, 1.0, 0.0])})  # must cross waypoint 1 heading north
    v = forced.evaluate(forced.knots_s[1:2], 1)[0]
    assert abs(v[0]) < 1e-9 and abs(v[2]) < 1e-9 and abs(v[1]) > 0
    np.testing.assert_allclose(forced.evaluate(forced.knots_s), wp, atol=1e-9)
    assert _snap_cost(free) < _snap_cost(forced)


def test_min_snap_timing_respects_limits_with_one_tight() -> None:
    wp = np.array([[0, 0, 1], [2, 0, 1], [2, 2, 2], [0, 2, 1]], dtype=float)
    path = min_snap_within_limits(wp, 0.8, 0.6)
    v, a = path.max_speed(1000), path.max_acc(1000)
    assert v <= 0.8 * (1 + 1e-3) and a <= 0.6 * (1 + 1e-3)
    assert max(v / 0.8, a / 0.6) == pytest.approx(1.0, abs=2e-3)


def test_min_snap_rejects_repeated_waypoints() -> None:
    with pytest.raises(ValueError, match="repeats"):
        min_snap_within_limits(np.array([[0, 0, 1], [0, 0, 1], [1, 0, 1]], dtype=float), 1.0, 1.0)


def test_gates_crossed_along_their_normals_in_order() -> None:
    traj = build("gates")
    path = traj.path
    centres = [np.array(g["centre_enu_m"], dtype=float) for g in CONFIGS["gates"]["gates"]]
    for k, (c, g) in enumerate(zip(centres, CONFIGS["gates"]["gates"], strict=True)):
        t_k = path.knots_s[k + 1]
        s = traj.sample(t_k)
        np.testing.assert_allclose(s.pos_enu_m[0], c, atol=1e-9)
        n = np.array([math.cos(g["yaw_rad"]), math.sin(g["yaw_rad"]), 0.0])
        v = s.vel_enu_mps[0]
        assert np.linalg.norm(np.cross(v, n)) < 1e-7 and v @ n > 0.0
    np.testing.assert_allclose(traj.end_pos_enu_m, CONFIGS["gates"]["start_enu_m"], atol=1e-9)
    assert traj.max_speed_mps() <= 1.0 + 1e-3 and traj.max_acc_mps2() <= 1.5 + 1e-3


def test_gate_facing_backwards_is_an_error() -> None:
    with pytest.raises(TrajectoryError) as info:
        gates([0, 0, 1], [Gate(np.array([2.0, 0.0, 1.0]), math.pi)], [4, 0, 1])
    assert info.value.loc == ("gates", 0, "yaw_rad")


def test_helix_constant_speed_and_centripetal_acceleration() -> None:
    h = Helix((0, 0, 0.5), radius_m=1.3, climb_m=1.8, turns=1.5, speed_mps=0.8)
    s = h.sample(np.linspace(0, h.duration_s, 500))
    np.testing.assert_allclose(np.linalg.norm(s.vel_enu_mps, axis=1), 0.8, rtol=1e-12)
    horizontal_speed = math.sqrt(0.8**2 - (1.8 / h.duration_s) ** 2)
    np.testing.assert_allclose(np.linalg.norm(s.acc_enu_mps2, axis=1), horizontal_speed**2 / 1.3, rtol=1e-9)
    radial = np.linalg.norm(s.pos_enu_m[:, :2], axis=1)
    np.testing.assert_allclose(radial, 1.3, rtol=1e-12)
    assert h.end_pos_enu_m[2] == pytest.approx(0.5 + 1.8)
    # 1.5 turns: the end is diametrically opposite the start.
    np.testing.assert_allclose(h.end_pos_enu_m[:2], -h.start_pos_enu_m[:2], atol=1e-9)


def test_polygon_stops_at_every_vertex_and_meets_its_limits() -> None:
    verts = np.array([[0, 0, 1], [1.5, 0, 1], [1.5, 1, 1.5]], dtype=float)
    traj = polygon(verts, speed_mps=0.6, acc_mps2=8.0, stop_s=2.0, closed=True)
    t = np.linspace(0.0, traj.duration_s, 200_001)
    s = traj.sample(t)
    at_rest = np.linalg.norm(s.vel_enu_mps, axis=1) < 1e-12
    # Contiguous rest intervals after the start: one per vertex, 2 s each, at the vertices in order.
    edges = np.flatnonzero(np.diff(at_rest.astype(int)))
    starts, ends = edges[1::2] + 1, np.append(edges[2::2], len(t) - 1)
    assert len(starts) == 3
    for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
        assert t[b] - t[a] == pytest.approx(2.0, abs=2 * (t[1] - t[0]))
        np.testing.assert_allclose(s.pos_enu_m[a:b], np.tile(verts[(k + 1) % 3], (b - a, 1)), atol=1e-9)
    assert traj.max_speed_mps() == pytest.approx(0.6, rel=1e-9)
    assert traj.max_acc_mps2() == pytest.approx(8.0, rel=1e-9)
    with pytest.raises(TrajectoryError, match="too short"):
        polygon([[0, 0, 1], [0.01, 0, 1]], speed_mps=1.0, acc_mps2=1.0, closed=False)


def test_zigzag_never_stops_and_turns_at_the_corner_acceleration() -> None:
    verts = [[-1, -1, 1], [-0.5, 1, 1], [0, -1, 1], [0.5, 1, 1]]
    traj = zigzag(verts, speed_mps=0.47, corner_acc_mps2=10.11)
    t = np.linspace(0.2, traj.duration_s - 0.2, 40001)
    speed = np.linalg.norm(traj.sample(t).vel_enu_mps, axis=1)
    # A linear velocity blend is slowest mid-corner, at |v_in + v_out| / 2: it slows but never stops.
    legs = np.diff(np.array(verts, dtype=float), axis=0)
    legs = 0.47 * legs / np.linalg.norm(legs, axis=1)[:, None]
    slowest = min(np.linalg.norm(a + b) / 2 for a, b in itertools.pairwise(legs))
    assert speed.min() == pytest.approx(slowest, rel=1e-3) and slowest > 0.05
    assert traj.max_acc_mps2() == pytest.approx(10.11, rel=1e-9)
    assert traj.max_speed_mps() == pytest.approx(0.47, rel=1e-9)
    np.testing.assert_allclose(traj.end_pos_enu_m, verts[-1], atol=1e-12)
    # Each corner is cut by |dv| w / 8 (a linear blend's parabola), so the path passes within that of it.
    pos = traj.sample(traj.dense_times_s()).pos_enu_m
    d = np.linalg.norm(pos[:, None, :] - np.array(verts)[None], axis=2)
    assert d.min(axis=0).max() < 0.02


def test_step_jumps_at_the_given_times() -> None:
    traj = build("step")
    t = np.array([0.5, 0.999, 1.0, 2.9, 3.0, 4.9])
    x = traj.sample(t).pos_enu_m[:, 0]
    np.testing.assert_array_equal(x, [0, 0, 1, 1, 0, 0])
    assert traj.duration_s == pytest.approx(15.0)
    assert traj.sample(6.5).pos_enu_m[0, 0] == 1.0  # second repeat


def test_goal_tracking_step_window_holds_the_goal_until_it_changes() -> None:
    """A way-point step (preview false, the default): the controller's horizon does not see the next jump.

    Every horizon sample holds the goal active at the window's first instant, at rest; from the instant of the
    jump the window holds the new goal. ``preview: true`` shows the jump ahead like any other reference.
    """
    assert build("step").goal_changes_s().tolist() == [1.0, 3.0, 6.0, 8.0, 11.0, 13.0]
    text = ("name: s\ntakeoff_altitude_m: 1.0\nstart_hold_s: 1.0\nend_hold_s: 1.0\ntrajectory: {type: step, "
            "from_enu_m: [0, 0, 1], to_enu_m: [1, 0, 1], step_at_s: 1.0, back_at_s: 3.0, duration_s: 5.0}\n")
    mission = parse_mission(text, check_vehicle_model=False)
    ref = mission_reference(mission, home_enu_m=(0.0, 0.0, 1.0))  # already at altitude: hold, then the track
    t_step = ref.track_start_s + 1.0
    np.testing.assert_allclose(ref.goal_changes_s(), [t_step, t_step + 2.0])
    horizon = 0.025 * np.arange(71)  # the LMPC's 70 steps at 40 Hz: 1.75 s, past the jump
    before = ref.window(t_step - 0.5 + horizon)
    np.testing.assert_array_equal(before.pos_enu_m, np.tile([0.0, 0.0, 1.0], (71, 1)))
    assert not before.vel_enu_mps.any() and not before.acc_enu_mps2.any()
    assert ref.sample(t_step - 0.5 + horizon).pos_enu_m[-1, 0] == 1.0  # the full reference does show it
    at = ref.window(t_step + horizon)  # the jump's own instant: the new goal, not yet the jump back
    np.testing.assert_array_equal(at.pos_enu_m[:, 0], np.ones(71))
    after = ref.window(t_step + 1.9 + horizon)  # the jump back is 0.1 s ahead: hidden
    np.testing.assert_array_equal(after.pos_enu_m[:, 0], np.ones(71))
    last = ref.window(t_step + 3.0 + horizon)  # no change left: the reference itself, into the end hold
    np.testing.assert_array_equal(last.pos_enu_m[:, 0], np.zeros(71))
    assert list(last.phase[[0, -1]]) == ["track", "end_hold"]
    with pytest.raises(ValueError, match="ascending"):
        ref.window(t_step - horizon)
    # preview: true shows the jump over the horizon, as sample() does
    previewed = parse_mission(text.replace("type: step,", "type: step, preview: true,"), check_vehicle_model=False)
    ref_p = mission_reference(previewed, home_enu_m=(0.0, 0.0, 1.0))
    assert ref_p.goal_changes_s().size == 0
    t = t_step - 0.5 + horizon
    np.testing.assert_array_equal(ref_p.window(t).pos_enu_m, ref_p.sample(t).pos_enu_m)


def test_goal_tracking_window_keeps_a_moving_reference_up_to_the_goal_change() -> None:
    """Before a goal change the window is the reference itself (a takeoff leg still moves); after, held at rest."""
    mission = parse_mission("name: s\ntakeoff_altitude_m: 1.0\nstart_hold_s: 0.5\n"
                            "trajectory: {type: step, from_enu_m: [0, 0, 1], to_enu_m: [1, 0, 1], step_at_s: 0.5,"
                            " duration_s: 2.0}\n", check_vehicle_model=False)
    ref = mission_reference(mission)  # from the ground: a climb to 1 m, then the hold, then the step
    change = float(ref.goal_changes_s()[0])
    t = np.linspace(change - 1.2, change + 1.0, 45)
    w, s = ref.window(t), ref.sample(t)
    known = t < change
    np.testing.assert_array_equal(w.pos_enu_m[known], s.pos_enu_m[known])
    np.testing.assert_array_equal(w.vel_enu_mps[known], s.vel_enu_mps[known])
    last = int(np.flatnonzero(known)[-1])
    np.testing.assert_array_equal(w.pos_enu_m[~known], np.tile(s.pos_enu_m[last], ((~known).sum(), 1)))
    assert not w.vel_enu_mps[~known].any()


def test_figure_eight_is_paper_002_reference() -> None:
    traj = build_trajectory(
        {"type": "figure_eight", "centre_enu_m": [0, 0, 4], "size_m": 4.0, "period_s": 2 * math.pi}
    )
    t = np.linspace(0, 2 * math.pi, 200)
    expected = np.stack([4 * np.sin(t), 4 * np.sin(t) * np.cos(t), 4 + 0.8 * np.cos(2 * t)], axis=1)
    np.testing.assert_allclose(traj.sample(t).pos_enu_m, expected, atol=1e-12)


def test_mission_reference_timeline() -> None:
    mission = parse_mission(
        """
name: timeline
takeoff_altitude_m: 1.2
start_hold_s: 1.5
end_hold_s: 2.5
trajectory: {type: circle, centre_enu_m: [0, 0, 1.5], radius_m: 1.0, period_s: 8.0, repeats: 2}
""",
        check_vehicle_model=False,
    )
    track = mission.trajectory_obj()
    ref = mission_reference(mission, home_enu_m=(0.3, -0.2, 0.0))
    spans = ref.phase_spans_s
    assert list(spans) == ["takeoff", "start_hold", "track", "end_hold"]
    assert spans["start_hold"][1] - spans["start_hold"][0] == pytest.approx(1.5)
    assert ref.track_end_s - ref.track_start_s == pytest.approx(track.duration_s) == pytest.approx(16.0)
    assert spans["end_hold"][1] - spans["end_hold"][0] == pytest.approx(2.5)
    s0 = ref.sample(0.0)
    np.testing.assert_allclose(s0.pos_enu_m[0], [0.3, -0.2, 0.0], atol=1e-12)
    assert not s0.vel_enu_mps.any()
    t = np.linspace(ref.track_start_s, ref.track_end_s, 101)[1:-1]
    s = ref.sample(t)
    assert set(s.phase) == {"track"}
    np.testing.assert_allclose(s.pos_enu_m, track.sample(t - ref.track_start_s).pos_enu_m, atol=1e-12)
    # The takeoff climbs vertically first: the horizontal position does not move until 1.2 m is reached.
    t_up = np.linspace(0.0, spans["takeoff"][1], 400)
    up = ref.sample(t_up)
    low = up.pos_enu_m[:, 2] < 1.2 - 1e-6
    np.testing.assert_allclose(up.pos_enu_m[low, :2], np.tile([0.3, -0.2], (low.sum(), 1)), atol=1e-9)
    assert np.all(np.linalg.norm(up.vel_enu_mps, axis=1) <= 0.8 + 1e-3)
    # Position is continuous across every phase boundary.
    for b in ref.starts_s[1:-1]:
        np.testing.assert_allclose(ref.sample(b - 1e-9).pos_enu_m, ref.sample(b + 1e-9).pos_enu_m, atol=1e-6)
    assert list(ref.phase_at([-1.0, ref.duration_s + 3.0])) == ["takeoff", "end_hold"]

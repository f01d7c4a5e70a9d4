"""Feasibility sets and metrics (eq. 15-17): closed-form answers, brute force over dense boundaries."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.control.types import MpcConfig
from companion.model.small_angle import linearisation_error, small_angle_tilt_rad
from companion.model.vehicle_model import GRAVITY_MPS2, load_vehicle_model
from companion.recipe.achievable import acceleration_sets, drag_shift
from companion.recipe.feasibility import feasibility, relative_margin, sample_weights
from companion.recipe.sets import Ball, Box, TiltedThrustShell, VerticalCylinder
from flightcore.frames import matrix_from_euler_zyx

RNG = np.random.default_rng(7)


# --------------------------------------------------------------------------------------------- brute force
def _box_boundary(lo: np.ndarray, hi: np.ndarray, n: int = 120) -> np.ndarray:
    faces = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        u, v = np.meshgrid(np.linspace(lo[others[0]], hi[others[0]], n), np.linspace(lo[others[1]], hi[others[1]], n))
        for value in (lo[axis], hi[axis]):
            f = np.empty((u.size, 3))
            f[:, axis], f[:, others[0]], f[:, others[1]] = value, u.ravel(), v.ravel()
            faces.append(f)
    return np.vstack(faces)


def _cylinder_boundary(c: VerticalCylinder, n: int = 300) -> np.ndarray:
    th = np.linspace(0.0, 2.0 * np.pi, n)
    t, z = np.meshgrid(th, np.linspace(c.z_lo, c.z_hi, n))
    side = np.column_stack([c.radius * np.cos(t.ravel()), c.radius * np.sin(t.ravel()), z.ravel()])
    t, r = np.meshgrid(th, np.linspace(0.0, c.radius, n))
    caps = [np.column_stack([r.ravel() * np.cos(t.ravel()), r.ravel() * np.sin(t.ravel()), np.full(r.size, h)])
            for h in (c.z_lo, c.z_hi)]
    return np.vstack([side, *caps]) + np.array([*c.axis_xy, 0.0])


def _shell_point(s: TiltedThrustShell, rho: np.ndarray, tilt: np.ndarray, heading: np.ndarray) -> np.ndarray:
    return s.apex + rho[:, None] * np.column_stack(
        [np.sin(tilt) * np.cos(heading), np.sin(tilt) * np.sin(heading), np.cos(tilt)]
    )


def _shell_boundary(s: TiltedThrustShell, n: int = 300) -> np.ndarray:
    th, tilt = np.meshgrid(np.linspace(0.0, 2.0 * np.pi, n), np.linspace(0.0, s.max_tilt_rad, n))
    parts = [_shell_point(s, np.full(th.size, rho), tilt.ravel(), th.ravel()) for rho in (s.rho_min, s.rho_max)]
    th, rho = np.meshgrid(np.linspace(0.0, 2.0 * np.pi, n), np.linspace(s.rho_min, s.rho_max, n))
    parts.append(_shell_point(s, rho.ravel(), np.full(rho.size, s.max_tilt_rad), th.ravel()))
    return np.vstack(parts)


def _brute(points: np.ndarray, boundary: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(min distance, max distance, min ||p - q|| / ||q||) over the sampled boundary."""
    d = np.linalg.norm(points[:, None, :] - boundary[None], axis=2)
    return d.min(axis=1), d.max(axis=1), (d / np.linalg.norm(boundary, axis=1)[None]).min(axis=1)


# --------------------------------------------------------------------------------------------- closed form
def test_box_signed_distance_and_nearest_point_closed_form() -> None:
    box = Box(np.array([-1.0, -1.0, -1.0]), np.array([1.0, 2.0, 3.0]))
    pts = np.array([[0.5, 0.0, 0.0], [0.0, 1.9, 0.0], [3.0, 0.0, 0.0], [2.0, 3.0, 0.0], [2.0, 3.0, 5.0]])
    sd, q = box.signed_distance(pts)
    np.testing.assert_allclose(sd, [0.5, 0.1, -2.0, -math.sqrt(2.0), -math.sqrt(1.0 + 1.0 + 4.0)])
    np.testing.assert_allclose(q, [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [1.0, 0.0, 0.0], [1.0, 2.0, 0.0], [1.0, 2.0, 3.0]])
    # farthest point of a box: the opposite corner
    np.testing.assert_allclose(box.farthest_distance(np.zeros(3)), math.sqrt(1.0 + 4.0 + 9.0))


def test_ball_signed_distance_closed_form() -> None:
    ball = Ball(np.array([1.0, 0.0, 0.0]), 2.0)
    sd, q = ball.signed_distance(np.array([[1.0, 0.5, 0.0], [5.0, 0.0, 0.0]]))
    np.testing.assert_allclose(sd, [1.5, -2.0])
    np.testing.assert_allclose(q, [[1.0, 2.0, 0.0], [3.0, 0.0, 0.0]])
    np.testing.assert_allclose(ball.farthest_distance(np.array([[5.0, 0.0, 0.0]])), 6.0)


@pytest.mark.parametrize(("rho", "radius"), [(0.5, 2.0), (1.5, 2.0), (3.0, 2.0), (7.0, 2.0)])
def test_metrics_on_a_ball_around_hover_match_closed_form(rho: float, radius: float) -> None:
    """Points on a circle of radius rho against a ball of radius R around 0: every q has ||q|| = R, so
    FM = R - rho, PFM = AF = (R - rho) / R, inside or out (ratios above 1 included)."""
    ang = np.linspace(0.0, 2.0 * np.pi, 50, endpoint=False)
    pts = np.column_stack([rho * np.cos(ang), rho * np.sin(ang), np.zeros_like(ang)])
    f = feasibility(pts, Ball(np.zeros(3), radius))
    assert f.fm_mps2 == pytest.approx(radius - rho, abs=1e-12)
    assert f.pfm == pytest.approx((radius - rho) / radius, abs=1e-12)
    assert f.af == pytest.approx((radius - rho) / radius, abs=1e-9)
    assert f.inside_fraction == (1.0 if rho < radius else 0.0)


def test_point_outside_a_box_pfm_uses_the_nearest_boundary_point() -> None:
    box = Box(np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0]))
    f = feasibility(np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]), box)
    assert f.fm_mps2 == pytest.approx(-2.0)
    assert f.worst_index == 1
    np.testing.assert_allclose(f.worst_boundary_enu_mps2, [1.0, 0.0, 0.0])
    assert f.pfm == pytest.approx(-2.0)  # FM / ||q*|| = -2 / 1


def test_relative_margin_is_eq17_minimum_over_the_boundary() -> None:
    """The bisection's min ||p - q|| / ||q|| never exceeds a dense brute force and is within its grid."""
    lo, hi = np.array([-1.0, -0.7, -2.0]), np.array([1.5, 1.0, 0.8])
    box = Box(lo, hi)
    pts = RNG.normal(size=(40, 3)) * 2.0
    rel = relative_margin(pts, box)
    _, _, ratio = _brute(pts, _box_boundary(lo, hi))
    assert np.all(np.abs(rel) <= ratio + 1e-9)
    np.testing.assert_allclose(np.abs(rel), ratio, atol=0.01)
    assert np.any(np.abs(rel) > 1.0)  # far outside: ratios above 1 are found too
    np.testing.assert_array_equal(rel >= 0.0, box.contains(pts))


@pytest.mark.parametrize("kind", ["cylinder", "shell"])
def test_revolved_sets_against_brute_force(kind: str) -> None:
    if kind == "cylinder":
        s = VerticalCylinder(1.4, -7.9, 6.4, axis_xy=(0.3, -0.2))
        boundary = _cylinder_boundary(s)
        tol = 0.01
    else:
        s = TiltedThrustShell(np.array([0.2, 0.1, -9.8]), 1.9, 16.2, 0.785)
        boundary = _shell_boundary(s)
        tol = 0.06  # the shell is larger: the brute-force grid is coarser
    pts = RNG.normal(size=(40, 3)) * np.array([4.0, 4.0, 6.0])
    sd, q = s.signed_distance(pts)
    dmin, dmax, ratio = _brute(pts, boundary)
    assert np.all(np.abs(sd) <= dmin + 1e-9)  # an exact nearest point is never beaten by a sample
    np.testing.assert_allclose(np.abs(sd), dmin, atol=tol)
    np.testing.assert_allclose(np.linalg.norm(pts - q, axis=1), np.abs(sd), atol=1e-9)
    np.testing.assert_allclose(s.signed_distance(q)[0], 0.0, atol=1e-9)  # q is on the boundary
    assert np.all(s.farthest_distance(pts) >= dmax - 1e-9)
    np.testing.assert_allclose(s.farthest_distance(pts), dmax, atol=tol)
    rel = relative_margin(pts, s)
    assert np.all(np.abs(rel) <= ratio + 1e-9)
    np.testing.assert_allclose(np.abs(rel), ratio, atol=tol)


def test_shell_membership_matches_its_definition() -> None:
    s = TiltedThrustShell(np.array([0.0, 0.0, -9.8]), 2.0, 16.0, 0.6)
    n = 500
    rho = RNG.uniform(0.0, 20.0, n)
    tilt = RNG.uniform(0.0, np.pi, n)
    pts = _shell_point(s, rho, tilt, RNG.uniform(0.0, 2.0 * np.pi, n))
    expected = (rho >= 2.0) & (rho <= 16.0) & (tilt <= 0.6)
    np.testing.assert_array_equal(s.contains(pts), expected)


# --------------------------------------------------------------------------------------------- controller sets
def _default_sets(small_angle_rad: float = 0.14):
    model = load_vehicle_model("default_quad")
    lim = MpcConfig().limits(model)
    return model, lim, acceleration_sets(model, lim, lim, small_angle_rad)


def test_nmpc_set_is_eq1b_thrust_and_tilt_range() -> None:
    """R(roll, pitch) [0, 0, T] / m - g e_z is inside for T and tilt within the limits, outside beyond."""
    model, lim, sets = _default_sets()
    n = 400
    roll, pitch, yaw = RNG.uniform(-0.8, 0.8, n), RNG.uniform(-0.8, 0.8, n), RNG.uniform(-np.pi, np.pi, n)
    thrust = RNG.uniform(0.0, 1.3 * lim.max_thrust_n, n)
    acc = np.array([matrix_from_euler_zyx(r, p, y)[:, 2] * t / model.mass_kg
                    for r, p, y, t in zip(roll, pitch, yaw, thrust, strict=True)])
    acc[:, 2] -= GRAVITY_MPS2
    tilt = np.arccos(np.cos(roll) * np.cos(pitch))
    ok = (tilt <= lim.max_tilt_rad) & (thrust >= lim.min_thrust_n) & (thrust <= lim.max_thrust_n)
    margin = np.abs(sets.nmpc.signed_distance(acc)[0])
    clear = margin > 1e-9  # points exactly on the boundary are either
    np.testing.assert_array_equal(sets.nmpc.contains(acc)[clear], ok[clear])


def test_lmpc_set_is_the_linear_models_tilt_disc_and_thrust_range() -> None:
    model, lim, sets = _default_sets(0.14)
    cyl = sets.lmpc
    assert cyl.radius == pytest.approx(GRAVITY_MPS2 * 0.14)  # a_xy = g [pitch, -roll] on the tilt disc
    assert cyl.z_lo == pytest.approx(lim.min_thrust_n / model.mass_kg - GRAVITY_MPS2)
    assert cyl.z_hi == pytest.approx(lim.max_thrust_n / model.mass_kg - GRAVITY_MPS2)
    assert sets.lmpc_tilt_source == "small-angle bound"
    wide = acceleration_sets(model, lim, lim, 1.2)  # beyond the controller's own limit: that limit rules
    assert wide.lmpc_tilt_rad == lim.max_tilt_rad
    assert wide.lmpc_tilt_source == "controller tilt limit"


def test_small_angle_bound_is_where_the_linearisation_error_reaches_the_tolerance() -> None:
    tilt = small_angle_tilt_rad(0.01)
    # independent: the worst error of [pitch, -roll, 1] against R e_z over many directions of that tilt
    ang = np.linspace(0.0, 2.0 * np.pi, 2000)

    def worst(t: float) -> float:
        return max(np.linalg.norm(matrix_from_euler_zyx(t * math.sin(a), t * math.cos(a), 0.0)[:, 2]
                                  - np.array([t * math.cos(a), -t * math.sin(a), 1.0])) for a in ang)

    assert worst(tilt) == pytest.approx(0.01, abs=2e-5)
    assert worst(0.98 * tilt) < 0.01 < worst(1.02 * tilt)
    assert linearisation_error(tilt) == pytest.approx(0.01, abs=1e-9)
    with pytest.raises(ValueError, match="tolerance"):
        small_angle_tilt_rad(-1.0)


def test_drag_shifts_the_set_by_minus_d_v_over_m() -> None:
    """Cruising at constant velocity (a = 0): the demand is D v / m, so FM = R - |D v| / m exactly."""
    model, _, sets = _default_sets(0.14)
    v = np.array([[1.2, 0.0, 0.0]] * 5)
    shift = drag_shift(model, v)
    np.testing.assert_allclose(shift[0], -model.drag * v[0] / model.mass_kg)
    f = feasibility(np.zeros((5, 3)), sets.lmpc, shift)
    assert f.fm_mps2 == pytest.approx(sets.lmpc.radius - model.drag[0] * 1.2 / model.mass_kg)


def test_weights_time_and_arc() -> None:
    t = np.array([0.0, 1.0, 3.0])
    acc = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [3.0, 1.0, 0.0]])
    np.testing.assert_allclose(sample_weights(t, acc, "time"), [0.5, 1.5, 1.0] / np.float64(3.0))
    np.testing.assert_allclose(sample_weights(t, acc, "arc"), [1.5, 2.0, 0.5] / np.float64(4.0))
    np.testing.assert_allclose(sample_weights(t, np.zeros((3, 3)), "arc"), sample_weights(t, acc, "time"))


def test_bad_input_is_a_clear_error() -> None:
    box = Box(np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="non-finite"):
        feasibility(np.array([[0.0, np.nan, 0.0]]), box)
    with pytest.raises(ValueError, match="shape"):
        feasibility(np.zeros((4, 2)), box)
    with pytest.raises(ValueError, match="weights"):
        feasibility(np.zeros((2, 3)), box, weights=np.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="hi"):
        Box(np.zeros(3), np.array([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="max_tilt_rad"):
        TiltedThrustShell(np.zeros(3), 0.0, 1.0, 2.0)
    with pytest.raises(ValueError, match="weighting"):
        sample_weights(np.arange(3.0), np.zeros((3, 3)), "space")  # type: ignore[arg-type]

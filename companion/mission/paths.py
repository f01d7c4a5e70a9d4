"""Geometric paths parameterised by arc length, p(s) for s in [0, length] (ENU, m), for contouring control.

Model predictive contouring control (seed 000, MPCC) tracks a path, not a trajectory in time: its progress state
is the arc length s, and its errors are measured against p(s) at the predicted s. Following that paper, way-points
are interpolated by a cubic spline (periodic for a closed path) in a chord-length parameter u, then
re-parameterised by arc length: s(u) by Gauss-Legendre quadrature of |p'(u)| per interval, u(s) by inverting that
monotone map on a dense grid, and p(s) as a cubic spline through the re-sampled points, so that |p'(s)| = 1 to
the sampling's accuracy (``ArcLengthPath.speed_error`` reports how far). A time-parameterised geometric
trajectory (circle, figure-eight, Lissajous, polygon, gates) becomes a path through its own dense samples
(``from_trajectory``), so MPCC and the time-based controllers fly the same geometry.

Errors (the paper's Fig.): for a position p and a path parameter s, e = p - p(s) splits into the lag error
e_l = t(s) . e along the unit tangent and the contour error e_c = e - e_l t(s) across the path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from companion.mission.trajectories import (
    Placed,
    Repeated,
    Trajectory,
    TrajectoryError,
    config_heading,
    register_builder,
)

_GAUSS_NODES, _GAUSS_WEIGHTS = np.polynomial.legendre.leggauss(8)
_SAMPLES_PER_M = 200  # re-sampling density of u(s): a 1 m figure-eight lobe gets 200 points
_MIN_SAMPLES = 400
_MAX_SAMPLES = 200_000
_DUPLICATE_M = 1e-9  # way-points closer than this are one point


def _lengths(spline: CubicSpline, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Arc length of ``spline`` from each ``lo`` to its ``hi`` (8-point Gauss-Legendre: exact enough for a
    cubic's speed, the square root of a quartic, on one interval of its knots)."""
    half = 0.5 * (hi - lo)
    u = (0.5 * (hi + lo))[:, None] + half[:, None] * _GAUSS_NODES[None, :]
    speed = np.linalg.norm(spline(u.ravel(), 1), axis=1).reshape(u.shape)
    return half * (speed @ _GAUSS_WEIGHTS)


@dataclass(frozen=True)
class PathErrors:
    """Lag (along the tangent, m, signed: + ahead of p(s)) and contour (across, m) errors of positions."""

    lag_m: np.ndarray  # (n,)
    contour_enu_m: np.ndarray  # (n, 3), orthogonal to the tangent

    @property
    def contour_m(self) -> np.ndarray:
        return np.linalg.norm(self.contour_enu_m, axis=1)


class ArcLengthPath:
    """p(s), its unit tangent and curvature; ``closed``: s wraps modulo ``length_m`` (a lap)."""

    def __init__(self, spline_s: CubicSpline, length_m: float, closed: bool) -> None:
        self._p = spline_s
        self._dp = spline_s.derivative(1)
        self._ddp = spline_s.derivative(2)
        self.length_m = float(length_m)
        self.closed = bool(closed)
        knots = np.asarray(spline_s.x, dtype=float)
        if not np.allclose(np.diff(knots), knots[1] - knots[0], rtol=1e-9, atol=1e-12 * max(1.0, self.length_m)):
            raise ValueError("an arc-length path's spline has uniform knots in s")
        self._knots, self._intervals = knots, knots.size - 1
        self._inv_ds = self._intervals / (knots[-1] - knots[0])
        self._coef = np.ascontiguousarray(np.transpose(spline_s.c, (1, 0, 2)))  # (intervals, 4, 3)

    # ---- construction -----------------------------------------------------------------------------------
    @classmethod
    def from_waypoints(cls, points_enu_m: Sequence[Sequence[float]] | np.ndarray, closed: bool = False
                       ) -> ArcLengthPath:
        """A cubic spline through the way-points (periodic when ``closed``: the last joins the first smoothly),
        re-parameterised by arc length."""
        pts = np.asarray(points_enu_m, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise TrajectoryError("path points must be a list of [x, y, z] points (ENU, m)", ("waypoints_enu_m",))
        if closed and pts.shape[0] > 1 and np.linalg.norm(pts[-1] - pts[0]) <= _DUPLICATE_M:
            pts = pts[:-1]  # a closed path written with its first point repeated at the end
        steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        if np.any(steps <= _DUPLICATE_M):
            k = int(np.flatnonzero(steps <= _DUPLICATE_M)[0])
            raise TrajectoryError(f"path points {k} and {k + 1} are the same point", ("waypoints_enu_m",))
        need = 3 if closed else 2
        if pts.shape[0] < need:
            raise TrajectoryError(f"a {'closed' if closed else 'open'} path needs at least {need} distinct points, "
                                  f"got {pts.shape[0]}", ("waypoints_enu_m",))
        if closed:
            pts = np.vstack([pts, pts[:1]])
            steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        u = np.concatenate([[0.0], np.cumsum(steps)])  # chord length: no overshoot between uneven points
        bc = "periodic" if closed else ("natural" if pts.shape[0] == 2 else "not-a-knot")  # 2 points: a line
        return cls._from_parametric(CubicSpline(u, pts, bc_type=bc), u, closed)

    @classmethod
    def from_trajectory(cls, trajectory: Trajectory, closed: bool | None = None, dt_s: float = 0.01
                        ) -> ArcLengthPath:
        """The geometry of a time-parameterised trajectory, its timing dropped: a path through its positions
        every ``dt_s`` (rests, where the position does not move, drop out). ``closed`` None: closed when the
        trajectory ends where it starts."""
        t = np.arange(0.0, trajectory.duration_s + 0.5 * dt_s, dt_s)
        pos = trajectory.sample(np.clip(t, 0.0, trajectory.duration_s)).pos_enu_m
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pos, axis=0), axis=1) > 1e-6])
        pos = pos[keep]
        if closed is None:
            closed = bool(np.linalg.norm(pos[-1] - pos[0]) < 1e-6)
        return cls.from_waypoints(pos, closed=closed)

    @classmethod
    def _from_parametric(cls, spline_u: CubicSpline, knots_u: np.ndarray, closed: bool) -> ArcLengthPath:
        s_knots = np.concatenate([[0.0], np.cumsum(_lengths(spline_u, knots_u[:-1], knots_u[1:]))])
        length = float(s_knots[-1])
        n = int(min(_MAX_SAMPLES, max(_MIN_SAMPLES, math.ceil(length * _SAMPLES_PER_M))))
        # u(s): per interval of u, Newton on s(u) = target from the linear guess (s is monotone: speed > 0)
        s_grid = np.linspace(0.0, length, n + 1)
        k = np.clip(np.searchsorted(s_knots, s_grid, side="right") - 1, 0, knots_u.size - 2)
        u0, u1 = knots_u[k], knots_u[k + 1]
        frac = (s_grid - s_knots[k]) / np.maximum(s_knots[k + 1] - s_knots[k], 1e-300)
        u = u0 + frac * (u1 - u0)
        for _ in range(6):
            s_at = s_knots[k] + _lengths(spline_u, u0, u)
            speed = np.linalg.norm(spline_u(u, 1), axis=1)
            u = np.clip(u - (s_at - s_grid) / np.maximum(speed, 1e-12), u0, u1)
        points = spline_u(u)
        if closed:
            points[-1] = points[0]
        spline_s = CubicSpline(s_grid, points, bc_type="periodic" if closed else "not-a-knot")
        return cls(spline_s, length, closed)

    def moved(self, offset_enu_m: Sequence[float] | np.ndarray) -> ArcLengthPath:
        """The same path shifted by ``offset_enu_m`` (a mission placed at the take-off point)."""
        offset = np.asarray(offset_enu_m, dtype=float).reshape(3)
        if not np.any(offset):
            return self
        spline = CubicSpline(self._p.x, self._p(self._p.x) + offset, bc_type="periodic" if self.closed else
                             "not-a-knot")
        return ArcLengthPath(spline, self.length_m, self.closed)

    # ---- evaluation -------------------------------------------------------------------------------------
    def wrap(self, s_m: float | np.ndarray) -> np.ndarray:
        """s inside [0, length]: modulo a lap when closed, clipped at the ends when open."""
        s = np.asarray(s_m, dtype=float)
        return np.mod(s, self.length_m) if self.closed else np.clip(s, 0.0, self.length_m)

    def position(self, s_m: float | np.ndarray) -> np.ndarray:
        return np.asarray(self._p(self.wrap(s_m)))

    def tangent(self, s_m: float | np.ndarray) -> np.ndarray:
        """Unit tangent (normalised: the re-parameterisation leaves |p'(s)| within ``speed_error`` of 1)."""
        d = np.asarray(self._dp(self.wrap(s_m)))
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def derivatives(self, s_m: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p'(s) (unit, to ``speed_error``) and p''(s) (the curvature vector: kappa times the normal)."""
        s = self.wrap(s_m)
        return np.asarray(self._dp(s)), np.asarray(self._ddp(s))

    def curvature_per_m(self, s_m: float | np.ndarray) -> np.ndarray:
        """|p' x p''| / |p'|^3: 1 / the radius of the osculating circle."""
        s = self.wrap(s_m)
        d, dd = np.asarray(self._dp(s)), np.asarray(self._ddp(s))
        return np.linalg.norm(np.cross(d, dd), axis=-1) / np.linalg.norm(d, axis=-1) ** 3

    def local(self, s_m: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, p', p'') at ``s_m`` by Horner on the spline's own coefficients: the same numbers as ``position`` and
        ``derivatives`` (to rounding) at a fraction of their cost, for a controller that asks every tick. The
        knots of an arc-length path are uniform in s, so the interval is a division, not a search."""
        if isinstance(s_m, float):
            s = s_m % self.length_m if self.closed else min(max(s_m, 0.0), self.length_m)
            i = min(int(s * self._inv_ds), self._intervals - 1)
            h = s - self._knots[i]
            powers = np.array([[h * h * h, h * h, h, 1.0], [3.0 * h * h, 2.0 * h, 1.0, 0.0], [6.0 * h, 2.0, 0.0, 0.0]])
            p, d, dd = powers @ self._coef[i]
            return p, d, dd
        s = self.wrap(s_m)
        i = np.minimum((s * self._inv_ds).astype(np.intp), self._intervals - 1)
        h = (s - self._knots[i])[..., None]
        c = self._coef[i]  # (..., 4, 3), highest power first
        c0, c1, c2 = c[..., 0, :], c[..., 1, :], c[..., 2, :]
        return ((c0 * h + c1) * h + c2) * h + c[..., 3, :], (3.0 * c0 * h + 2.0 * c1) * h + c2, 6.0 * c0 * h + 2.0 * c1

    def speed_error(self, samples: int = 4001) -> float:
        """max | |p'(s)| - 1 | over the path: how well s is the arc length."""
        s = np.linspace(0.0, self.length_m, samples)
        return float(np.max(np.abs(np.linalg.norm(self._dp(s), axis=1) - 1.0)))

    def errors(self, pos_enu_m: np.ndarray, s_m: float | np.ndarray) -> PathErrors:
        """Lag and contour errors of positions (n, 3) against p(s) at their parameters (n,)."""
        p = np.atleast_2d(np.asarray(pos_enu_m, dtype=float))
        s = np.broadcast_to(np.asarray(s_m, dtype=float), (p.shape[0],))
        e = p - self.position(s)
        t = self.tangent(s)
        lag = np.einsum("ij,ij->i", e, t)
        return PathErrors(lag, e - lag[:, None] * t)

    def nearest_s(self, pos_enu_m: Sequence[float] | np.ndarray, s_guess_m: float | None = None,
                  window_m: float | None = None) -> float:
        """The parameter of the path point nearest ``pos``: over the whole path, or within ``window_m`` of a
        guess (progress: the nearest point ahead of where the vehicle was, not across a crossing)."""
        p = np.asarray(pos_enu_m, dtype=float)
        if s_guess_m is None or window_m is None:
            lo, hi = 0.0, self.length_m
        else:
            lo, hi = s_guess_m - window_m, s_guess_m + window_m
            if not self.closed:
                lo, hi = max(lo, 0.0), min(hi, self.length_m)
        grid = np.linspace(lo, hi, max(64, math.ceil((hi - lo) * _SAMPLES_PER_M / 4) + 1))
        s = float(grid[np.argmin(np.linalg.norm(self.position(grid) - p, axis=1))])
        for _ in range(8):  # Newton on d/ds |p(s) - pos|^2 / 2 = t . (p(s) - pos)
            e = self.position(s) - p
            d, dd = self.derivatives(s)
            g, h = float(e @ d), float(d @ d + e @ dd)
            if h <= 0.0:
                break
            s = min(max(s - g / h, lo), hi)
        return float(self.wrap(s)) if self.closed else s


class PathTrajectory(Trajectory):
    """A path flown in time: along p(s) at ``speed_mps``, speeding up and slowing down at ``acc_mps2`` (a
    trapezoid in s), ``laps`` times round a closed path. The time-based controllers fly this to compare with
    contouring on the same geometry: v = s' p'(s), a = s'' p'(s) + s'^2 p''(s)."""

    def __init__(self, path: ArcLengthPath, speed_mps: float, acc_mps2: float, laps: int = 1,
                 yaw_rad: float = 0.0) -> None:
        if not (math.isfinite(speed_mps) and speed_mps > 0.0):
            raise TrajectoryError(f"speed_mps must be > 0, got {speed_mps}", ("speed_mps",))
        if not (math.isfinite(acc_mps2) and acc_mps2 > 0.0):
            raise TrajectoryError(f"acc_mps2 must be > 0, got {acc_mps2}", ("acc_mps2",))
        if not (isinstance(laps, int) and laps >= 1) or (laps > 1 and not path.closed):
            raise TrajectoryError(f"laps must be 1 for an open path and >= 1 for a closed one, got {laps}", ("laps",))
        self.path = path
        self.distance_m = path.length_m * laps
        # trapezoid (or triangle when the distance is too short to reach the speed)
        self.cruise_mps = min(float(speed_mps), math.sqrt(acc_mps2 * self.distance_m))
        self.acc_mps2 = float(acc_mps2)
        self.ramp_s = self.cruise_mps / self.acc_mps2
        cruise_m = self.distance_m - self.cruise_mps * self.ramp_s
        self.duration_s = 2.0 * self.ramp_s + cruise_m / self.cruise_mps
        self.yaw_const_rad = float(yaw_rad)

    def progress(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """s(t), s'(t), s''(t) (m, m/s, m/s²): the distance flown along the path, unwrapped over laps."""
        t = np.asarray(t_s, dtype=float)
        a, v, ramp, end = self.acc_mps2, self.cruise_mps, self.ramp_s, self.duration_s
        up, down = t < ramp, t > end - ramp
        left = np.maximum(end - t, 0.0)
        s = np.where(up, 0.5 * a * t**2, np.where(down, self.distance_m - 0.5 * a * left**2, 0.5 * a * ramp**2
                                                  + v * (t - ramp)))
        ds = np.where(up, a * t, np.where(down, a * left, v))
        dds = np.where(up, a, np.where(down, -a, 0.0))
        return s, ds, dds

    def _evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s, ds, dds = self.progress(t_s)
        d1, d2 = self.path.derivatives(s)
        return self.path.position(s), ds[:, None] * d1, dds[:, None] * d1 + (ds * ds)[:, None] * d2

    def breakpoints_s(self) -> np.ndarray:
        return np.array([0.0, self.ramp_s, self.duration_s - self.ramp_s, self.duration_s])


def contouring_path(track: Trajectory) -> tuple[ArcLengthPath, float]:
    """The path a contouring controller flies for a mission's track (placed or not, repeated or not) and the
    distance along it to the end (every lap): a ``path`` trajectory's own spline, else the geometry of the
    time-based trajectory's one lap (``ArcLengthPath.from_trajectory``)."""
    offset = np.zeros(3)
    base = track
    if isinstance(base, Placed):
        offset, base = base.offset_enu_m, base.base
    laps = 1
    if isinstance(base, Repeated):
        laps, base = base.repeats, base.base
    if isinstance(base, PathTrajectory):
        path = base.path
        laps *= round(base.distance_m / path.length_m)
    else:
        path = ArcLengthPath.from_trajectory(base)
    if laps > 1 and not path.closed:
        raise TrajectoryError("laps (repeats > 1) need a closed path", ("repeats",))
    return path.moved(offset), laps * path.length_m


def _path_trajectory(cfg: object) -> Trajectory:
    """``trajectory: {type: path}``: the spline through the way-points, flown in time for the time-based
    controllers (``repeats`` laps round a closed path, without stopping between them)."""
    path = ArcLengthPath.from_waypoints(cfg.waypoints_enu_m, closed=cfg.closed)  # type: ignore[attr-defined]
    laps = int(cfg.repeats)  # type: ignore[attr-defined]
    traj = PathTrajectory(path, cfg.speed_mps, cfg.acc_mps2, laps, config_heading(cfg))  # type: ignore[attr-defined]
    traj.repeats_itself = True
    return traj


register_builder("path", _path_trajectory)

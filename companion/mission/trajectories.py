"""Reference trajectories in world ENU (metres, seconds), with analytic derivatives.

Every trajectory is defined on [0, duration_s]; sampling clips time so that before the start the reference is
the start point at rest and after the end it is the end point at rest (the mission holds there).
Shapes whose derivatives are analytic (sinusoids, helices, velocity blends, polynomials) return them exactly;
nothing here differentiates numerically.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from companion.mission.minsnap import PiecewisePolynomial, min_snap_within_limits, solve_min_snap

_DENSE_DT_S = 0.002  # sampling step for max speed / acceleration
_MAX_DENSE = 400_000


class TrajectoryError(ValueError):
    """A trajectory that cannot be built; ``loc`` is the config field at fault (for the mission loader)."""

    def __init__(self, message: str, loc: tuple[str | int, ...] = ()):
        super().__init__(message)
        self.loc = loc


@dataclass(frozen=True)
class TrajectorySample:
    """Reference at n instants: pos (n, 3) m, vel (n, 3) m/s, acc (n, 3) m/s², yaw (n,) rad, all ENU."""

    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    acc_enu_mps2: np.ndarray
    yaw_rad: np.ndarray

    def __len__(self) -> int:
        return int(self.pos_enu_m.shape[0])


def _vec3(value: Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise TrajectoryError(f"{name} must be 3 finite numbers [x, y, z] (ENU, m)", (name,))
    return arr


def _points(value: Sequence[Sequence[float]] | np.ndarray, name: str, minimum: int = 2) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.all(np.isfinite(arr)):
        raise TrajectoryError(f"{name} must be a list of [x, y, z] points (ENU, m)", (name,))
    if arr.shape[0] < minimum:
        raise TrajectoryError(f"{name} needs at least {minimum} points, got {arr.shape[0]}", (name,))
    return arr


def _positive(value: float, name: str) -> float:
    if not (math.isfinite(value) and value > 0.0):
        raise TrajectoryError(f"{name} must be > 0, got {value}", (name,))
    return float(value)


def clamp(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``np.clip`` for finite bounds without its Python-level dispatch (~10 us a call, here ~1): a controller
    samples its horizon's reference every tick, through several clips."""
    return np.minimum(np.maximum(x, lo), hi)


class Trajectory(ABC):
    """A reference p(t), v(t), a(t), yaw(t) on [0, duration_s]."""

    duration_s: float
    yaw_const_rad: float = 0.0
    repeats_itself: bool = False  # built with its config's repeats inside (``from_config`` does not repeat it)

    @abstractmethod
    def _evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration (each (n, 3)) at times already inside [0, duration_s]."""

    def _yaw(self, t_s: np.ndarray) -> np.ndarray:
        return np.full(t_s.shape, self.yaw_const_rad)

    def breakpoints_s(self) -> np.ndarray:
        """Times where velocity or acceleration may be non-smooth (corners, blend edges, steps)."""
        return np.array([0.0, self.duration_s])

    def goal_changes_s(self) -> np.ndarray:
        """Instants where the goal changes unannounced (an un-previewed way-point step), ascending.

        A controller's horizon must not see past the next one: before it, the window holds the goal it has.
        Trajectories that are known in advance (every shape but a goal-tracking step) have none.
        """
        return np.empty(0)

    def sample(self, t_s: float | np.ndarray) -> TrajectorySample:
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if t.ndim != 1:
            raise ValueError("t_s must be a scalar or a 1-D array of times")
        if not np.all(np.isfinite(t)):
            raise ValueError("t_s must be finite")
        tc = clamp(t, 0.0, self.duration_s)
        pos, vel, acc = self._evaluate(tc)
        outside = (t < 0.0) | (t > self.duration_s)
        vel = np.where(outside[:, None], 0.0, vel)
        acc = np.where(outside[:, None], 0.0, acc)
        return TrajectorySample(pos, vel, acc, self._yaw(tc))

    @property
    def start_pos_enu_m(self) -> np.ndarray:
        return self._evaluate(np.array([0.0]))[0][0]

    @property
    def end_pos_enu_m(self) -> np.ndarray:
        return self._evaluate(np.array([self.duration_s]))[0][0]

    def dense_times_s(self, dt_s: float = _DENSE_DT_S) -> np.ndarray:
        n = int(min(_MAX_DENSE, max(2, math.ceil(self.duration_s / dt_s) + 1)))
        grid = np.linspace(0.0, self.duration_s, n)
        return np.unique(np.concatenate([grid, np.clip(self.breakpoints_s(), 0.0, self.duration_s)]))

    def max_speed_mps(self) -> float:
        """Largest ‖v‖ over the trajectory, by dense sampling (step 2 ms)."""
        return float(np.max(np.linalg.norm(self.sample(self.dense_times_s()).vel_enu_mps, axis=1)))

    def max_acc_mps2(self) -> float:
        """Largest ‖a‖ over the trajectory, by dense sampling (step 2 ms)."""
        return float(np.max(np.linalg.norm(self.sample(self.dense_times_s()).acc_enu_mps2, axis=1)))

    def is_periodic(self, tol: float = 1e-6) -> bool:
        """End state equals start state (position, velocity, acceleration): it can repeat seamlessly."""
        p, v, a = self._evaluate(np.array([0.0, self.duration_s]))
        scale = 1.0 + float(np.max(np.abs(p)))
        return bool(
            np.allclose(p[0], p[1], atol=tol * scale)
            and np.allclose(v[0], v[1], atol=tol * (1.0 + np.max(np.abs(v))))
            and np.allclose(a[0], a[1], atol=tol * (1.0 + np.max(np.abs(a))))
        )

    @classmethod
    def from_config(cls, cfg: Any) -> Trajectory:
        """Build from a validated trajectory config (``companion.mission.schema.validate_trajectory_config``; a
        plain mapping goes through ``companion.mission.schema.build_trajectory``)."""
        builder = _BUILDERS.get(cfg.type)
        if builder is None:
            raise TrajectoryError(f"unknown trajectory type {cfg.type!r}", ("type",))
        traj = builder(cfg)
        repeats = int(getattr(cfg, "repeats", 1))
        if repeats > 1 and not traj.repeats_itself:
            traj = Repeated(traj, repeats)
        return traj


class Repeated(Trajectory):
    """A periodic trajectory flown k times back to back."""

    def __init__(self, base: Trajectory, repeats: int):
        if repeats < 1:
            raise TrajectoryError("repeats must be >= 1", ("repeats",))
        if repeats > 1 and not base.is_periodic():
            raise TrajectoryError(
                "repeats > 1 needs a trajectory that ends where and as it starts "
                "(same position, velocity and acceleration)",
                ("repeats",),
            )
        self.base = base
        self.repeats = int(repeats)
        self.duration_s = base.duration_s * repeats
        self.yaw_const_rad = base.yaw_const_rad

    def _local(self, t_s: np.ndarray) -> np.ndarray:
        period = self.base.duration_s
        idx = np.minimum(np.floor(t_s / period), self.repeats - 1)
        return clamp(t_s - idx * period, 0.0, period)

    def _evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.base._evaluate(self._local(t_s))

    def _yaw(self, t_s: np.ndarray) -> np.ndarray:
        return self.base._yaw(self._local(t_s))

    def breakpoints_s(self) -> np.ndarray:
        base = self.base.breakpoints_s()
        return np.unique(np.concatenate([base + k * self.base.duration_s for k in range(self.repeats)]))

    def goal_changes_s(self) -> np.ndarray:
        base = self.base.goal_changes_s()
        return np.unique(np.concatenate([base + k * self.base.duration_s for k in range(self.repeats)]))


class Hover(Trajectory):
    """Hold a point for a time."""

    def __init__(self, position_enu_m: Sequence[float], duration_s: float, yaw_rad: float = 0.0):
        self.position_enu_m = _vec3(position_enu_m, "position_enu_m")
        self.duration_s = _positive(duration_s, "duration_s")
        self.yaw_const_rad = float(yaw_rad)

    def _evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = t_s.shape[0]
        return np.tile(self.position_enu_m, (n, 1)), np.zeros((n, 3)), np.zeros((n, 3))


def common_period_s(omega_radps: np.ndarray, max_denominator: int = 12) -> float:
    """Smallest T > 0 with omega_i T a multiple of 2 pi for every non-zero omega_i (rational ratios only)."""
    w = np.abs(np.asarray(omega_radps, dtype=float))
    w = w[w > 0.0]
    if w.size == 0:
        raise TrajectoryError("all angular frequencies are zero: give duration_s", ("omega_radps",))
    ref = float(np.min(w))
    ratios = []
    for wi in w:
        if not math.isfinite(wi / ref):
            raise TrajectoryError(f"angular frequencies {w.tolist()} are too far apart to share a period: "
                                  "give duration_s", ("omega_radps",))
        frac = Fraction(float(wi / ref)).limit_denominator(max_denominator)
        if abs(float(frac) - wi / ref) > 1e-6 * (wi / ref):
            raise TrajectoryError(
                f"angular frequencies {w.tolist()} have no common period with small integer ratios: "
                "give duration_s",
                ("omega_radps",),
            )
        ratios.append(frac)
    lcm_den = math.lcm(*(f.denominator for f in ratios))
    nums = [int(f * lcm_den) for f in ratios]
    periods_of_ref = Fraction(lcm_den, math.gcd(*nums))
    return float(2.0 * math.pi / ref * periods_of_ref)


class Lissajous(Trajectory):
    """p_i(t) = centre_i + A_i sin(omega_i t + phase_i); by default one common period long."""

    def __init__(
        self,
        centre_enu_m: Sequence[float],
        amplitude_m: Sequence[float],
        omega_radps: Sequence[float],
        phase_rad: Sequence[float] = (0.0, 0.0, 0.0),
        duration_s: float | None = None,
        yaw_rad: float = 0.0,
    ):
        self.centre_enu_m = _vec3(centre_enu_m, "centre_enu_m")
        self.amplitude_m = _vec3(amplitude_m, "amplitude_m")
        self.omega_radps = _vec3(omega_radps, "omega_radps")
        self.phase_rad = _vec3(phase_rad, "phase_rad")
        active = np.where(self.amplitude_m != 0.0, self.omega_radps, 0.0)
        self.duration_s = (
            common_period_s(active) if duration_s is None else _positive(duration_s, "duration_s")
        )
        self.yaw_const_rad = float(yaw_rad)

    def _evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        arg = t_s[:, None] * self.omega_radps + self.phase_rad
        s, c = np.sin(arg), np.cos(arg)
        pos = self.centre_enu_m + self.amplitude_m * s
        vel = self.amplitude_m * self.omega_radps * c
        acc = -self.amplitude_m * self.omega_radps**2 * s
        return pos, vel, acc


def figure_eight(
    centre_enu_m: Sequence[float],
    size_m: float,
    period_s: float,
    vertical_m: float | None = None,
    yaw_rad: float = 0.0,
) -> Lissajous:
    """Paper 002's x = 4 sin t, y = 4 sin t cos t, z = 4 + 0.8 cos 2t (size 4 m, period 2 pi s), scaled."""
    size = _positive(size_m, "size_m")
    omega = 2.0 * math.pi / _positive(period_s, "period_s")
    h = 0.2 * size if vertical_m is None else float(vertical_m)
    return Lissajous(
        centre_enu_m,
        amplitude_m=(size, 0.5 * size, h),  # 4 sin t cos t = 2 sin 2t
        omega_radps=(omega, 2.0 * omega, 2.0 * omega),
        phase_rad=(0.0, 0.0, 0.5 * math.pi),  # cos 2t = sin(2t + pi/2)
        duration_s=period_s,
        yaw_rad=yaw_rad,
    )


class Helix(Trajectory):
    """Constant-speed helix (screw) about a vertical axis; climb 0 gives a circle."""

    def __init__(
        self,
        centre_enu_m: Sequence[float],
        radius_m: float,
        climb_m: float,
        turns: float,
        speed_mps: float,
        start_angle_rad: float = 0.0,
        clockwise: bool = False,
        yaw_rad: float = 0.0,
    ):
        self.centre_enu_m = _vec3(centre_enu_m, "centre_enu_m")
        self.radius_m = _positive(radius_m, "radius_m")
        self.turns = _positive(turns, "turns")
        self.speed_mps = _positive(speed_mps, "speed_mps")
        if not math.isfinite(climb_m):
            raise TrajectoryError("climb_m must be finite", ("climb_m",))
        self.climb_m = float(climb_m)
        length_m = math.hypot(2.0 * math.pi * self.radius_m * self.turns, self.climb_m)
        self.duration_s = length_m / self.speed_mps
        sign = -1.0 if clockwise else 1.0
        self.omega_radps = sign * 2.0 * math.pi * self.turns / self.duration_s
        self.climb_rate_mps = self.climb_m / self.duration_s
        self.start_angle_rad = float(start_angle_rad)
        self.yaw_const_rad = float(yaw_rad)

    def _evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        th = self.start_angle_rad + self.omega_radps * t_s
        r, w = self.radius_m, self.omega_radps
        c, s = np.cos(th), np.sin(th)
        zeros = np.zeros_like(t_s)
        pos = self.centre_enu_m + np.stack([r * c, r * s, self.climb_rate_mps * t_s], axis=1)
        vel = np.stack([-r * w * s, r * w * c, np.full_like(t_s, self.climb_rate_mps)], axis=1)
        acc = np.stack([-r * w * w * c, -r * w * w * s, zeros], axis=1)
        return pos, vel, acc


def circle(
    centre_enu_m: Sequence[float],
    radius_m: float,
    speed_mps: float | None = None,
    period_s: float | None = None,
    turns: float = 1.0,
    start_angle_rad: float = 0.0,
    clockwise: bool = False,
    yaw_rad: float = 0.0,
) -> Helix:
    """Horizontal circle at constant speed, given either speed or the time of one turn."""
    if (speed_mps is None) == (period_s is None):
        raise TrajectoryError("give exactly one of speed_mps or period_s", ("speed_mps",))
    if speed_mps is None:
        speed_mps = 2.0 * math.pi * _positive(radius_m, "radius_m") / _positive(period_s, "period_s")
    return Helix(centre_enu_m, radius_m, 0.0, turns, speed_mps, start_angle_rad, clockwise, yaw_rad)


class VelocityBlends(Trajectory):
    """Piecewise-constant velocity whose jumps are spread over short blend windows.

    The velocity changes by dv_k across a window of width w_k centred on tau_k, either linearly (constant
    acceleration |dv_k| / w_k: a trapezoidal speed profile) or as a raised cosine (half-sine acceleration of
    peak pi |dv_k| / (2 w_k)). Both blends are symmetric, so the path still passes each nominal vertex at
    its nominal time in the limit of short windows and reaches every rest point exactly.
    """

    def __init__(
        self,
        start_enu_m: np.ndarray,
        centres_s: np.ndarray,
        dv_enu_mps: np.ndarray,
        widths_s: np.ndarray,
        duration_s: float,
        smooth: bool,
        yaw_rad: float = 0.0,
    ):
        self.start_enu_m = np.asarray(start_enu_m, dtype=float)
        self.centres_s = np.asarray(centres_s, dtype=float)
        self.dv_enu_mps = np.asarray(dv_enu_mps, dtype=float).reshape(-1, 3)
        self.widths_s = np.asarray(widths_s, dtype=float)
        self.duration_s = float(duration_s)
        self.smooth = smooth
        self.yaw_const_rad = float(yaw_rad)

    def _evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w = self.widths_s
        u = np.clip((t_s[:, None] - self.centres_s) / w + 0.5, 0.0, None)  # 0 before a window, 1 at its end
        inside = u < 1.0
        uc = np.minimum(u, 1.0)
        if self.smooth:
            step = 0.5 * (1.0 - np.cos(np.pi * uc))
            integ = np.where(inside, 0.5 * u - np.sin(np.pi * uc) / (2.0 * np.pi), u - 0.5)
            rate = np.where(inside, 0.5 * np.pi * np.sin(np.pi * uc), 0.0)
        else:
            step = uc
            integ = np.where(inside, 0.5 * u * u, u - 0.5)
            rate = np.where(inside & (u > 0.0), 1.0, 0.0)
        pos = self.start_enu_m + (integ * w) @ self.dv_enu_mps
        vel = step @ self.dv_enu_mps
        acc = (rate / w) @ self.dv_enu_mps
        return pos, vel, acc

    def breakpoints_s(self) -> np.ndarray:
        edges = np.concatenate([self.centres_s - 0.5 * self.widths_s, self.centres_s + 0.5 * self.widths_s])
        return np.unique(np.concatenate([[0.0, self.duration_s], edges]))


def _blend_width_s(dv_mps: float, acc_mps2: float, smooth: bool) -> float:
    return (0.5 * math.pi if smooth else 1.0) * dv_mps / acc_mps2


def _segments(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    delta = np.diff(vertices, axis=0)
    length = np.linalg.norm(delta, axis=1)
    for i, seg_len in enumerate(length):
        if seg_len < 1e-6:
            raise TrajectoryError(f"vertex {i + 1} repeats vertex {i}", ("vertices", i + 1))
    return delta / length[:, None], length


def polygon(
    vertices_enu_m: Sequence[Sequence[float]],
    speed_mps: float | Sequence[float],
    acc_mps2: float,
    stop_s: float = 2.0,
    closed: bool = True,
    profile: str = "trapezoid",
    yaw_rad: float = 0.0,
) -> VelocityBlends:
    """Straight segments flown rest to rest, stopping ``stop_s`` at every vertex (including the last).

    Speed changes with acceleration ``acc_mps2``: the paper's polygons reach 6.1 and 10.1 m/s², i.e. near-
    instant speed changes (ramps of 80-110 ms), which a large ``acc_mps2`` reproduces honestly.
    """
    pts = _points(vertices_enu_m, "vertices")
    if closed:
        if np.allclose(pts[0], pts[-1]):
            raise TrajectoryError("closed polygon: do not repeat the first vertex at the end", ("vertices",))
        pts = np.vstack([pts, pts[:1]])
    direction, length = _segments(pts)
    n_seg = length.shape[0]
    given = np.atleast_1d(np.asarray(speed_mps, dtype=float))
    per_segment = given.size > 1  # one value means every segment
    speeds = given if per_segment else np.full(n_seg, float(given[0]) if given.size else np.nan)
    if speeds.shape != (n_seg,):
        raise TrajectoryError(
            f"speed_mps has {speeds.size} entries but the polygon has {n_seg} segments", ("speed_mps",)
        )
    for i, v in enumerate(speeds):
        if not (math.isfinite(v) and v > 0.0):
            raise TrajectoryError(
                f"speed must be > 0, got {v}", ("speed_mps", i) if per_segment else ("speed_mps",)
            )
    acc = _positive(acc_mps2, "acc_mps2")
    if not (math.isfinite(stop_s) and stop_s >= 0.0):
        raise TrajectoryError("stop_s must be >= 0", ("stop_s",))
    smooth = _profile_is_smooth(profile)
    centres, dvs, widths = [], [], []
    t = 0.0
    for i in range(n_seg):
        v = float(speeds[i])
        w = _blend_width_s(v, acc, smooth)
        cruise = length[i] / v
        if cruise < w:
            need = v * w
            raise TrajectoryError(
                f"segment {i} is {length[i]:.3f} m long, too short to reach {v} m/s and stop again at "
                f"{acc} m/s² (needs >= {need:.3f} m): lower speed_mps or raise acc_mps2",
                ("speed_mps", i) if per_segment else ("speed_mps",),
            )
        centres += [t + 0.5 * w, t + 0.5 * w + cruise]
        dvs += [v * direction[i], -v * direction[i]]
        widths += [w, w]
        t += w + cruise + stop_s
    return VelocityBlends(pts[0], np.array(centres), np.array(dvs), np.array(widths), t, smooth, yaw_rad)


def _profile_is_smooth(profile: str) -> bool:
    if profile not in ("trapezoid", "smooth"):
        raise TrajectoryError(f"profile must be 'trapezoid' or 'smooth', got {profile!r}", ("profile",))
    return profile == "smooth"


def zigzag(
    vertices_enu_m: Sequence[Sequence[float]],
    speed_mps: float,
    corner_acc_mps2: float,
    profile: str = "trapezoid",
    yaw_rad: float = 0.0,
) -> VelocityBlends:
    """Constant speed along a polyline without stopping; each corner turns within |dv| / corner_acc seconds.

    The path cuts each corner by |dv| w / 8 (linear blend), a few millimetres at the paper's 10 m/s².
    Starting and stopping use the same acceleration.
    """
    pts = _points(vertices_enu_m, "vertices")
    v = _positive(speed_mps, "speed_mps")
    acc = _positive(corner_acc_mps2, "corner_acc_mps2")
    smooth = _profile_is_smooth(profile)
    direction, length = _segments(pts)
    legs = np.vstack([np.zeros(3), v * direction, np.zeros(3)])  # velocity before/after each vertex
    dvs = np.diff(legs, axis=0)  # one per vertex
    widths = np.array([_blend_width_s(float(np.linalg.norm(d)), acc, smooth) for d in dvs])
    centres = np.empty(len(pts))
    centres[0] = 0.5 * widths[0]
    centres[1:] = centres[0] + np.cumsum(length / v)
    keep = widths > 1e-12  # collinear vertices need no blend
    for k in range(1, len(pts)):
        if centres[k] - centres[k - 1] < 0.5 * (widths[k] + widths[k - 1]) - 1e-12:
            raise TrajectoryError(
                f"segment {k - 1} ({length[k - 1]:.3f} m) is too short for its corners at {v} m/s and "
                f"{acc} m/s²: lower speed_mps or raise corner_acc_mps2",
                ("vertices", k),
            )
    duration = centres[-1] + 0.5 * widths[-1]
    return VelocityBlends(pts[0], centres[keep], dvs[keep], widths[keep], duration, smooth, yaw_rad)


class PolynomialTrajectory(Trajectory):
    """A minimum-snap piecewise polynomial (rest at both ends).

    Its knots are not breakpoints: velocity, acceleration and jerk are continuous there by constraint (up to
    the 6th derivative at the optimum), so sampling need not straddle them; with thousands of waypoints that
    would triple every dense sampling (the recipe samples both sides of each breakpoint).
    """

    def __init__(self, path: PiecewisePolynomial, yaw_rad: float = 0.0):
        self.path = path
        self.duration_s = path.duration_s
        self.yaw_const_rad = float(yaw_rad)

    def _evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.path.evaluate(t_s, 0), self.path.evaluate(t_s, 1), self.path.evaluate(t_s, 2)


def waypoints(
    waypoints_enu_m: Sequence[Sequence[float]],
    durations_s: Sequence[float] | None = None,
    max_speed_mps: float = 1.0,
    max_acc_mps2: float = 1.0,
    yaw_rad: float = 0.0,
) -> PolynomialTrajectory:
    """Minimum-snap through waypoints, timed by given segment durations or by speed/acceleration limits."""
    pts = _points(waypoints_enu_m, "waypoints_enu_m")
    _segments_or_error(pts, "waypoints_enu_m")
    if durations_s is not None:
        dur = np.asarray(durations_s, dtype=float)
        if dur.shape != (len(pts) - 1,):
            raise TrajectoryError(
                f"durations_s needs {len(pts) - 1} entries (one per segment), got {dur.size}",
                ("durations_s",),
            )
        for i, d in enumerate(dur):
            if not (math.isfinite(d) and d > 0.0):
                raise TrajectoryError(f"segment durations must be > 0, got {d}", ("durations_s", i))
        try:
            return PolynomialTrajectory(solve_min_snap(pts, dur), yaw_rad)
        except ValueError as exc:
            raise TrajectoryError(str(exc), ("durations_s",)) from exc
    speed, acc = _positive(max_speed_mps, "max_speed_mps"), _positive(max_acc_mps2, "max_acc_mps2")
    try:
        path = min_snap_within_limits(pts, speed, acc)
    except ValueError as exc:  # numerically singular (segments of wildly different lengths): not a traceback
        raise TrajectoryError(str(exc), ("waypoints_enu_m",)) from exc
    return PolynomialTrajectory(path, yaw_rad)


def _segments_or_error(pts: np.ndarray, name: str) -> None:
    dist = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    for i, d in enumerate(dist):
        if d < 1e-6:
            raise TrajectoryError(f"point {i + 1} repeats point {i}", (name, i + 1))


@dataclass(frozen=True)
class Gate:
    """A vertical gate: centre (ENU, m) and the heading of its normal (rad, ENU, 0 = east, CCW)."""

    centre_enu_m: np.ndarray
    yaw_rad: float

    @property
    def normal_enu(self) -> np.ndarray:
        return np.array([math.cos(self.yaw_rad), math.sin(self.yaw_rad), 0.0])


def gates(
    start_enu_m: Sequence[float],
    gate_list: Sequence[Gate],
    end_enu_m: Sequence[float] | None = None,
    max_speed_mps: float = 1.0,
    max_acc_mps2: float = 1.0,
    yaw_rad: float = 0.0,
) -> PolynomialTrajectory:
    """Minimum-snap path from start through each gate centre in order (crossing along the gate's normal).

    In the spirit of paper 003 (polynomial planner feeding the MPC). Ends at ``end_enu_m`` or back at start.
    """
    start = _vec3(start_enu_m, "start_enu_m")
    end = start if end_enu_m is None else _vec3(end_enu_m, "end_enu_m")
    if not gate_list:
        raise TrajectoryError("need at least one gate", ("gates",))
    pts = np.vstack([start, *[g.centre_enu_m for g in gate_list], end])
    dist = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    for i, d in enumerate(dist):
        if d < 1e-6:
            loc: tuple[str | int, ...] = ("gates", i) if i < len(gate_list) else ("end_enu_m",)
            raise TrajectoryError("two consecutive points of the gate path coincide", loc)
    directions = {k + 1: g.normal_enu for k, g in enumerate(gate_list)}
    try:
        path = min_snap_within_limits(
            pts,
            _positive(max_speed_mps, "max_speed_mps"),
            _positive(max_acc_mps2, "max_acc_mps2"),
            directions,
        )
    except ValueError as exc:
        raise TrajectoryError(str(exc), ("gates",)) from exc
    for k, g in enumerate(gate_list):
        vel = path.evaluate(np.array([path.knots_s[k + 1]]), 1)[0]
        if float(vel @ g.normal_enu) <= 1e-6:
            raise TrajectoryError(
                f"gate {k} would be crossed backwards (or not at all): turn it by pi or reorder the gates",
                ("gates", k, "yaw_rad"),
            )
    return PolynomialTrajectory(path, yaw_rad)


class Step(Trajectory):
    """Reference jumps from A to B at ``step_at_s`` (and back at ``back_at_s``): a step-response test.

    ``preview=False`` (the paper's way-point step, Fig. 9 / Table VI) makes every jump a goal change: the
    controller learns of it only when it happens (``goal_changes_s``). ``preview=True`` shows the jump over
    the horizon ahead of time, like any other reference.
    """

    def __init__(
        self,
        from_enu_m: Sequence[float],
        to_enu_m: Sequence[float],
        step_at_s: float,
        duration_s: float,
        back_at_s: float | None = None,
        yaw_rad: float = 0.0,
        preview: bool = False,
    ):
        self.preview = bool(preview)
        self.from_enu_m = _vec3(from_enu_m, "from_enu_m")
        self.to_enu_m = _vec3(to_enu_m, "to_enu_m")
        if not (math.isfinite(step_at_s) and step_at_s >= 0.0):
            raise TrajectoryError("step_at_s must be >= 0", ("step_at_s",))
        self.step_at_s = float(step_at_s)
        self.duration_s = _positive(duration_s, "duration_s")
        last = self.step_at_s
        if back_at_s is not None:
            if not (math.isfinite(back_at_s) and back_at_s > self.step_at_s):
                raise TrajectoryError("back_at_s must come after step_at_s", ("back_at_s",))
            last = float(back_at_s)
        if self.duration_s <= last:
            raise TrajectoryError(
                f"duration_s ({self.duration_s} s) must extend past the last jump at {last} s",
                ("duration_s",),
            )
        self.back_at_s = None if back_at_s is None else float(back_at_s)
        self.yaw_const_rad = float(yaw_rad)

    def _evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        at_b = t_s >= self.step_at_s
        if self.back_at_s is not None:
            at_b &= t_s < self.back_at_s
        pos = np.where(at_b[:, None], self.to_enu_m, self.from_enu_m)
        n = t_s.shape[0]
        return pos, np.zeros((n, 3)), np.zeros((n, 3))

    def breakpoints_s(self) -> np.ndarray:
        pts = [0.0, self.step_at_s, self.duration_s]
        if self.back_at_s is not None:
            pts.append(self.back_at_s)
        return np.unique(pts)

    def goal_changes_s(self) -> np.ndarray:
        if self.preview:
            return np.empty(0)
        jumps = [self.step_at_s] if self.back_at_s is None else [self.step_at_s, self.back_at_s]
        return np.array([t for t in jumps if t > 0.0])  # a jump at 0 is the start point itself


# Builders from validated config objects (companion.mission.schema); one per `type`.
def config_heading(cfg: Any) -> float:
    """The config's constant yaw; 0 when the mission leaves it out (``None``: hold the vehicle's heading, which
    ``mission_reference`` applies through ``Placed`` once the heading is known)."""
    yaw = getattr(cfg, "yaw_rad", None)
    return 0.0 if yaw is None else float(yaw)


def _gate_list(cfg: Any) -> list[Gate]:
    return [Gate(_vec3(g.centre_enu_m, "centre_enu_m"), float(g.yaw_rad)) for g in cfg.gates]


_BUILDERS: dict[str, Callable[[Any], Trajectory]] = {
    "hover": lambda c: Hover(c.position_enu_m, c.duration_s, config_heading(c)),
    "lissajous": lambda c: Lissajous(
        c.centre_enu_m, c.amplitude_m, c.omega_radps, c.phase_rad, c.duration_s, config_heading(c)
    ),
    "figure_eight": lambda c: figure_eight(c.centre_enu_m, c.size_m, c.period_s, c.vertical_m, config_heading(c)),
    "circle": lambda c: circle(
        c.centre_enu_m,
        c.radius_m,
        c.speed_mps,
        c.period_s,
        c.turns,
        c.start_angle_rad,
        c.clockwise,
        config_heading(c),
    ),
    "helix": lambda c: Helix(
        c.centre_enu_m, c.radius_m, c.climb_m, c.turns, c.speed_mps, c.start_angle_rad, c.clockwise, config_heading(c)
    ),
    "polygon": lambda c: polygon(
        c.vertices, c.speed_mps, c.acc_mps2, c.stop_s, c.closed, c.profile, config_heading(c)
    ),
    "zigzag": lambda c: zigzag(c.vertices, c.speed_mps, c.corner_acc_mps2, c.profile, config_heading(c)),
    "waypoints": lambda c: waypoints(
        c.waypoints_enu_m, c.durations_s, c.max_speed_mps, c.max_acc_mps2, config_heading(c)
    ),
    "gates": lambda c: gates(
        c.start_enu_m, _gate_list(c), c.end_enu_m, c.max_speed_mps, c.max_acc_mps2, config_heading(c)
    ),
    "step": lambda c: Step(
        c.from_enu_m, c.to_enu_m, c.step_at_s, c.duration_s, c.back_at_s, config_heading(c), c.preview
    ),
}
_BUILDERS["screw"] = _BUILDERS["helix"]


def register_builder(kind: str, builder: Callable[[Any], Trajectory]) -> None:
    """A trajectory type defined in a module of its own (built on this one) joins ``from_config``."""
    _BUILDERS[kind] = builder



class Concatenation(Trajectory):
    """Trajectories flown one after the other (each piece's time starts at 0)."""

    def __init__(self, pieces: Sequence[Trajectory]):
        if not pieces:
            raise TrajectoryError("nothing to concatenate")
        self.pieces = list(pieces)
        self.starts_s = np.concatenate([[0.0], np.cumsum([p.duration_s for p in self.pieces])])
        self.duration_s = float(self.starts_s[-1])
        self.yaw_const_rad = self.pieces[0].yaw_const_rad

    def piece_index(self, t_s: np.ndarray) -> np.ndarray:
        """Index of the piece flown at each time (a boundary belongs to the later piece)."""
        idx = np.searchsorted(self.starts_s, np.asarray(t_s, dtype=float), side="right") - 1
        return clamp(idx, 0, len(self.pieces) - 1)

    def _pieces_at(self, t_s: np.ndarray) -> Iterator[tuple[Trajectory, np.ndarray | slice, np.ndarray]]:
        """(piece, where in ``t_s``, the piece's own times there): one piece, the common case of a horizon, without
        the boolean selections."""
        idx = self.piece_index(t_s)
        first, last = int(idx.min()), int(idx.max())
        for k in (first,) if first == last else np.unique(idx):
            sel = slice(None) if first == last else idx == k
            yield self.pieces[k], sel, clamp(t_s[sel] - self.starts_s[k], 0.0, self.pieces[k].duration_s)

    def _evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = t_s.shape[0]
        pos, vel, acc = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        for piece, sel, t_piece in self._pieces_at(t_s):
            pos[sel], vel[sel], acc[sel] = piece._evaluate(t_piece)
        return pos, vel, acc

    def _yaw(self, t_s: np.ndarray) -> np.ndarray:
        out = np.zeros(t_s.shape)
        for piece, sel, t_piece in self._pieces_at(t_s):
            out[sel] = piece._yaw(t_piece)
        return out

    def breakpoints_s(self) -> np.ndarray:
        parts = [p.breakpoints_s() + s for p, s in zip(self.pieces, self.starts_s[:-1], strict=True)]
        return np.unique(np.concatenate(parts))

    def goal_changes_s(self) -> np.ndarray:
        parts = [p.goal_changes_s() + s for p, s in zip(self.pieces, self.starts_s[:-1], strict=True)]
        return np.unique(np.concatenate(parts))


class Placed(Trajectory):
    """A trajectory moved by ``offset_enu_m`` (the take-off point) and, when ``yaw_rad`` is given, flown at that
    constant heading instead of its own.

    Only positions shift; velocity and acceleration are unchanged and the axes stay ENU: the geometry is not
    rotated with the heading, so a mission's x is east wherever the vehicle faces (docs/missions.md).
    """

    def __init__(self, base: Trajectory, offset_enu_m: Sequence[float] | np.ndarray, yaw_rad: float | None = None):
        self.base = base
        self.offset_enu_m = _vec3(offset_enu_m, "offset_enu_m")
        if yaw_rad is not None and not math.isfinite(yaw_rad):
            raise TrajectoryError("yaw_rad must be finite", ("yaw_rad",))
        self.heading_rad = None if yaw_rad is None else float(yaw_rad)
        self.duration_s = base.duration_s
        self.yaw_const_rad = base.yaw_const_rad if self.heading_rad is None else self.heading_rad

    def _evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pos, vel, acc = self.base._evaluate(t_s)
        return pos + self.offset_enu_m, vel, acc

    def _yaw(self, t_s: np.ndarray) -> np.ndarray:
        return self.base._yaw(t_s) if self.heading_rad is None else np.full(t_s.shape, self.heading_rad)

    def breakpoints_s(self) -> np.ndarray:
        return self.base.breakpoints_s()

    def goal_changes_s(self) -> np.ndarray:
        return self.base.goal_changes_s()

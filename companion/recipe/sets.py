"""Compact sets with an exact signed distance, nearest boundary point and farthest distance.

The feasibility metrics (eq. 15-17) need, for a point p, the distance to the boundary of a set Y, the
boundary point q* that attains it and whether p lies in Y. Every set here answers in closed form, vectorised
over points (n, 3). The two sets the recipe uses are solids of revolution about a vertical axis (the LMPC's
cylinder, the NMPC's thrust-tilt shell), so their projection reduces to a 2-D problem in the meridian
half-plane through the point, where the boundary is made of segments and circular arcs.

Convention: ``signed_distance`` is positive inside, negative outside, zero on the boundary (eq. 16's
I_Y(p) times the distance).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

_EX = np.array([1.0, 0.0, 0.0])


def _points(points: np.ndarray, dim: int = 3) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim == 1:
        pts = pts.reshape(1, -1)
    if pts.ndim != 2 or pts.shape[1] != dim:
        raise ValueError(f"points: expected shape (n, {dim}), got {np.shape(points)}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points: contain non-finite values")
    return pts


class ConvexOrRevolvedSet(ABC):
    """A compact set Y in R^3 (accelerations, m/s²) with an exact projection onto its boundary."""

    @abstractmethod
    def signed_distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(sd (n,), nearest boundary point (n, 3)): sd > 0 inside, < 0 outside."""

    @abstractmethod
    def farthest_distance(self, points: np.ndarray) -> np.ndarray:
        """max over y in Y of ||p - y|| for each point (n,)."""

    def contains(self, points: np.ndarray) -> np.ndarray:
        return self.signed_distance(points)[0] >= 0.0

    @abstractmethod
    def describe(self) -> dict[str, float | list[float] | str]:
        """Parameters for reports (JSON-ready)."""


@dataclass(frozen=True)
class Box(ConvexOrRevolvedSet):
    """Axis-aligned box [lo, hi]."""

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lo, dtype=float), np.asarray(self.hi, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise ValueError("Box: lo and hi must be 3 finite numbers")
        if np.any(hi <= lo):
            raise ValueError(f"Box: hi {hi} must exceed lo {lo} on every axis")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    def signed_distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = _points(points)
        clipped = np.clip(p, self.lo, self.hi)
        outside = np.linalg.norm(p - clipped, axis=1)
        # inside: the nearest face is the smallest of the six slack values
        slack = np.concatenate([p - self.lo, self.hi - p], axis=1)  # (n, 6)
        face = np.argmin(slack, axis=1)
        inside = slack[np.arange(p.shape[0]), face]
        nearest_in = p.copy()
        axis = face % 3
        nearest_in[np.arange(p.shape[0]), axis] = np.where(face < 3, self.lo[axis], self.hi[axis])
        is_in = outside == 0.0
        sd = np.where(is_in, inside, -outside)
        nearest = np.where(is_in[:, None], nearest_in, clipped)
        return sd, nearest

    def farthest_distance(self, points: np.ndarray) -> np.ndarray:
        p = _points(points)
        far = np.maximum(np.abs(p - self.lo), np.abs(p - self.hi))
        return np.linalg.norm(far, axis=1)

    def describe(self) -> dict[str, float | list[float] | str]:
        return {"kind": "box", "lo": self.lo.tolist(), "hi": self.hi.tolist()}


@dataclass(frozen=True)
class Ball(ConvexOrRevolvedSet):
    """Closed ball of ``radius`` around ``centre``."""

    centre: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        c = np.asarray(self.centre, dtype=float)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError("Ball: centre must be 3 finite numbers")
        if not (np.isfinite(self.radius) and self.radius > 0.0):
            raise ValueError(f"Ball: radius must be > 0, got {self.radius}")
        object.__setattr__(self, "centre", c)

    def signed_distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = _points(points)
        rel = p - self.centre
        dist = np.linalg.norm(rel, axis=1)
        unit = np.where(dist[:, None] > 0.0, rel / np.where(dist > 0.0, dist, 1.0)[:, None], _EX)
        return self.radius - dist, self.centre + self.radius * unit

    def farthest_distance(self, points: np.ndarray) -> np.ndarray:
        return np.linalg.norm(_points(points) - self.centre, axis=1) + self.radius

    def describe(self) -> dict[str, float | list[float] | str]:
        return {"kind": "ball", "centre": self.centre.tolist(), "radius": float(self.radius)}


def _meridian(p: np.ndarray, axis_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points -> (r >= 0 distance from the vertical axis, z, horizontal unit direction away from the axis)."""
    h = p[:, :2] - axis_xy
    r = np.linalg.norm(h, axis=1)
    unit = np.where(r[:, None] > 0.0, h / np.where(r > 0.0, r, 1.0)[:, None], _EX[:2])
    return r, p[:, 2], unit


def _from_meridian(r: np.ndarray, z: np.ndarray, unit: np.ndarray, axis_xy: np.ndarray) -> np.ndarray:
    return np.column_stack([axis_xy + r[:, None] * unit, z])


@dataclass(frozen=True)
class VerticalCylinder(ConvexOrRevolvedSet):
    """{ ||y_xy - axis_xy|| <= radius, z_lo <= y_z <= z_hi }: the LMPC's set (tilt disc x thrust range)."""

    radius: float
    z_lo: float
    z_hi: float
    axis_xy: np.ndarray | tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.radius) and self.radius > 0.0):
            raise ValueError(f"VerticalCylinder: radius must be > 0, got {self.radius}")
        if not (np.isfinite(self.z_lo) and np.isfinite(self.z_hi) and self.z_hi > self.z_lo):
            raise ValueError(f"VerticalCylinder: need z_lo < z_hi, got [{self.z_lo}, {self.z_hi}]")
        object.__setattr__(self, "axis_xy", np.asarray(self.axis_xy, dtype=float).reshape(2))

    def signed_distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = _points(points)
        r, z, unit = _meridian(p, self.axis_xy)
        # outside: clamp to the rectangle [0, R] x [z_lo, z_hi] of the meridian half-plane
        rc, zc = np.minimum(r, self.radius), np.clip(z, self.z_lo, self.z_hi)
        outside = np.hypot(r - rc, z - zc)
        slack = np.column_stack([self.radius - r, self.z_hi - z, z - self.z_lo])
        which = np.argmin(slack, axis=1)
        inside = slack[np.arange(p.shape[0]), which]
        r_in = np.where(which == 0, self.radius, r)
        z_in = np.select([which == 1, which == 2], [self.z_hi, self.z_lo], z)
        is_in = outside == 0.0
        sd = np.where(is_in, inside, -outside)
        r_n, z_n = np.where(is_in, r_in, rc), np.where(is_in, z_in, zc)
        return sd, _from_meridian(r_n, z_n, unit, self.axis_xy)

    def farthest_distance(self, points: np.ndarray) -> np.ndarray:
        p = _points(points)
        r, z, _ = _meridian(p, self.axis_xy)
        dz = np.maximum(np.abs(z - self.z_lo), np.abs(z - self.z_hi))
        return np.hypot(r + self.radius, dz)

    def meridian(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance from the axis, z) of points: the coordinates of ``meridian_outline``."""
        r, z, _ = _meridian(_points(points), self.axis_xy)
        return r, z

    def meridian_outline(self, n: int = 64) -> np.ndarray:
        """Closed outline (m, 2) of the set's section in a meridian half-plane (r >= 0, z)."""
        return np.array([[0.0, self.z_lo], [self.radius, self.z_lo], [self.radius, self.z_hi], [0.0, self.z_hi]])

    def horizontal_section(self, z: float) -> tuple[float, float]:
        """(r_in, r_out): the section at height z is the annulus r_in <= r <= r_out (empty: r_out < 0)."""
        return (0.0, self.radius) if self.z_lo <= z <= self.z_hi else (0.0, -1.0)

    def describe(self) -> dict[str, float | list[float] | str]:
        return {"kind": "vertical_cylinder", "radius": float(self.radius), "z_lo": float(self.z_lo),
                "z_hi": float(self.z_hi), "axis_xy": self.axis_xy.tolist()}


@dataclass(frozen=True)
class TiltedThrustShell(ConvexOrRevolvedSet):
    """{ apex + rho [sin(b) cos(c), sin(b) sin(c), cos(b)] : rho_min <= rho <= rho_max, b <= max_tilt }.

    The accelerations R(roll, pitch) [0, 0, T] / m - g e_z for T in [T_min, T_max] and tilt <= max_tilt, with
    the apex at -g e_z, rho = T / m. In the meridian half-plane (r, z) measured from the apex the boundary is
    the outer arc rho_max, the inner arc rho_min (or the apex itself when rho_min = 0) and the ray at the tilt
    limit between them; the projection on each is closed form and the nearest of the three is kept. A point
    and its nearest boundary point share a meridian half-plane (for a boundary point in the mirrored half,
    its mirror image is at least as close).
    """

    apex: np.ndarray
    rho_min: float
    rho_max: float
    max_tilt_rad: float

    def __post_init__(self) -> None:
        a = np.asarray(self.apex, dtype=float)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise ValueError("TiltedThrustShell: apex must be 3 finite numbers")
        if not (np.isfinite(self.rho_min) and np.isfinite(self.rho_max) and 0.0 <= self.rho_min < self.rho_max):
            raise ValueError(f"TiltedThrustShell: need 0 <= rho_min < rho_max, got {self.rho_min}, {self.rho_max}")
        if not (np.isfinite(self.max_tilt_rad) and 0.0 < self.max_tilt_rad < 0.5 * np.pi):
            raise ValueError(f"TiltedThrustShell: max_tilt_rad must be in (0, pi/2), got {self.max_tilt_rad}")
        object.__setattr__(self, "apex", a)

    def _polar(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        r, z, unit = _meridian(p, self.apex[:2])
        z = z - self.apex[2]
        return r, z, np.hypot(r, z), unit

    def signed_distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = _points(points)
        r, z, rho, unit = self._polar(p)
        beta = np.arctan2(r, z)  # angle from +z, in [0, pi]
        alpha = self.max_tilt_rad
        beta_c = np.minimum(beta, alpha)
        cands_r, cands_z = [], []
        for rho_arc in (self.rho_max, self.rho_min):  # arcs, angular range [0, alpha]
            cands_r.append(rho_arc * np.sin(beta_c))
            cands_z.append(rho_arc * np.cos(beta_c))
        s, c = np.sin(alpha), np.cos(alpha)  # the tilt-limit ray from rho_min to rho_max
        t = np.clip(r * s + z * c, self.rho_min, self.rho_max)
        cands_r.append(t * s)
        cands_z.append(t * c)
        cr, cz = np.column_stack(cands_r), np.column_stack(cands_z)
        dist = np.hypot(cr - r[:, None], cz - z[:, None])
        k = np.argmin(dist, axis=1)
        idx = np.arange(p.shape[0])
        d = dist[idx, k]
        inside = (rho >= self.rho_min) & (rho <= self.rho_max) & (beta <= alpha)
        q = _from_meridian(cr[idx, k], cz[idx, k] + self.apex[2], unit, self.apex[:2])
        return np.where(inside, d, -d), q

    def farthest_distance(self, points: np.ndarray) -> np.ndarray:
        """Farthest point: on an arc (its antipode to p if within the arc, else an end) or a corner."""
        p = _points(points)
        r, z, _, _ = self._polar(p)
        beta = np.arctan2(r, z)
        alpha = self.max_tilt_rad
        best = np.zeros(p.shape[0])
        for rho_arc in (self.rho_min, self.rho_max):
            for ang in (-alpha, alpha):  # arc ends in the full meridian plane (signed r)
                best = np.maximum(best, np.hypot(r - rho_arc * np.sin(ang), z - rho_arc * np.cos(ang)))
            antipode = beta - np.pi  # direction opposite to p, in [-pi, 0]
            on_arc = antipode >= -alpha
            far = np.hypot(r - rho_arc * np.sin(antipode), z - rho_arc * np.cos(antipode))
            best = np.where(on_arc, np.maximum(best, far), best)
        return best

    def meridian(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance from the axis, z) of points: the coordinates of ``meridian_outline``."""
        r, z, _ = _meridian(_points(points), self.apex[:2])
        return r, z

    def meridian_outline(self, n: int = 64) -> np.ndarray:
        """Closed outline (m, 2) of the set's section in a meridian half-plane (r >= 0, z)."""
        b = np.linspace(0.0, self.max_tilt_rad, n)
        outer = np.column_stack([self.rho_max * np.sin(b), self.rho_max * np.cos(b)])
        inner = np.column_stack([self.rho_min * np.sin(b), self.rho_min * np.cos(b)])[::-1]
        return np.vstack([outer, inner]) + np.array([0.0, self.apex[2]])

    def horizontal_section(self, z: float) -> tuple[float, float]:
        """(r_in, r_out): the section at height z is the annulus r_in <= r <= r_out (empty: r_out < 0)."""
        h = z - self.apex[2]
        if h <= 0.0 or h > self.rho_max:
            return 0.0, -1.0
        r_out = min(h * np.tan(self.max_tilt_rad), float(np.sqrt(self.rho_max**2 - h * h)))
        r_in = float(np.sqrt(self.rho_min**2 - h * h)) if h < self.rho_min else 0.0
        return r_in, float(r_out) if r_out >= r_in else -1.0

    def describe(self) -> dict[str, float | list[float] | str]:
        return {"kind": "tilted_thrust_shell", "apex": self.apex.tolist(), "rho_min": float(self.rho_min),
                "rho_max": float(self.rho_max), "max_tilt_rad": float(self.max_tilt_rad)}

"""Minimum-snap piecewise 7th-order polynomials through waypoints (Mellinger & Kumar; Richter et al.).

Each segment is a degree-7 polynomial in normalised time. We impose what the path must do (waypoint
positions, rest at both ends, continuity up to jerk, optional velocity directions) and let the equality-
constrained QP (solved exactly through its KKT system) choose the rest; the optimum is then smooth up to
the 6th derivative at interior knots, which the tests check as evidence that snap really was minimised.
Evaluation goes through ``scipy.interpolate.PPoly``.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np
import scipy.linalg
from scipy.interpolate import PPoly

ORDER = 7  # polynomial degree
N_COEF = ORDER + 1
SNAP = 4  # minimised derivative
CONT = 3  # derivatives imposed continuous at interior knots (0..CONT); the rest emerges from optimality


def _deriv_row(order: int, tau: float) -> np.ndarray:
    """d^order/dtau^order of [1, tau, tau^2, ...] at tau (normalised-time basis)."""
    row = np.zeros(N_COEF)
    for k in range(order, N_COEF):
        row[k] = factorial(k) / factorial(k - order) * tau ** (k - order)
    return row


def _snap_gram() -> np.ndarray:
    """Integral over tau in [0, 1] of (d^4 p / dtau^4)^2 as a quadratic form in the coefficients."""
    q = np.zeros((N_COEF, N_COEF))
    for i in range(SNAP, N_COEF):
        for j in range(SNAP, N_COEF):
            ci = factorial(i) / factorial(i - SNAP)
            cj = factorial(j) / factorial(j - SNAP)
            q[i, j] = ci * cj / (i + j - 2 * SNAP + 1)
    return q


@dataclass(frozen=True)
class PiecewisePolynomial:
    """A C^3 (or smoother) piecewise polynomial in physical time; values of shape (n, dim)."""

    knots_s: np.ndarray  # (m+1,)
    ppoly: PPoly  # coefficients c[k, i, axis] for (t - knot_i)^(ORDER - k)

    @property
    def duration_s(self) -> float:
        return float(self.knots_s[-1] - self.knots_s[0])

    @property
    def durations_s(self) -> np.ndarray:
        return np.diff(self.knots_s)

    def evaluate(self, t_s: np.ndarray, order: int = 0) -> np.ndarray:
        """Derivative ``order`` at times clipped into the polynomial's span."""
        t = np.clip(np.atleast_1d(np.asarray(t_s, dtype=float)), self.knots_s[0], self.knots_s[-1])
        pp = self.ppoly if order == 0 else self.ppoly.derivative(order)
        return pp(t)

    def knot_jumps(self, order: int) -> np.ndarray:
        """Right minus left limit of derivative ``order`` at each interior knot, exactly from coefficients."""
        pp = self.ppoly if order == 0 else self.ppoly.derivative(order)
        c = pp.c  # (deg+1, m, dim)
        deg = c.shape[0] - 1
        powers = deg - np.arange(deg + 1)
        h = self.durations_s[:-1]
        left = np.einsum("kid,ki->id", c[:, :-1, :], h[None, :] ** powers[:, None])
        right = c[-1, 1:, :]
        return right - left

    def scaled(self, factor: float) -> PiecewisePolynomial:
        """The same path flown ``factor`` times slower (p(t / factor)); the min-snap optimum is invariant."""
        c = self.ppoly.c.copy()
        powers = (c.shape[0] - 1) - np.arange(c.shape[0])
        c *= (1.0 / factor) ** powers[:, None, None]
        knots = self.knots_s[0] + (self.knots_s - self.knots_s[0]) * factor
        return PiecewisePolynomial(knots, PPoly(c, knots, extrapolate=False))

    def max_speed(self, samples_per_segment: int = 400) -> float:
        return float(np.max(np.linalg.norm(self.evaluate(self._dense(samples_per_segment), 1), axis=1)))

    def max_acc(self, samples_per_segment: int = 400) -> float:
        return float(np.max(np.linalg.norm(self.evaluate(self._dense(samples_per_segment), 2), axis=1)))

    def _dense(self, samples_per_segment: int) -> np.ndarray:
        segs = [
            np.linspace(a, b, samples_per_segment)
            for a, b in zip(self.knots_s[:-1], self.knots_s[1:], strict=True)
        ]
        return np.concatenate(segs)


def solve_min_snap(
    waypoints_m: np.ndarray,
    durations_s: np.ndarray,
    vel_directions: dict[int, np.ndarray] | None = None,
) -> PiecewisePolynomial:
    """Minimum-snap path through ``waypoints_m`` (n, dim), at rest (v = a = jerk = 0) at both ends.

    ``vel_directions`` maps an interior waypoint index to a direction the velocity must be parallel to
    there (gates); this couples the axes, so all axes are solved in one KKT system.
    """
    wp = np.asarray(waypoints_m, dtype=float)
    dur = np.asarray(durations_s, dtype=float)
    if wp.ndim != 2 or wp.shape[0] < 2:
        raise ValueError("need at least 2 waypoints")
    m, dim = wp.shape[0] - 1, wp.shape[1]
    if dur.shape != (m,) or np.any(~np.isfinite(dur)) or np.any(dur <= 0.0):
        raise ValueError(f"need {m} positive finite segment durations")
    nv = N_COEF * m  # variables per axis

    def col(axis: int, seg: int) -> slice:
        start = axis * nv + seg * N_COEF
        return slice(start, start + N_COEF)

    # Cost: sum_i T_i^(1-2*SNAP) * c_i' G c_i per axis, normalised so the largest weight is 1.
    gram = _snap_gram()
    w = dur ** (1.0 - 2.0 * SNAP)
    w = w / np.max(w)
    cost = np.zeros((dim * nv, dim * nv))
    for a in range(dim):
        for i in range(m):
            cost[col(a, i), col(a, i)] = w[i] * gram

    rows: list[np.ndarray] = []
    rhs: list[float] = []

    def add(entries: list[tuple[int, int, np.ndarray]], value: float) -> None:
        row = np.zeros(dim * nv)
        for axis, seg, vec in entries:
            row[col(axis, seg)] += vec
        rows.append(row)
        rhs.append(value)

    for a in range(dim):
        for i in range(m):  # positions at both ends of every segment
            add([(a, i, _deriv_row(0, 0.0))], wp[i, a])
            add([(a, i, _deriv_row(0, 1.0))], wp[i + 1, a])
        for r in range(1, CONT + 1):  # rest at both ends
            add([(a, 0, _deriv_row(r, 0.0))], 0.0)
            add([(a, m - 1, _deriv_row(r, 1.0))], 0.0)
        for i in range(m - 1):  # continuity of derivatives 1..CONT in physical time, scaled to O(1)
            for r in range(1, CONT + 1):
                t_ref = min(dur[i], dur[i + 1])
                left = _deriv_row(r, 1.0) * (t_ref / dur[i]) ** r
                right = _deriv_row(r, 0.0) * (t_ref / dur[i + 1]) ** r
                add([(a, i, left), (a, i + 1, -right)], 0.0)
    for k, direction in (vel_directions or {}).items():
        if not 0 < k < m:
            raise ValueError(f"velocity direction given for waypoint {k}, which is not interior")
        n = np.asarray(direction, dtype=float)
        n = n / np.linalg.norm(n)
        # Orthonormal complement of n: the velocity has no component along these.
        basis = scipy.linalg.null_space(n[None, :])
        for e in basis.T:
            add([(a, k - 1, e[a] * _deriv_row(1, 1.0)) for a in range(dim)], 0.0)

    a_eq = np.array(rows)
    b_eq = np.array(rhs)
    n_eq = a_eq.shape[0]
    kkt = np.block([[2.0 * cost, a_eq.T], [a_eq, np.zeros((n_eq, n_eq))]])
    sol = scipy.linalg.solve(kkt, np.concatenate([np.zeros(dim * nv), b_eq]), assume_a="sym")
    if not np.all(np.isfinite(sol)) or np.max(np.abs(a_eq @ sol[: dim * nv] - b_eq)) > 1e-6 * (
        1.0 + np.max(np.abs(b_eq))
    ):
        raise ValueError("minimum-snap system is singular (repeated waypoints or contradictory directions?)")
    coef_norm = sol[: dim * nv].reshape(dim, m, N_COEF)  # ascending powers of tau

    # tau = (t - t_i) / T_i  ->  coefficient of (t - t_i)^k is c_k / T_i^k; PPoly wants descending powers.
    powers = np.arange(N_COEF)
    coef_phys = coef_norm / dur[None, :, None] ** powers[None, None, :]
    c = np.transpose(coef_phys[:, :, ::-1], (2, 1, 0))  # (N_COEF, m, dim)
    knots = np.concatenate([[0.0], np.cumsum(dur)])
    return PiecewisePolynomial(knots, PPoly(c, knots, extrapolate=False))


def rest_to_rest_time_s(distance_m: float, max_speed_mps: float, max_acc_mps2: float) -> float:
    """Trapezoidal (bang-coast-bang) travel time: the initial guess of a segment's duration."""
    if distance_m <= max_speed_mps**2 / max_acc_mps2:
        return 2.0 * np.sqrt(distance_m / max_acc_mps2)
    return distance_m / max_speed_mps + max_speed_mps / max_acc_mps2


def min_snap_within_limits(
    waypoints_m: np.ndarray,
    max_speed_mps: float,
    max_acc_mps2: float,
    vel_directions: dict[int, np.ndarray] | None = None,
) -> PiecewisePolynomial:
    """Minimum-snap path timed so that max speed and max acceleration respect the limits, one of them tight.

    Segment time ratios come from rest-to-rest trapezoids; one uniform time scale then makes the limiting
    quantity exact (speed scales as 1/k and acceleration as 1/k^2 when every duration is multiplied by k).
    """
    wp = np.asarray(waypoints_m, dtype=float)
    if max_speed_mps <= 0.0 or max_acc_mps2 <= 0.0:
        raise ValueError("speed and acceleration limits must be > 0")
    dist = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    if np.any(dist <= 1e-9):
        raise ValueError(f"waypoint {int(np.argmax(dist <= 1e-9)) + 1} repeats the previous one")
    guess = np.array([rest_to_rest_time_s(d, max_speed_mps, max_acc_mps2) for d in dist])
    path = solve_min_snap(wp, guess, vel_directions)
    factor = max(path.max_speed() / max_speed_mps, np.sqrt(path.max_acc() / max_acc_mps2))
    return path.scaled(factor)

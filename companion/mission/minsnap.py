"""Minimum-snap piecewise 7th-order polynomials through waypoints (Mellinger & Kumar; Richter et al.).

Each segment is a degree-7 polynomial in normalised time. We impose what the path must do (waypoint
positions, rest at both ends, continuity up to jerk, optional velocity directions) and let the equality-
constrained QP (solved exactly through its KKT system, sparse: thousands of waypoints take a fraction of a
second) choose the rest; the optimum is then smooth up to the 6th derivative at interior knots, which the
tests check as evidence that snap really was minimised. Evaluation goes through ``scipy.interpolate.PPoly``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from math import factorial

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg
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
    # Derivative polynomials by order, made on first use: building one costs O(segments), evaluating O(log)
    _derivatives: dict[int, PPoly] = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def duration_s(self) -> float:
        return float(self.knots_s[-1] - self.knots_s[0])

    @property
    def durations_s(self) -> np.ndarray:
        return np.diff(self.knots_s)

    def evaluate(self, t_s: np.ndarray, order: int = 0) -> np.ndarray:
        """Derivative ``order`` at times clipped into the polynomial's span.

        ``PPoly(t, nu)`` differentiates each evaluated piece on the fly: a controller samples its horizon every
        tick, and ``ppoly.derivative`` would rebuild all the segments' coefficients each time.
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        t = np.minimum(np.maximum(t, self.knots_s[0]), self.knots_s[-1])
        return self.ppoly(t, order)

    def derivative(self, order: int) -> PPoly:
        """The derivative ``order`` as a PPoly of its own (its coefficients), cached."""
        if order == 0:
            return self.ppoly
        if order not in self._derivatives:
            self._derivatives[order] = self.ppoly.derivative(order)
        return self._derivatives[order]

    def knot_jumps(self, order: int) -> np.ndarray:
        """Right minus left limit of derivative ``order`` at each interior knot, exactly from coefficients."""
        c = self.derivative(order).c  # (deg+1, m, dim)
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
        """``samples_per_segment`` evenly spaced times in each segment, both ends included."""
        u = np.linspace(0.0, 1.0, samples_per_segment)
        return (self.knots_s[:-1, None] + self.durations_s[:, None] * u[None, :]).ravel()


def _constraint_rows(dur: np.ndarray) -> scipy.sparse.csr_matrix:
    """One axis's equality constraints, in the order of ``_constraint_rhs``: positions at both ends of every
    segment, rest (derivatives 1..CONT) at both ends, continuity of derivatives 1..CONT at interior knots.

    Built as a sparse matrix directly: each row touches one or two segments, so the KKT system is banded.
    """
    m = dur.shape[0]
    seg = np.arange(m)
    d0 = [_deriv_row(r, 0.0) for r in range(CONT + 1)]
    d1 = [_deriv_row(r, 1.0) for r in range(CONT + 1)]
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    n_rows = 0

    def put(segments: np.ndarray, vecs: np.ndarray) -> None:
        """Rows n_rows.. (one per entry of ``segments``), ``vecs[j]`` on segment ``segments[j]``'s coefficients."""
        r = n_rows + np.arange(segments.size)
        rows.append(np.repeat(r, N_COEF))
        cols.append((segments[:, None] * N_COEF + np.arange(N_COEF)[None, :]).ravel())
        vals.append(np.broadcast_to(vecs, (segments.size, N_COEF)).ravel())

    def advance(k: int) -> None:
        nonlocal n_rows
        n_rows += k

    put(seg, d0[0])  # position at the start of every segment
    advance(m)
    put(seg, d1[0])  # ... and at its end
    advance(m)
    for r in range(1, CONT + 1):  # rest at both ends
        put(np.array([0]), d0[r])
        advance(1)
        put(np.array([m - 1]), d1[r])
        advance(1)
    if m > 1:  # continuity of derivatives 1..CONT in physical time, scaled to O(1)
        t_ref = np.minimum(dur[:-1], dur[1:])
        for r in range(1, CONT + 1):
            left = d1[r][None, :] * ((t_ref / dur[:-1]) ** r)[:, None]
            right = d0[r][None, :] * ((t_ref / dur[1:]) ** r)[:, None]
            put(seg[:-1], left)
            put(seg[1:], -right)
            advance(m - 1)
    return scipy.sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_rows, N_COEF * m)
    )


def _constraint_rhs(wp: np.ndarray) -> np.ndarray:
    """Right-hand sides of ``_constraint_rows``, one column per axis."""
    m, dim = wp.shape[0] - 1, wp.shape[1]
    return np.vstack([wp[:-1], wp[1:], np.zeros((2 * CONT + CONT * (m - 1), dim))])


def solve_min_snap(
    waypoints_m: np.ndarray,
    durations_s: np.ndarray,
    vel_directions: dict[int, np.ndarray] | None = None,
) -> PiecewisePolynomial:
    """Minimum-snap path through ``waypoints_m`` (n, dim), at rest (v = a = jerk = 0) at both ends.

    ``vel_directions`` maps an interior waypoint index to a direction the velocity must be parallel to
    there (gates); this couples the axes, so all axes are solved in one KKT system. Without it the axes
    share one KKT matrix, factored once for all of them. The KKT matrix is sparse and banded (each
    constraint touches at most two neighbouring segments), so a sparse LU costs O(n) time and memory: a
    dense solve was O(n^3) and ran out of memory at a few hundred waypoints.
    """
    wp = np.asarray(waypoints_m, dtype=float)
    dur = np.asarray(durations_s, dtype=float)
    if wp.ndim != 2 or wp.shape[0] < 2:
        raise ValueError("need at least 2 waypoints")
    m, dim = wp.shape[0] - 1, wp.shape[1]
    if dur.shape != (m,) or np.any(~np.isfinite(dur)) or np.any(dur <= 0.0):
        raise ValueError(f"need {m} positive finite segment durations")
    nv = N_COEF * m  # variables per axis

    # Cost: sum_i T_i^(1-2*SNAP) * c_i' G c_i per axis, normalised so the largest weight is 1.
    w = dur ** (1.0 - 2.0 * SNAP)
    w = w / np.max(w)
    cost = scipy.sparse.kron(scipy.sparse.diags(w), _snap_gram(), format="csr")
    a_axis = _constraint_rows(dur)
    b_axis = _constraint_rhs(wp)
    if vel_directions:
        a_eq = scipy.sparse.block_diag([a_axis] * dim, format="csr")
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        vals: list[np.ndarray] = []
        v_end = _deriv_row(1, 1.0)
        n_extra = 0
        for k, direction in vel_directions.items():
            if not 0 < k < m:
                raise ValueError(f"velocity direction given for waypoint {k}, which is not interior")
            n = np.asarray(direction, dtype=float)
            n = n / np.linalg.norm(n)
            # Orthonormal complement of n: the velocity has no component along these.
            for e in scipy.linalg.null_space(n[None, :]).T:
                for a in range(dim):
                    rows.append(np.full(N_COEF, n_extra))
                    cols.append(a * nv + (k - 1) * N_COEF + np.arange(N_COEF))
                    vals.append(e[a] * v_end)
                n_extra += 1
        extra = scipy.sparse.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_extra, dim * nv)
        )
        a_eq = scipy.sparse.vstack([a_eq, extra], format="csr")
        b_eq = np.concatenate([b_axis.T.ravel(), np.zeros(n_extra)])[:, None]
        cost = scipy.sparse.block_diag([cost] * dim, format="csr")
    else:
        a_eq, b_eq = a_axis, b_axis
    n_var = a_eq.shape[1]
    kkt = scipy.sparse.bmat([[2.0 * cost, a_eq.T], [a_eq, None]], format="csc")
    rhs = np.vstack([np.zeros((n_var, b_eq.shape[1])), b_eq])
    try:
        sol = scipy.sparse.linalg.splu(kkt).solve(rhs)
    except RuntimeError:  # SuperLU: "Factor is exactly singular"
        sol = np.full(rhs.shape, np.nan)
    x = sol[:n_var]
    if not np.all(np.isfinite(sol)) or np.max(np.abs(a_eq @ x - b_eq)) > 1e-6 * (
        1.0 + np.max(np.abs(b_eq))
    ):
        raise ValueError("minimum-snap system is singular (repeated waypoints or contradictory directions?)")
    # ascending powers of tau, (dim, m, N_COEF)
    coef_norm = x.reshape(dim, m, N_COEF) if vel_directions else x.T.reshape(dim, m, N_COEF)
    # Coefficients that one constraint pins alone come out of the LU ~1e-14 off: set them exactly, so that each
    # segment starts exactly at its waypoint and the path exactly at rest.
    coef_norm = coef_norm.copy()
    coef_norm[:, :, 0] = wp[:-1].T
    coef_norm[:, 0, 1 : CONT + 1] = 0.0

    # tau = (t - t_i) / T_i  ->  coefficient of (t - t_i)^k is c_k / T_i^k; PPoly wants descending powers.
    powers = np.arange(N_COEF)
    coef_phys = coef_norm / dur[None, :, None] ** powers[None, None, :]
    c = np.ascontiguousarray(np.transpose(coef_phys[:, :, ::-1], (2, 1, 0)))  # (N_COEF, m, dim)
    knots = np.concatenate([[0.0], np.cumsum(dur)])
    return PiecewisePolynomial(knots, PPoly(c, knots, extrapolate=False))


def rest_to_rest_time_s(distance_m: float, max_speed_mps: float, max_acc_mps2: float) -> float:
    """Trapezoidal (bang-coast-bang) travel time: the initial guess of a segment's duration."""
    if distance_m <= max_speed_mps**2 / max_acc_mps2:
        return 2.0 * np.sqrt(distance_m / max_acc_mps2)
    return distance_m / max_speed_mps + max_speed_mps / max_acc_mps2


def _speed_profile_durations_s(wp: np.ndarray, max_speed_mps: float, max_acc_mps2: float) -> np.ndarray:
    """Segment durations of a speed profile along the polyline that does not stop at waypoints.

    With densely spaced waypoints (a survey path) this keeps the duration proportional to the path's length:
    rest-to-rest segments stop at every waypoint, their total time growing as 1/sqrt(spacing) (5,000
    waypoints 2 cm apart at 1 m/s²: over 20 minutes for 100 m). Each interior waypoint's speed turns its
    corner within ``max_acc`` (curvature 4 sin(theta / 2) / (d_in + d_out): 1/r on a finely sampled circle,
    a near stop at a reversal), at most ``max_speed``; near both ends it follows a start whose acceleration
    builds up over half the time to reach ``max_speed`` (min-snap starts at rest with zero jerk: a step in
    acceleration there would be overshot by ~75 %); forward and backward passes then make consecutive speeds
    reachable with what the turn leaves of ``max_acc``. Between waypoints the acceleration is constant.
    """
    a = max_acc_mps2
    step = np.diff(wp, axis=0)
    dist = np.linalg.norm(step, axis=1)
    unit = step / dist[:, None]
    half_turn = 0.5 * np.linalg.norm(np.diff(unit, axis=0), axis=1)  # sin(theta / 2) at interior waypoints
    kappa = np.concatenate([[0.0], 4.0 * half_turn / (dist[:-1] + dist[1:]), [0.0]])
    with np.errstate(divide="ignore"):
        v_sq = np.minimum(a / kappa, max_speed_mps**2)
    # The ramp: jerk a / tau up to a at tau (v = a tau / 2, s = a tau^2 / 6), then constant a.
    tau = 0.5 * max_speed_mps / a
    s = np.concatenate([[0.0], np.cumsum(dist)])
    from_end = np.minimum(s, s[-1] - s)
    s_tau = a * tau**2 / 6.0
    in_ramp = from_end < s_tau
    ramp_sq = np.where(
        in_ramp,
        (a / (2.0 * tau)) ** 2 * np.cbrt(6.0 * np.minimum(from_end, s_tau) * tau / a) ** 4,
        (0.5 * a * tau) ** 2 + 2.0 * a * (from_end - s_tau),
    )
    v_sq = np.minimum(v_sq, ramp_sq)
    v_sq[0] = v_sq[-1] = 0.0
    vs, ks, ds = v_sq.tolist(), kappa.tolist(), dist.tolist()

    def gain(i: int, d: float) -> float:
        """2 d times the acceleration along the path that waypoint i's turn leaves (friction circle)."""
        lateral = vs[i] * ks[i]
        return 2.0 * d * math.sqrt(max(a * a - lateral * lateral, 0.0))

    for i in range(1, len(vs)):  # plain loops: each step depends on the previous one
        vs[i] = min(vs[i], vs[i - 1] + gain(i - 1, ds[i - 1]))
    for i in range(len(vs) - 2, -1, -1):
        vs[i] = min(vs[i], vs[i + 1] + gain(i + 1, ds[i]))
    v = np.sqrt(np.array(vs))
    return 2.0 * dist / (v[:-1] + v[1:])


def _samples_per_segment(segments: int) -> int:
    """Samples per segment when looking for max speed / acceleration: 400 (the default) on short paths, fewer
    on long ones so that the total stays near 400k; a segment of a many-waypoint path is short and smooth."""
    return int(np.clip(400_000 // max(segments, 1), 16, 400))


def min_snap_within_limits(
    waypoints_m: np.ndarray,
    max_speed_mps: float,
    max_acc_mps2: float,
    vel_directions: dict[int, np.ndarray] | None = None,
) -> PiecewisePolynomial:
    """Minimum-snap path timed so that max speed and max acceleration respect the limits, one of them tight.

    Segment time ratios come from rest-to-rest trapezoids per segment and, without velocity directions, also
    from a speed profile along the whole path (``_speed_profile_durations_s``); one uniform time scale then
    makes the limiting quantity exact (speed scales as 1/k and acceleration as 1/k^2 when every duration is
    multiplied by k). Each guess gives a feasible path: the quicker is kept (a few far-apart waypoints often
    keep the trapezoids, a densely sampled path always takes the profile). With velocity directions (gates)
    the polyline's corners are not where the path turns, so only the trapezoids are tried.
    """
    wp = np.asarray(waypoints_m, dtype=float)
    if max_speed_mps <= 0.0 or max_acc_mps2 <= 0.0:
        raise ValueError("speed and acceleration limits must be > 0")
    dist = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    if np.any(dist <= 1e-9):
        raise ValueError(f"waypoint {int(np.argmax(dist <= 1e-9)) + 1} repeats the previous one")
    samples = _samples_per_segment(dist.size)
    guesses = [np.array([rest_to_rest_time_s(d, max_speed_mps, max_acc_mps2) for d in dist])]
    if dist.size > 1 and not vel_directions:  # one segment: the profile is that same trapezoid
        guesses.append(_speed_profile_durations_s(wp, max_speed_mps, max_acc_mps2))
    best: PiecewisePolynomial | None = None
    for guess in guesses:
        path = solve_min_snap(wp, guess, vel_directions)
        factor = max(path.max_speed(samples) / max_speed_mps, np.sqrt(path.max_acc(samples) / max_acc_mps2))
        if best is None or path.duration_s * factor < best.duration_s:
            best = path.scaled(factor)
    assert best is not None  # there is always the first guess
    return best

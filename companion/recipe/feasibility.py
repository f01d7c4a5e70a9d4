"""Feasibility Margin, Percentage Feasibility Margin and Average Feasibility (eq. 15-17 of the paper).

X is the set of the mission's reference accelerations (the analytic second derivative of the reference
position, sampled densely over the track), P its bound set: for a sampled curve, the samples themselves.
Y is a controller's set of achievable accelerations from eq. (1b); at a sample with reference velocity v the
drag shifts it by -D v / m, so each sample p_i is judged against Y_i = Y_0 + s_i.

* eq. 15: FM = min_i I_Y(p_i) min_{q in dY_i} ||p_i - q||; eq. 16: I_Y = +1 inside, -1 outside.
* PFM = FM / ||q*|| with q* the boundary point attaining FM (accelerations include gravity's cancellation,
  so q is measured from the zero-acceleration point, i.e. hover).
* eq. 17: AF = 1/L int_P I_Y(p) min_q ||p - q|| / ||q|| dp, the ratio minimised over the boundary as printed.

The inner minimum of eq. 17 is exact up to a bisection tolerance: {q : ||p - q|| <= c ||q||} is a ball for
c < 1 (an Apollonius ball) and the outside of a ball for c > 1, nested in c, so the smallest c whose set
reaches the boundary of Y is found by bisection with the set's exact signed and farthest distances.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from companion.recipe.sets import ConvexOrRevolvedSet

Weighting = Literal["time", "arc"]
_BISECT_ITERS = 60


@dataclass(frozen=True)
class Feasibility:
    """Eq. 15-17 of one controller's set against one reference (fractions: 0.65 means 65 %)."""

    fm_mps2: float
    pfm: float
    af: float
    worst_index: int
    worst_acc_enu_mps2: np.ndarray  # p*
    worst_boundary_enu_mps2: np.ndarray  # q*
    inside_fraction: float  # share of the weight inside Y
    margin_m_mps2: np.ndarray  # (n,) I_Y(p) min_q ||p - q||
    relative: np.ndarray  # (n,) the integrand of eq. 17

    def as_dict(self) -> dict[str, float | list[float] | int]:
        return {
            "fm_mps2": self.fm_mps2,
            "pfm": self.pfm,
            "af": self.af,
            "worst_index": self.worst_index,
            "worst_acc_enu_mps2": self.worst_acc_enu_mps2.tolist(),
            "worst_boundary_enu_mps2": self.worst_boundary_enu_mps2.tolist(),
            "inside_fraction": self.inside_fraction,
        }


def _shifts(shape: tuple[int, ...], shifts: np.ndarray | None) -> np.ndarray:
    if shifts is None:
        return np.zeros(shape)
    s = np.asarray(shifts, dtype=float)
    s = np.broadcast_to(s, shape) if s.shape != shape else s
    if not np.all(np.isfinite(s)):
        raise ValueError("shifts: contain non-finite values")
    return s


def _check_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise ValueError(f"reference accelerations: expected shape (n >= 1, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("reference accelerations: contain non-finite values")
    return p


def relative_margin(points: np.ndarray, feasible: ConvexOrRevolvedSet, shifts: np.ndarray | None = None) -> np.ndarray:
    """I_Y(p) min_{q in dY} ||p - q|| / ||q|| per point (eq. 17's integrand), Y_i = Y_0 + shifts_i.

    For c < 1, S_c = {q: ||p - q|| <= c ||q||} is the ball of centre p / (1 - c²) and radius c ||p|| / (1 - c²);
    for c > 1 it is the outside of the ball of centre -p / (c² - 1), radius c ||p|| / (c² - 1). The answer is
    the least c with S_c meeting dY: for p inside Y, the least c whose ball leaves the interior (always c <= 1);
    for p outside, the least c whose set meets Y.
    """
    p = _check_points(points)
    s = _shifts(p.shape, shifts)
    sd_p, _ = feasible.signed_distance(p - s)
    inside = sd_p >= 0.0
    norm_p = np.linalg.norm(p, axis=1)
    lo = np.zeros(p.shape[0])
    hi = np.where(inside, 1.0, 2.0)
    # outside: grow the upper bracket until S_c meets Y (the ratio can exceed 1 far outside a small set)
    for _ in range(60):
        need = ~inside & ~_meets(p, s, feasible, hi, inside)
        if not np.any(need):
            break
        hi = np.where(need, 2.0 * hi, hi)
    for _ in range(_BISECT_ITERS):
        mid = 0.5 * (lo + hi)
        hit = _meets(p, s, feasible, mid, inside)
        hi = np.where(hit, mid, hi)
        lo = np.where(hit, lo, mid)
    c = 0.5 * (lo + hi)
    c = np.where(norm_p == 0.0, 1.0, c)  # p at hover: ||q|| / ||q|| for every q
    return np.where(inside, c, -c)


def _meets(
    p: np.ndarray, s: np.ndarray, feasible: ConvexOrRevolvedSet, c: np.ndarray, inside: np.ndarray
) -> np.ndarray:
    """Whether S_c(p) meets the boundary of Y_i = Y_0 + s_i (see relative_margin)."""
    norm_p = np.linalg.norm(p, axis=1)
    c = np.where(np.abs(c - 1.0) < 1e-12, 1.0 - 1e-12, c)  # the c = 1 half-space is the limit of both forms
    k = c * c - 1.0
    out = np.empty(p.shape[0], dtype=bool)
    small = c < 1.0
    if np.any(small):
        centre = p[small] / (-k[small])[:, None] - s[small]
        radius = c[small] * norm_p[small] / (-k[small])
        sd, _ = feasible.signed_distance(centre)
        # inside: the ball touches dY once it is no longer inside the interior; outside: once it reaches Y
        out[small] = np.where(inside[small], sd <= radius, -sd <= radius)
    big = ~small
    if np.any(big):
        centre = -p[big] / k[big][:, None] - s[big]
        radius = c[big] * norm_p[big] / k[big]
        out[big] = np.where(inside[big], True, feasible.farthest_distance(centre) >= radius)
    return out


def sample_weights(t_s: np.ndarray, acc_enu_mps2: np.ndarray, weighting: Weighting = "time") -> np.ndarray:
    """Quadrature weights of the samples for eq. 17's 1/L int_P ... dp, normalised to sum 1.

    ``"time"``: dp is the reference's time measure (each instant of the flight counts the same);
    ``"arc"``: dp is arc length along the acceleration curve. A curve of zero length falls back to time.
    """
    t = np.asarray(t_s, dtype=float)
    n = t.shape[0]
    if n == 1:
        return np.ones(1)
    if weighting == "time":
        steps = np.diff(t)
    elif weighting == "arc":
        steps = np.linalg.norm(np.diff(np.asarray(acc_enu_mps2, dtype=float), axis=0), axis=1)
        if not np.sum(steps) > 0.0:
            steps = np.diff(t)
    else:
        raise ValueError(f"weighting: expected 'time' or 'arc', got {weighting!r}")
    w = np.zeros(n)
    w[:-1] += 0.5 * steps
    w[1:] += 0.5 * steps
    total = float(np.sum(w))
    if not total > 0.0:
        return np.full(n, 1.0 / n)
    return w / total


def feasibility(
    acc_enu_mps2: np.ndarray,
    feasible: ConvexOrRevolvedSet,
    shifts: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> Feasibility:
    """FM, PFM (eq. 15-16) and AF (eq. 17) of the points against Y_i = feasible + shifts_i."""
    p = _check_points(acc_enu_mps2)
    s = _shifts(p.shape, shifts)
    w = np.full(p.shape[0], 1.0 / p.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (p.shape[0],) or not np.all(np.isfinite(w)) or np.any(w < 0.0) or not np.sum(w) > 0.0:
        raise ValueError("weights: expected one finite weight >= 0 per sample, not all zero")
    w = w / np.sum(w)
    sd, q0 = feasible.signed_distance(p - s)
    q = q0 + s
    k = int(np.argmin(sd))
    q_norm = float(np.linalg.norm(q[k]))
    if q_norm == 0.0:
        raise ValueError("the nearest boundary point is the zero acceleration: PFM is undefined (hover infeasible)")
    rel = relative_margin(p, feasible, s)
    return Feasibility(
        fm_mps2=float(sd[k]),
        pfm=float(sd[k]) / q_norm,
        af=float(np.sum(w * rel)),
        worst_index=k,
        worst_acc_enu_mps2=p[k].copy(),
        worst_boundary_enu_mps2=q[k].copy(),
        inside_fraction=float(np.sum(w[sd >= 0.0])),
        margin_m_mps2=sd,
        relative=rel,
    )

"""What the recipe can say of a contouring (MPCC) mission before it flies: how fast its path can be flown.

A contouring controller picks its own speed along the path, so the question is not whether a given reference
is feasible (eq. 15-17) but up to which speed the path is. Flying p(s) at speed v asks for the acceleration
v^2 p''(s) (curvature kappa times the normal); with the linear drag at that velocity the demand is
d(v) = v^2 p''(s) + D (v p'(s)) / m, judged, as the metrics judge a demand, against the MPCC's achievable set at
rest (the NMPC's thrust-tilt shell with the MPCC's limits, ``achievable.py``). ``v_max(s)`` is the largest v
with d(v) inside it; for a level path and no drag it is sqrt(a_lat / kappa(s)), a_lat the set's horizontal reach
in level flight (g tan(max tilt), or less where the thrust caps it first).

The MPCC also caps its progress speed (``max_progress_mps``) and the vehicle's speed per axis (its state box,
``max_speed_mps``: along a unit tangent t that is max_speed / max|t_i|). Where ``max_progress_mps`` exceeds
v_max(s) the controller may plan faster than the vehicle can turn there: it must trade contour error or slow
down on its own. The lap time lower bound integrates ds / min(v_max(s), max_progress_mps, the speed box) over
one lap: no controller that stays on the path gets round faster (it ignores speeding up and slowing down; the
MPCC's command disc, a 16-gon inscribed in the tilt limit, is taken at its vertices). One that cuts the curves
flies a shorter, straighter line than the path and can: its contour error is what that costs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.mission.paths import ArcLengthPath, contouring_path
from companion.mission.schema import Mission
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel
from companion.recipe.budget import controller_config
from companion.recipe.sets import TiltedThrustShell

__all__ = ["ContouringPlan", "SlowSpan", "contouring_plan", "speed_limits"]

SPACING_M = 0.01  # the s grid ...
MAX_SAMPLES = 20_000  # ... at most this many points a lap
UNBOUNDED_MPS = 60.0  # v_max above this (a straight line without drag) is reported as infinite
SCAN_SPEEDS_MPS = np.geomspace(0.02, UNBOUNDED_MPS, 64)  # the first infeasible speed is bracketed here ...
BISECTIONS = 30  # ... then bisected (to 1e-9 of the bracket)


@dataclass(frozen=True)
class SlowSpan:
    """A stretch of the path where ``max_progress_mps`` exceeds v_max(s) (m along one lap, m/s)."""

    s0_m: float
    s1_m: float
    min_v_max_mps: float
    at_s_m: float

    def as_dict(self) -> dict:
        return {"s0_m": self.s0_m, "s1_m": self.s1_m, "min_v_max_mps": self.min_v_max_mps, "at_s_m": self.at_s_m}


@dataclass(frozen=True)
class ContouringPlan:
    """The MPCC's path against its achievable set (lengths m along one lap, speeds m/s, times s)."""

    length_m: float
    end_m: float  # the track's distance (laps x length)
    closed: bool
    a_lat_mps2: float  # the set's horizontal reach in level flight
    max_tilt_rad: float
    thrust_n: tuple[float, float]
    max_progress_mps: float
    max_speed_mps: float  # the speed box, per axis
    kappa_max_per_m: float
    kappa_max_at_m: float
    v_max_min_mps: float  # the lowest v_max(s) over the lap
    v_max_min_at_m: float
    slow: tuple[SlowSpan, ...]  # where max_progress_mps > v_max(s)
    slow_fraction: float  # of the lap's length
    lap_time_lower_bound_s: float
    track_time_lower_bound_s: float
    s_m: np.ndarray = field(repr=False)
    kappa_per_m: np.ndarray = field(repr=False)
    v_max_mps: np.ndarray = field(repr=False)  # inf where unbounded
    v_limit_mps: np.ndarray = field(repr=False)  # min(v_max, max_progress, the speed box)

    @property
    def laps(self) -> float:
        return self.end_m / self.length_m

    def as_dict(self) -> dict:
        def num(x: float) -> float | None:
            return x if math.isfinite(x) else None

        return {
            "length_m": self.length_m, "end_m": self.end_m, "closed": self.closed, "laps": self.laps,
            "a_lat_mps2": self.a_lat_mps2, "max_tilt_rad": self.max_tilt_rad, "thrust_n": list(self.thrust_n),
            "max_progress_mps": num(self.max_progress_mps), "max_speed_mps": self.max_speed_mps,
            "kappa_max_per_m": self.kappa_max_per_m, "kappa_max_at_m": self.kappa_max_at_m,
            "v_max_min_mps": num(self.v_max_min_mps), "v_max_min_at_m": self.v_max_min_at_m,
            "slow": [s.as_dict() for s in self.slow], "slow_fraction": self.slow_fraction,
            "lap_time_lower_bound_s": self.lap_time_lower_bound_s,
            "track_time_lower_bound_s": self.track_time_lower_bound_s,
        }


def speed_limits(path: ArcLengthPath, shell: TiltedThrustShell, drag_per_kg: np.ndarray, s_m: np.ndarray
                 ) -> np.ndarray:
    """v_max(s): the largest speed whose demand v^2 p''(s) + drag_per_kg (v p'(s)) lies in ``shell`` (inf above
    ``UNBOUNDED_MPS``); the first speed that leaves it, bracketed on a grid and bisected."""
    d1, d2 = path.derivatives(s_m)
    drag = np.asarray(drag_per_kg, dtype=float)[None, :] * d1

    def inside(v: np.ndarray) -> np.ndarray:
        return shell.contains(v[:, None] ** 2 * d2 + v[:, None] * drag)

    n = len(s_m)
    lo, hi = np.zeros(n), np.full(n, np.inf)
    for v in SCAN_SPEEDS_MPS:  # the first infeasible speed of each s, and the feasible one below it
        open_ = np.isinf(hi)
        if not np.any(open_):
            break
        ok = inside(np.full(n, v))
        hi = np.where(open_ & ~ok, v, hi)
        lo = np.where(open_ & ok, v, lo)
    bounded = np.isfinite(hi)
    a, b = lo[bounded], hi[bounded]
    d2b, dragb = d2[bounded], drag[bounded]
    for _ in range(BISECTIONS):
        mid = 0.5 * (a + b)
        ok = shell.contains(mid[:, None] ** 2 * d2b + mid[:, None] * dragb)
        a, b = np.where(ok, mid, a), np.where(ok, b, mid)
    out = np.full(n, np.inf)
    out[bounded] = a
    return out


def _slow_spans(s: np.ndarray, v_max: np.ndarray, cap: float) -> tuple[SlowSpan, ...]:
    slow = v_max < cap
    edges = np.flatnonzero(np.diff(np.concatenate([[0], slow.astype(int), [0]])))
    spans = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        k = a + int(np.argmin(v_max[a:b]))
        spans.append(SlowSpan(float(s[a]), float(s[b - 1]), float(v_max[k]), float(s[k])))
    return tuple(spans)


def contouring_plan(mission: Mission, model: VehicleModel) -> ContouringPlan:
    """The MPCC's path (the mission's track geometry, ``contouring_path``) against its achievable set and caps."""
    cfg = controller_config(mission, "mpcc", capped=False)
    lim = cfg.planning_limits(model)  # the MPCC plans inside the vehicle's limits (MpccConfig's margins)
    m, g = model.mass_kg, GRAVITY_MPS2
    shell = TiltedThrustShell(np.array([0.0, 0.0, -g]), lim.min_thrust_n / m, lim.max_thrust_n / m,
                              lim.max_tilt_rad)
    path, end_m = contouring_path(mission.trajectory_obj())
    length = path.length_m
    n = int(min(MAX_SAMPLES, max(2001, math.ceil(length / SPACING_M) + 1)))
    s = np.linspace(0.0, length, n)
    kappa = path.curvature_per_m(s)
    v_max = speed_limits(path, shell, model.drag / m, s)
    cap = float(getattr(cfg, "max_progress_mps", math.inf))
    box = lim.max_speed_mps / np.max(np.abs(path.tangent(s)), axis=1)
    v_limit = np.minimum(np.minimum(v_max, cap), box)
    inv = 1.0 / v_limit
    lap_s = float(np.sum(0.5 * (inv[1:] + inv[:-1]) * np.diff(s)))
    spans = _slow_spans(s, v_max, cap)
    slow_m = float(np.sum(np.diff(s)[(v_max[1:] < cap) & (v_max[:-1] < cap)]))
    k_kappa, k_v = int(np.argmax(kappa)), int(np.argmin(v_max))
    return ContouringPlan(
        length_m=length, end_m=end_m, closed=path.closed, a_lat_mps2=shell.horizontal_section(0.0)[1],
        max_tilt_rad=lim.max_tilt_rad, thrust_n=(lim.min_thrust_n, lim.max_thrust_n), max_progress_mps=cap,
        max_speed_mps=lim.max_speed_mps, kappa_max_per_m=float(kappa[k_kappa]), kappa_max_at_m=float(s[k_kappa]),
        v_max_min_mps=float(v_max[k_v]), v_max_min_at_m=float(s[k_v]), slow=spans, slow_fraction=slow_m / length,
        lap_time_lower_bound_s=lap_s, track_time_lower_bound_s=lap_s * end_m / length,
        s_m=s, kappa_per_m=kappa, v_max_mps=v_max, v_limit_mps=v_limit,
    )

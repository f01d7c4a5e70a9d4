"""Seed 003's four metrics (global / step trajectory error, velocity error, flight time), sampled the same way for
every controller.

The paper defines them in words only (its section V): "the total error between the desired path and the actual
position at each time instant", "the normalized error computed at each time step", "the discrepancy between the
path desired velocity and the quadrotor's speed during the whole trajectory", "the duration taken to complete the
entire trajectory". A sum over "each time instant" depends on how often one samples, so here the instants are a
fixed grid, not the controller's ticks (a 40 Hz LMPC would otherwise sum twice as many errors as a 20 Hz MPC):

* samples: the track phase's reference instants, decimated to ``SAMPLE_PERIOD_S`` (20 Hz): the first instant at
  or after each 50 ms mark from the track's start; the true position and velocity interpolated there (the
  tracking error's pairing).
* global error [m] = sum over the samples of |p - p_ref|; step error [m] = its mean (global / samples).
* velocity error [m/s] = mean over the samples of |v - v_ref|; its sum is what the paper's "Vel error" column
  can only be (5-15 "m/s" over a 25 s flight at <= 2.5 m/s), so both are kept.
* flight time [s]: for a ``gates`` mission, from the track's start until the vehicle, having passed every gate in
  order, first comes within ``ARRIVE_M`` of the trajectory's end point (a vehicle that lags its reference takes
  longer, as in the paper's Table III); None when it never completes. Any other mission: the track's span.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SAMPLE_PERIOD_S = 0.05
ARRIVE_M = 0.2  # within this of the end point, after the last gate: the trajectory is complete


@dataclass(frozen=True)
class Seed003Metrics:
    samples: int
    global_error_m: float
    step_error_m: float
    velocity_error_mps: float | None  # mean |v - v_ref| (None without true velocity)
    velocity_error_sum_mps: float | None  # its sum over the samples (the paper's column's scale)


class Seed003Collector:
    """The track samples on the fixed grid, folded into sums as they come (constant memory)."""

    def __init__(self, period_s: float = SAMPLE_PERIOD_S) -> None:
        self.period_s = period_s
        self._t0: float | None = None
        self._next_mark = -math.inf
        self._count = 0
        self._vel_count = 0
        self._sum_err = 0.0
        self._sum_vel = 0.0

    def track(self, t_s: float, pos_enu_m: np.ndarray, ref_enu_m: np.ndarray, vel_enu_mps: np.ndarray,
              ref_vel_enu_mps: np.ndarray | None) -> None:
        """One paired track sample (in time order, as the summary's truth pairing hands them over)."""
        if t_s < self._next_mark - 1e-9 or not np.all(np.isfinite(pos_enu_m)):
            return
        if self._t0 is None:
            self._t0 = t_s
        k = math.floor((t_s - self._t0) / self.period_s + 1e-9)
        self._next_mark = self._t0 + (k + 1) * self.period_s
        self._count += 1
        self._sum_err += float(np.linalg.norm(pos_enu_m - ref_enu_m))
        if ref_vel_enu_mps is not None and np.all(np.isfinite(vel_enu_mps)):
            self._vel_count += 1
            self._sum_vel += float(np.linalg.norm(vel_enu_mps - ref_vel_enu_mps))

    def result(self) -> Seed003Metrics | None:
        if self._count == 0:
            return None
        vel = self._vel_count > 0
        return Seed003Metrics(self._count, self._sum_err, self._sum_err / self._count,
                              self._sum_vel / self._vel_count if vel else None, self._sum_vel if vel else None)


def completion_time_s(t_s: np.ndarray, pos_enu_m: np.ndarray, end_enu_m: np.ndarray, after_s: float,
                      arrive_m: float = ARRIVE_M) -> float | None:
    """The first instant after ``after_s`` (the last gate's pass) at which the position is within ``arrive_m`` of
    the end point, interpolated to the ball's edge; None if it never gets there."""
    t = np.asarray(t_s, dtype=float)
    d = np.linalg.norm(np.asarray(pos_enu_m, dtype=float).reshape(-1, 3) - np.asarray(end_enu_m, dtype=float), axis=1)
    inside = np.flatnonzero((t >= after_s) & (d <= arrive_m))
    if inside.size == 0:
        return None
    i = int(inside[0])
    if i == 0 or t[i - 1] < after_s or d[i - 1] <= arrive_m:
        return float(max(t[i], after_s))
    w = (d[i - 1] - arrive_m) / (d[i - 1] - d[i])
    return float(t[i - 1] + w * (t[i] - t[i - 1]))

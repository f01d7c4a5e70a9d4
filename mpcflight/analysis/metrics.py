"""Flight metrics as pure functions: tracking error, solver timing, step response.

Every function validates its input and raises ValueError naming the argument, rather than returning NaN.
Positions are in any one world frame (the summary uses ENU); times in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "ErrorAccumulator",
    "ErrorStats",
    "SolveTimeStats",
    "StepMetrics",
    "error_stats",
    "position_errors",
    "rmse",
    "solve_time_stats",
    "step_response",
]


def _finite(name: str, values: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(values)):
        bad = int(np.flatnonzero(~np.isfinite(values).reshape(len(values), -1).all(axis=1))[0])
        raise ValueError(f"{name} has a non-finite value at index {bad}")
    return values


def _times(name: str, t_s: object) -> np.ndarray:
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of times, got shape {t.shape}")
    return _finite(name, t)


def _positions(name: str, pos_m: object, n: int) -> np.ndarray:
    p = np.asarray(pos_m, dtype=float)
    if p.ndim != 2 or p.shape[0] != n or p.shape[1] == 0:
        raise ValueError(f"{name} must have shape ({n}, k) to match its times, got {p.shape}")
    return _finite(name, p)


def position_errors(
    t_ref_s: object, pos_ref_enu_m: object, t_true_s: object, pos_true_enu_m: object
) -> np.ndarray:
    """p_true - p_ref at each reference time, the true position interpolated linearly (no extrapolation)."""
    t_ref = _times("t_ref_s", t_ref_s)
    t_true = _times("t_true_s", t_true_s)
    p_ref = _positions("pos_ref_enu_m", pos_ref_enu_m, len(t_ref))
    p_true = _positions("pos_true_enu_m", pos_true_enu_m, len(t_true))
    if p_ref.shape[1] != p_true.shape[1]:
        raise ValueError(f"pos_ref_enu_m has {p_ref.shape[1]} axes but pos_true_enu_m has {p_true.shape[1]}")
    if len(t_true) < 2:
        raise ValueError("t_true_s needs at least two samples to interpolate")
    if np.any(np.diff(t_true) <= 0.0):
        raise ValueError("t_true_s must be strictly increasing")
    if len(t_ref) and (t_ref.min() < t_true[0] or t_ref.max() > t_true[-1]):
        raise ValueError(
            f"t_ref_s spans [{t_ref.min():.6g}, {t_ref.max():.6g}] s, outside the true samples "
            f"[{t_true[0]:.6g}, {t_true[-1]:.6g}] s (no extrapolation)"
        )
    p_true_at_ref = np.column_stack([np.interp(t_ref, t_true, p_true[:, k]) for k in range(p_true.shape[1])])
    return p_true_at_ref - p_ref


def _errors(errors_m: object) -> np.ndarray:
    e = np.asarray(errors_m, dtype=float)
    if e.ndim == 1:
        e = e[:, None]
    if e.ndim != 2 or e.shape[0] == 0:
        raise ValueError(f"errors_m must be a non-empty (N,) or (N, k) array, got shape {np.shape(errors_m)}")
    return _finite("errors_m", e)


def rmse(errors_m: object) -> float:
    """sqrt(mean ||p_true - p_ref||^2) over the samples: the one RMSE definition everything uses."""
    e = _errors(errors_m)
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


@dataclass(frozen=True)
class ErrorStats:
    count: int
    rmse_m: float
    mean_m: float  # of the error norm
    std_m: float
    max_m: float
    axis_rmse_m: tuple[float, ...]
    axis_mean_m: tuple[float, ...]  # signed: a bias shows here
    axis_std_m: tuple[float, ...]
    axis_max_abs_m: tuple[float, ...]


def error_stats(errors_m: object) -> ErrorStats:
    """RMSE, mean/std/max of the error norm, and the same per axis."""
    e = _errors(errors_m)
    norm = np.linalg.norm(e, axis=1)
    return ErrorStats(
        count=len(e),
        rmse_m=rmse(e),
        mean_m=float(norm.mean()),
        std_m=float(norm.std()),
        max_m=float(norm.max()),
        axis_rmse_m=tuple(rmse(e[:, k]) for k in range(e.shape[1])),
        axis_mean_m=tuple(float(v) for v in e.mean(axis=0)),
        axis_std_m=tuple(float(v) for v in e.std(axis=0)),
        axis_max_abs_m=tuple(float(v) for v in np.abs(e).max(axis=0)),
    )


@dataclass(frozen=True)
class SolveTimeStats:
    count: int
    mean_s: float
    std_s: float
    p50_s: float
    p99_s: float
    max_s: float
    deadline_s: float | None
    deadline_misses: int | None  # solves longer than deadline_s


def solve_time_stats(solve_times_s: object, deadline_s: float | None = None) -> SolveTimeStats:
    """Solver timing; percentiles by linear interpolation between order statistics (numpy's default)."""
    t = np.asarray(solve_times_s, dtype=float)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"solve_times_s must be a non-empty 1-D array, got shape {t.shape}")
    _finite("solve_times_s", t)
    if np.any(t < 0.0):
        raise ValueError(f"solve_times_s has a negative value at index {int(np.flatnonzero(t < 0.0)[0])}")
    if deadline_s is not None and not (np.isfinite(deadline_s) and deadline_s > 0.0):
        raise ValueError(f"deadline_s must be a positive number of seconds, got {deadline_s!r}")
    p50, p99 = np.percentile(t, [50.0, 99.0])
    return SolveTimeStats(
        count=int(t.size),
        mean_s=float(t.mean()),
        std_s=float(t.std()),
        p50_s=float(p50),
        p99_s=float(p99),
        max_s=float(t.max()),
        deadline_s=None if deadline_s is None else float(deadline_s),
        deadline_misses=None if deadline_s is None else int(np.count_nonzero(t > deadline_s)),
    )


@dataclass(frozen=True)
class StepMetrics:
    rise_time_s: float | None  # 10 % -> 90 % of the step; None if 90 % is never reached
    overshoot_pct: float  # beyond the target, in % of the step size (0 if none)
    settling_time_s: float | None  # from the step until it stays inside the band; None if it never does
    band: float


def _crossing(t: np.ndarray, s: np.ndarray, level: float) -> float | None:
    """First time the normalised response s reaches level, interpolated between samples."""
    idx = np.flatnonzero(s >= level)
    if idx.size == 0:
        return None
    i = int(idx[0])
    if i == 0:
        return float(t[0])
    return float(t[i - 1] + (level - s[i - 1]) * (t[i] - t[i - 1]) / (s[i] - s[i - 1]))


def step_response(
    t_s: object,
    response: object,
    *,
    initial: float,
    target: float,
    t_step_s: float | None = None,
    band: float = 0.02,
) -> StepMetrics:
    """Rise time (10-90 %), overshoot (%) and settling time (band, default 2 %) of a response to a reference
    step from ``initial`` to ``target`` at ``t_step_s`` (default: the first sample). Samples before the
    step are ignored; crossings are interpolated linearly between samples."""
    t = _times("t_s", t_s)
    y = np.asarray(response, dtype=float)
    if y.shape != t.shape:
        raise ValueError(f"response must have the shape of t_s {t.shape}, got {y.shape}")
    _finite("response", y)
    if np.any(np.diff(t) <= 0.0):
        raise ValueError("t_s must be strictly increasing")
    step = float(target) - float(initial)
    if not np.isfinite(step) or step == 0.0:
        raise ValueError(f"initial ({initial!r}) and target ({target!r}) must be finite and differ")
    if not (0.0 < band < 1.0):
        raise ValueError(f"band must be a fraction in (0, 1), got {band!r}")
    t0 = float(t[0]) if t_step_s is None else float(t_step_s)
    after = t >= t0
    if np.count_nonzero(after) < 2:
        raise ValueError(f"t_step_s={t0} leaves fewer than two samples after the step")
    t, s = t[after], (y[after] - float(initial)) / step  # normalised: 0 before, 1 at the target

    t10, t90 = _crossing(t, s, 0.1), _crossing(t, s, 0.9)
    rise = None if t10 is None or t90 is None else t90 - t10
    overshoot = max(0.0, float(s.max()) - 1.0) * 100.0

    outside = np.flatnonzero(np.abs(s - 1.0) > band)
    if outside.size == 0:
        settling: float | None = 0.0
    elif outside[-1] == len(s) - 1:
        settling = None
    else:
        i = int(outside[-1])  # last sample outside; it enters the band for good between i and i + 1
        edge = 1.0 + band if s[i] > 1.0 else 1.0 - band
        t_in = t[i] + (edge - s[i]) * (t[i + 1] - t[i]) / (s[i + 1] - s[i])
        settling = float(t_in) - t0
    return StepMetrics(rise_time_s=rise, overshoot_pct=overshoot, settling_time_s=settling, band=band)


class ErrorAccumulator:
    """error_stats() of a stream of error vectors in bounded memory: batches folded in with Chan's update.

    ``stats()`` equals ``error_stats`` of the whole stream up to rounding; ``sum_norm_m`` is the sum of the
    error norms (the "global trajectory error" of 003's metrics).
    """

    BATCH = 4096

    def __init__(self, dim: int = 3) -> None:
        self.dim = dim
        self._count = 0
        self._buf: list[np.ndarray] = []
        self._sum_sq = np.zeros(dim)
        self._mean = np.zeros(dim)
        self._m2 = np.zeros(dim)
        self._max_abs = np.zeros(dim)
        self._norm_mean = 0.0
        self._norm_m2 = 0.0
        self._norm_max = 0.0
        self.sum_norm_m = 0.0

    @property
    def count(self) -> int:
        return self._count + len(self._buf)

    def add(self, error: np.ndarray) -> None:
        self._buf.append(error)
        if len(self._buf) >= self.BATCH:
            self._fold()

    def _fold(self) -> None:
        if not self._buf:
            return
        e = _errors(np.asarray(self._buf, dtype=float).reshape(len(self._buf), self.dim))
        self._buf = []
        n, total = len(e), self._count + len(e)
        mean_b = e.mean(axis=0)
        delta = mean_b - self._mean
        self._m2 += np.sum((e - mean_b) ** 2, axis=0) + delta**2 * self._count * n / total
        self._mean += delta * n / total
        self._sum_sq += np.sum(e * e, axis=0)
        self._max_abs = np.maximum(self._max_abs, np.abs(e).max(axis=0))
        norm = np.linalg.norm(e, axis=1)
        nmean_b = float(norm.mean())
        ndelta = nmean_b - self._norm_mean
        self._norm_m2 += float(np.sum((norm - nmean_b) ** 2)) + ndelta**2 * self._count * n / total
        self._norm_mean += ndelta * n / total
        self._norm_max = max(self._norm_max, float(norm.max()))
        self.sum_norm_m += float(norm.sum())
        self._count = total

    def stats(self) -> ErrorStats | None:
        self._fold()
        n = self._count
        if n == 0:
            return None
        return ErrorStats(
            count=n,
            rmse_m=float(np.sqrt(self._sum_sq.sum() / n)),
            mean_m=self._norm_mean,
            std_m=float(np.sqrt(max(self._norm_m2, 0.0) / n)),
            max_m=self._norm_max,
            axis_rmse_m=tuple(float(v) for v in np.sqrt(self._sum_sq / n)),
            axis_mean_m=tuple(float(v) for v in self._mean),
            axis_std_m=tuple(float(v) for v in np.sqrt(np.maximum(self._m2, 0.0) / n)),
            axis_max_abs_m=tuple(float(v) for v in self._max_abs),
        )

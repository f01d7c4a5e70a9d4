"""Wind in NED: a mean, Dryden turbulence (MIL-HDBK-1797 low-altitude form) and a prescribed time series.

Dryden shaping filters (Laplace, airspeed V, length scale L, intensity sigma):

* longitudinal  H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + (L_u / V) s)
* lateral       H_v(s) = sigma_v sqrt(L_v / (pi V)) (1 + sqrt(3) (L_v / V) s) / (1 + (L_v / V) s)^2
* vertical      H_w(s) likewise with L_w, sigma_w

They are discretised (zero-order hold, ``scipy.signal.cont2discrete``) at ``sample_rate_hz`` and driven by a
seeded white sequence; each discrete filter is scaled so that its stationary standard deviation is exactly
sigma (the continuous gain constants only matter up to that scale). Gust axes follow the low-altitude form:
u along the mean wind's horizontal direction (north if there is none), v to its right, w down.
"""

from __future__ import annotations

import bisect
import csv
import math
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ConfigDict, Field, ValidationInfo, field_validator, model_validator

from flightcore.strict import StrictModel

Vec3 = tuple[float, float, float]
_BLOCK_SAMPLES = 1024  # gusts are filtered in blocks; the sequence does not depend on the query pattern


class WindError(ValueError):
    """A bad wind series file or series entry; the message names the file and row."""


MAX_GUST_CORRELATION_S = 1000.0
# below this L/V the gusts are white at any sample rate we run, and far below it the filter's coefficients
# (1/tau^2) overflow: an airspeed of 1e36 m/s once made scipy's tf2ss return infinities
MIN_GUST_CORRELATION_S = 1e-3


class DrydenConfig(StrictModel):
    model_config = ConfigDict(frozen=True)

    sigma_uvw_mps: Vec3 = Field(description="turbulence intensity: longitudinal, lateral, vertical (m/s)")
    length_uvw_m: Vec3 = Field(description="turbulence length scales L_u, L_v, L_w (m)")
    airspeed_mps: float = Field(default=5.0, gt=0.0, description="airspeed V that sets the filter bandwidth")

    @field_validator("sigma_uvw_mps")
    @classmethod
    def _sigma_non_negative(cls, v: Vec3) -> Vec3:
        if min(v) < 0.0:
            raise ValueError("components must be >= 0")
        return v

    @field_validator("length_uvw_m")
    @classmethod
    def _length_positive(cls, v: Vec3) -> Vec3:
        if min(v) <= 0.0:
            raise ValueError("components must be > 0")
        return v

    @model_validator(mode="after")
    def _filterable(self) -> DrydenConfig:
        # The gust filters' poles sit at exp(-dt V / L): past this correlation time they round to 1 and the
        # discrete filter is singular. MIL-HDBK-1797 scales (L <= ~300 m below 1000 ft) at 5 m/s give ~60 s.
        tau_s = max(self.length_uvw_m) / self.airspeed_mps
        if not tau_s <= MAX_GUST_CORRELATION_S:
            raise ValueError(
                f"length_uvw_m / airspeed_mps: correlation time L/V = {tau_s:.3g} s exceeds "
                f"{MAX_GUST_CORRELATION_S:g} s"
            )
        tau_min_s = min(self.length_uvw_m) / self.airspeed_mps
        if not tau_min_s >= MIN_GUST_CORRELATION_S:
            raise ValueError(
                f"length_uvw_m / airspeed_mps: correlation time L/V = {tau_min_s:.3g} s is under "
                f"{MIN_GUST_CORRELATION_S:g} s (an airspeed or length scale out of any real range)"
            )
        return self

    @classmethod
    def low_altitude(
        cls, altitude_m: float, wind_at_6m_mps: float, airspeed_mps: float = 5.0
    ) -> DrydenConfig:
        """MIL-HDBK-1797 low-altitude (< 1000 ft) scales and intensities from the wind at 20 ft (6 m)."""
        h_ft = max(altitude_m, 0.5) / 0.3048
        sigma_w = 0.1 * wind_at_6m_mps
        denom = 0.177 + 0.000823 * h_ft
        sigma_uv = sigma_w / denom**0.4
        l_uv_m = h_ft / denom**1.2 * 0.3048
        l_w_m = h_ft / 2.0 * 0.3048
        return cls(
            sigma_uvw_mps=(sigma_uv, sigma_uv, sigma_w),
            length_uvw_m=(l_uv_m, l_uv_m, l_w_m),
            airspeed_mps=airspeed_mps,
        )


class WindSample(StrictModel):
    model_config = ConfigDict(frozen=True)

    t_s: float = Field(ge=0.0)
    wind_ned_mps: Vec3


class WindConfig(StrictModel):
    """Wind of a run.

    A relative ``series_file`` (CSV ``t_s,vn,ve,vd``) is resolved against the validation context's
    ``base_dir`` (``WindConfig.model_validate(data, context={"base_dir": d})``), else the working directory.
    """

    model_config = ConfigDict(frozen=True)

    mean_ned_mps: Vec3 = (0.0, 0.0, 0.0)
    gusts: DrydenConfig | None = None
    series: list[WindSample] | None = None
    series_file: Path | None = None

    @field_validator("series_file")
    @classmethod
    def _resolve(cls, v: Path | None, info: ValidationInfo) -> Path | None:
        if v is None or v.is_absolute():
            return v
        base = (info.context or {}).get("base_dir")
        return Path(base) / v if base is not None else v

    @model_validator(mode="after")
    def _check_series(self) -> WindConfig:
        if self.series is not None and self.series_file is not None:
            raise ValueError("series, series_file: give one or the other")
        if self.series is not None:
            times = [s.t_s for s in self.series]
            _check_times(times, lambda i: f"series.{i}.t_s")
        if self.series_file is not None:
            load_series_csv(self.series_file)  # fail at configuration time, naming the file and row
        return self

    def series_arrays(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(t_s (k,), wind_ned_mps (k, 3)) of the prescribed series, or None."""
        if self.series is not None:
            t = np.array([s.t_s for s in self.series], dtype=float)
            return t, np.array([s.wind_ned_mps for s in self.series], dtype=float).reshape(-1, 3)
        if self.series_file is not None:
            return load_series_csv(self.series_file)
        return None


def _check_times(times: list[float], where: Any) -> None:
    if not times:
        raise ValueError("series: needs at least one sample")
    for i in range(1, len(times)):
        if times[i] <= times[i - 1]:
            raise ValueError(f"{where(i)}: times must increase ({times[i]} after {times[i - 1]})")


_COLUMNS = ("t_s", "vn", "ve", "vd")


def load_series_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """CSV with header ``t_s,vn,ve,vd``; rows strictly increasing in time, finite numbers."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise WindError(f"{path}: wind series file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise WindError(f"{path}: cannot read wind series: {exc}") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise WindError(f"{path}: empty wind series (expected header {','.join(_COLUMNS)})")
    header = tuple(c.strip() for c in rows[0])
    if header != _COLUMNS:
        raise WindError(f"{path}: row 1: header must be {','.join(_COLUMNS)}, got {','.join(header)}")
    data = []
    for line_no, row in enumerate(rows[1:], start=2):
        if len(row) != 4:
            raise WindError(f"{path}: row {line_no}: expected 4 columns, got {len(row)}")
        values = []
        for name, cell in zip(_COLUMNS, row, strict=True):
            try:
                val = float(cell)
            except ValueError:
                raise WindError(f"{path}: row {line_no}: {name}: not a number: {cell.strip()!r}") from None
            if not math.isfinite(val):
                raise WindError(f"{path}: row {line_no}: {name}: must be finite")
            values.append(val)
        if data and values[0] <= data[-1][0]:
            raise WindError(
                f"{path}: row {line_no}: t_s: times must increase ({values[0]} after {data[-1][0]})"
            )
        data.append(values)
    if not data:
        raise WindError(f"{path}: no data rows after the header")
    arr = np.array(data, dtype=float)
    return arr[:, 0], arr[:, 1:4]


def dryden_filters(cfg: DrydenConfig, sample_rate_hz: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Discrete (b, a) per gust axis u, v, w, scaled to a stationary std of sigma for unit white input."""
    from scipy import linalg, signal  # only gusty conditions pay for scipy.signal's import (~0.6 s)

    dt = 1.0 / sample_rate_hz
    v = cfg.airspeed_mps
    filters = []
    for axis, (sigma, length) in enumerate(zip(cfg.sigma_uvw_mps, cfg.length_uvw_m, strict=True)):
        tau = length / v
        if axis == 0:
            num, den = [1.0], [tau, 1.0]
        else:
            num, den = [math.sqrt(3.0) * tau, 1.0], [tau * tau, 2.0 * tau, 1.0]
        a_c, b_c, c_c, d_c = signal.tf2ss(num, den)
        a_d, b_d, c_d, d_d, _ = signal.cont2discrete((a_c, b_c, c_c, d_c), dt, method="zoh")
        cov = linalg.solve_discrete_lyapunov(a_d, b_d @ b_d.T)
        std_unit = math.sqrt(float((c_d @ cov @ c_d.T + d_d @ d_d.T)[0, 0]))
        b, a = signal.ss2tf(a_d, b_d, c_d, d_d)
        gain = sigma / std_unit if std_unit > 0.0 else 0.0
        filters.append((np.asarray(b, dtype=float).ravel() * gain, np.asarray(a, dtype=float).ravel()))
    return filters


class WindModel:
    """Deterministic wind for a seed: mean + Dryden gusts (held between samples) + interpolated series."""

    def __init__(self, cfg: WindConfig, seed: int, sample_rate_hz: float = 100.0) -> None:
        if not (sample_rate_hz > 0.0 and math.isfinite(sample_rate_hz)):
            raise ValueError(f"sample_rate_hz: must be > 0, got {sample_rate_hz}")
        self.cfg = cfg
        self.sample_rate_hz = float(sample_rate_hz)
        self._mean = np.asarray(cfg.mean_ned_mps, dtype=float)
        series = cfg.series_arrays()
        self._series_t: list[float] = []  # plain lists: bisect and float maths beat numpy for one lookup
        self._series_vals: list[tuple[float, float, float]] = []
        if series is not None:
            self._series_t = [float(t) for t in series[0]]
            self._series_vals = [(float(a), float(b), float(c)) for a, b, c in series[1]]
        self._gusts = cfg.gusts is not None and max(cfg.gusts.sigma_uvw_mps) > 0.0
        if self._gusts:
            assert cfg.gusts is not None
            self._filters = dryden_filters(cfg.gusts, self.sample_rate_hz)
            self._zi = [np.zeros(len(a) - 1) for _, a in self._filters]
            self._rng = np.random.default_rng(seed)
            heading = math.atan2(self._mean[1], self._mean[0]) if np.hypot(*self._mean[:2]) > 1e-9 else 0.0
            ch, sh = math.cos(heading), math.sin(heading)
            self._uvw_to_ned = np.array([[ch, -sh, 0.0], [sh, ch, 0.0], [0.0, 0.0, 1.0]])
            self._block_start = -_BLOCK_SAMPLES
            self._block_ned = np.zeros((_BLOCK_SAMPLES, 3))
            self._next_block()

    def _next_block(self) -> None:
        from scipy import signal  # imported already by dryden_filters, which built the filters

        noise = self._rng.standard_normal((3, _BLOCK_SAMPLES))
        uvw = np.empty((3, _BLOCK_SAMPLES))
        for i, (b, a) in enumerate(self._filters):
            uvw[i], self._zi[i] = signal.lfilter(b, a, noise[i], zi=self._zi[i])
        self._block_ned = (self._uvw_to_ned @ uvw).T
        self._block_start += _BLOCK_SAMPLES

    def _gust_row(self, t_s: float) -> np.ndarray:
        """The held gust sample at t (a view into the current block)."""
        k = math.floor(t_s * self.sample_rate_hz + 1e-9)
        if k < self._block_start:
            raise ValueError(f"t_s: gusts need non-decreasing time, {t_s} s is before an earlier query")
        while k >= self._block_start + _BLOCK_SAMPLES:
            self._next_block()
        return self._block_ned[k - self._block_start]

    def gust_ned_mps(self, t_s: float) -> np.ndarray:
        return self._gust_row(t_s).copy() if self._gusts else np.zeros(3)

    def _series_tuple(self, t_s: float) -> tuple[float, float, float]:
        """Linear interpolation in plain floats (numpy is slow for one 3-vector), held outside the span."""
        times, values = self._series_t, self._series_vals
        i = bisect.bisect_right(times, t_s)
        if i == 0:
            return values[0]
        if i == len(times):
            return values[-1]
        frac = (t_s - times[i - 1]) / (times[i] - times[i - 1])
        (a0, a1, a2), (b0, b1, b2) = values[i - 1], values[i]
        return (a0 + (b0 - a0) * frac, a1 + (b1 - a1) * frac, a2 + (b2 - a2) * frac)

    def series_ned_mps(self, t_s: float) -> np.ndarray:
        return np.array(self._series_tuple(t_s)) if self._series_t else np.zeros(3)

    @property
    def is_constant(self) -> bool:
        """The mean alone (no gusts, no series): the same velocity at every time."""
        return not self._gusts and not self._series_t

    def velocity_ned_mps(self, t_s: float) -> np.ndarray:
        """Mean + gusts + series at t_s (seconds, non-decreasing across calls when gusts are on)."""
        if not (t_s >= 0.0 and math.isfinite(t_s)):
            raise ValueError(f"t_s: must be finite and >= 0, got {t_s}")
        wind = self._mean + self._gust_row(t_s) if self._gusts else self._mean.copy()
        if self._series_t:
            wind += self._series_tuple(t_s)
        return wind

"""Fit the companion's vehicle model (eq. 1 of the LMPC/NMPC paper) to flight data, or say why it cannot.

* Attitude, per axis: t_dot = (K t_cmd(t - d) + b - t) / tau, the command held between samples (the autopilot
  keeps the last setpoint), simulated from each window's measured start; tau, K and the offset b by least
  squares for each dead time d on a 5 ms grid, the best d kept.
* Vertical: a_z + g = c u_T(t - d_T) cos(roll) cos(pitch) - k_z v_z, so the hover thrust is g / c (the
  autopilot's MPC_THR_HOVER / MOT_THST_HOVER a prior of 10 %), k_z = drag_z / m.
* Horizontal: a_i - c u_T (R e3)_i = -k_i v_i + b_i per world axis (b_i: wind, trim), drag_i = k_i m.
* Noise: each measured signal against its own local polynomial (Savitzky-Golay), corrected for what the
  smoother keeps of white noise, robust (MAD).

Accelerations come from the logged velocity, differentiated by a Savitzky-Golay filter. Confidence intervals
(95 %) are from the Jacobian at the optimum with the residuals' autocorrelation counted (an effective sample
count), and for the dead time from the residual's profile. A parameter the data cannot carry is refused with a
reason (``Refused``): no excitation, too short, saturated.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter, savgol_coeffs, savgol_filter

from companion.model.vehicle_model import GRAVITY_MPS2
from mpcflight.identify.series import FlightSeries, Signal, in_spans

GRID_DT_S = 0.005
MAX_DELAY_S = 0.3
MIN_FLIGHT_S = 5.0
WINDOW_S = 8.0  # a flying span is cut into windows this long, each simulated from its own measured start
# The least command motion (RMS about a 2 s moving mean) that identifies an axis; a hover's own corrections on
# the plant are 0.1-0.3 deg RMS, a doublet of 0.1 rad gives ~2 deg.
MIN_EXCITATION_RAD = {"roll": math.radians(0.6), "pitch": math.radians(0.6), "yaw": math.radians(1.5)}
MIN_THRUST_EXCITATION = 0.005  # normalised thrust RMS about its moving mean
MIN_SPEED_MPS = 0.3  # a drag needs MIN_MOVING_S of flight faster than this along its axis
MIN_MOVING_S = 2.0
DRAG_SPEED_MPS = 1.0  # the linear drag written is the secant at this speed (as mpcflight.identify.step_response's)
SATURATED_THRUST = (0.02, 0.98)
HOVER_PRIOR_REL = 0.10
Z95 = 1.959964


@dataclass(frozen=True)
class Estimate:
    value: float
    ci95: tuple[float, float]
    unit: str = ""


@dataclass(frozen=True)
class Refused:
    parameter: str
    reason: str


@dataclass(frozen=True)
class Fit:
    """One group of parameters fitted together, its quality and, for plotting, measured vs modelled."""

    name: str
    params: dict[str, Estimate]
    residual_rms: float
    r2: float
    n_samples: int
    unit: str
    segments: tuple[str, ...] = ()
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    measured: np.ndarray = field(default_factory=lambda: np.zeros(0))
    modelled: np.ndarray = field(default_factory=lambda: np.zeros(0))
    notes: tuple[str, ...] = ()  # what the fit left out or could not do (outliers, a term not identified)


# ---------------------------------------------------------------------------------------------- helpers
def _effective_n(residuals: np.ndarray) -> float:
    """Samples an autocorrelated residual is worth (AR(1): n (1 - rho) / (1 + rho))."""
    r = residuals - residuals.mean()
    denom = float(r @ r)
    rho = float(r[1:] @ r[:-1]) / denom if denom > 0.0 and len(r) > 2 else 0.0
    rho = min(max(rho, 0.0), 0.999)
    return max(len(r) * (1.0 - rho) / (1.0 + rho), 2.0)


def _covariance(jac: np.ndarray, residuals: np.ndarray) -> np.ndarray:
    n, p = jac.shape
    n_eff = _effective_n(residuals)
    s2 = float(residuals @ residuals) / max(n - p, 1) * (n / n_eff)
    try:
        return np.linalg.inv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:
        return np.full((p, p), np.inf)


def _ci(value: float, var: float) -> tuple[float, float]:
    half = Z95 * math.sqrt(var) if var >= 0.0 and math.isfinite(var) else math.inf
    return value - half, value + half


def _r2(measured: np.ndarray, residuals: np.ndarray) -> float:
    sst = float(np.sum((measured - measured.mean()) ** 2))
    return 1.0 - float(residuals @ residuals) / sst if sst > 0.0 else float("nan")


def _hold(signal: Signal, t_s: np.ndarray, column: int | None = None) -> np.ndarray:
    """The last sample at or before each time (a setpoint held until the next one); the first before it."""
    values = signal.values if column is None else signal.values[:, column]
    idx = np.clip(np.searchsorted(signal.t_s, t_s, side="right") - 1, 0, len(signal) - 1)
    return values[idx]


def _interp(signal: Signal, t_s: np.ndarray, column: int | None = None) -> np.ndarray:
    values = signal.values if column is None else signal.values[:, column]
    return np.interp(t_s, signal.t_s, values)


def _windows(series: FlightSeries, signals: Sequence[Signal]) -> list[np.ndarray]:
    """Uniform time grids over the flying spans, cut to ``WINDOW_S``, inside every signal's coverage."""
    lo = max(float(s.t_s[0]) for s in signals)
    hi = min(float(s.t_s[-1]) for s in signals)
    grids = []
    for t0, t1 in series.airborne:
        a, b = max(t0, lo) + MAX_DELAY_S, min(t1, hi)
        while b - a >= 1.0:
            end = min(a + WINDOW_S, b)
            if b - end < 0.5 * WINDOW_S and end < b:
                end = b  # no stub window at the end
            grids.append(np.arange(a, end, GRID_DT_S))
            a = end
    return grids


def _moving_rms(values: np.ndarray, dt_s: float, width_s: float = 2.0) -> float:
    n = max(round(width_s / dt_s), 3)
    kernel = np.ones(n) / n
    trend = np.convolve(values, kernel, mode="same")
    core = slice(n, len(values) - n) if len(values) > 2 * n + 10 else slice(None)
    return float(np.sqrt(np.mean((values - trend)[core] ** 2)))


def _robust_lstsq(a_mat: np.ndarray, b_vec: np.ndarray, passes: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Least squares without the outliers (|residual| over 4 robust sigma: a touchdown, a telemetry glitch,
    ground contact inside a span), refitted until the kept set settles. Returns the coefficients and the mask
    of kept rows."""
    keep = np.ones(len(b_vec), dtype=bool)
    coef = np.zeros(a_mat.shape[1])
    for _ in range(passes):
        coef, *_ = np.linalg.lstsq(a_mat[keep], b_vec[keep], rcond=None)
        r = a_mat @ coef - b_vec
        sigma = 1.4826 * float(np.median(np.abs(r[keep] - np.median(r[keep]))))
        new = np.abs(r) <= 4.0 * max(sigma, 1e-9)
        if np.array_equal(new, keep) or new.sum() < a_mat.shape[1] + 10:
            break
        keep = new
    return coef, keep


def _robust_fit(a_mat: np.ndarray, b_vec: np.ndarray, tt: list[np.ndarray],
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[np.ndarray], int]:
    """``_robust_lstsq`` and the covariance on the rows kept: coefficients, covariance, the kept rows, right-hand
    side and times, and how many rows were left out."""
    coef, keep = _robust_lstsq(a_mat, b_vec)
    a_kept, b_kept = a_mat[keep], b_vec[keep]
    cov = _covariance(a_kept, a_kept @ coef - b_kept)
    return coef, cov, a_kept, b_kept, [np.concatenate(tt)[keep]], int(np.count_nonzero(~keep))


# ---------------------------------------------------------------------------------------------- attitude
AXES = ("roll", "pitch", "yaw")


def _first_order(u: np.ndarray, y0: float, tau_s: float, gain: float, offset: float, relative: bool) -> np.ndarray:
    """Exact ZOH discretisation of t_dot = (K u + b - t) / tau on the grid (lfilter: one C loop).

    For yaw (``relative``) the gain acts on the command's change from the window's first value u0,
    t_dot = (u0 + K (u - u0) + b - t) / tau, as in a step from rest (how ``mpcflight.identify.step_response`` and a
    doublet measure it): a heading of 1.6 rad is no 1.6 rad step. Roll and pitch are steps from level."""
    a = math.exp(-GRID_DT_S / tau_s)
    drive = (u[0] + gain * (u - u[0]) if relative else gain * u) + offset
    y, _ = lfilter([0.0, 1.0 - a], [1.0, -a], drive, zi=[y0])  # y[0] = y0, y[k+1] = a y[k] + (1 - a) drive[k]
    return y


def fit_attitude_axis(
    series_list: Sequence[FlightSeries], axis: str, max_delay_s: float = MAX_DELAY_S
) -> Fit | Refused:
    col = AXES.index(axis)
    name = f"{axis} attitude"
    windows: list[tuple[np.ndarray, FlightSeries]] = []
    # the whole airborne flight, not only the pulses' windows: on the plant the pulses alone gave the same
    # tau within their (3x wider) intervals, and a log without pulses must identify the same way
    for s in series_list:
        if len(s.att_cmd_rad) < 10 or len(s.att_rad) < 10:
            continue
        windows += [(g, s) for g in _windows(s, [s.att_cmd_rad, s.att_rad])]
    total_s = sum(len(g) * GRID_DT_S for g, _ in windows)
    if total_s < MIN_FLIGHT_S:
        return Refused(name, f"only {total_s:.1f} s of flight with both setpoints and attitude (needs "
                             f"{MIN_FLIGHT_S:g} s)")
    y_meas = [_interp(s.att_rad, g, col) for g, s in windows]
    u_now = np.concatenate([_hold(s.att_cmd_rad, g, col) for g, s in windows])
    excitation = _moving_rms(u_now, GRID_DT_S)
    if excitation < MIN_EXCITATION_RAD[axis]:
        return Refused(name, f"no excitation: the {axis} setpoint moved {math.degrees(excitation):.2f} deg RMS "
                             f"(needs {math.degrees(MIN_EXCITATION_RAD[axis]):.1f}): fly the identification "
                             "mission's doublets")
    y_all = np.concatenate(y_meas)

    def solve(delay_s: float, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        u_del = [_hold(s.att_cmd_rad, g - delay_s, col) for g, s in windows]

        def residual(x: np.ndarray) -> np.ndarray:
            tau, gain, off = x
            return np.concatenate([_first_order(u, y[0], tau, gain, off, axis == "yaw") - y
                                   for u, y in zip(u_del, y_meas, strict=True)])

        res = least_squares(residual, x0, bounds=([0.01, 0.2, -0.5], [2.0, 2.0, 0.5]), x_scale=[0.1, 1.0, 0.01])
        return res.x, res.fun, res.jac

    delays = np.arange(0.0, max_delay_s + 1e-9, GRID_DT_S)
    x = np.array([0.15, 1.0, 0.0])
    ssr = np.full(len(delays), np.inf)
    best: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None
    # coarse pass every 4th delay, then every delay around the best
    for pass_idx in (np.arange(0, len(delays), 4), None):
        if pass_idx is None:
            k0 = int(np.argmin(ssr))
            pass_idx = np.arange(max(k0 - 4, 0), min(k0 + 5, len(delays)))
        for k in pass_idx:
            if math.isfinite(ssr[k]):
                continue
            xk, fun, jac = solve(float(delays[k]), x)
            ssr[k] = float(fun @ fun)
            if best is None or ssr[k] < ssr[best[0]]:
                best = (int(k), xk, fun, jac)
                x = xk
    assert best is not None
    k_best, x_best, fun, jac = best
    cov = _covariance(jac, fun)
    n_eff = _effective_n(fun)
    s2 = ssr[k_best] / max(len(fun) - 3, 1)
    # dead time: the delays whose residual is within chi2(1, 95 %) of the best, on the effective sample count
    within = np.isfinite(ssr) & ((ssr - ssr[k_best]) / s2 * (n_eff / len(fun)) <= Z95**2)
    delay_lo = float(delays[within].min()) if within.any() else float(delays[k_best])
    delay_hi = float(delays[within].max()) if within.any() else float(delays[k_best])
    tau, gain, offset = (float(v) for v in x_best)
    params = {
        "tau_s": Estimate(tau, _ci(tau, cov[0, 0]), "s"),
        "gain": Estimate(gain, _ci(gain, cov[1, 1])),
        "delay_s": Estimate(float(delays[k_best]), (delay_lo - GRID_DT_S / 2, delay_hi + GRID_DT_S / 2), "s"),
        "offset_rad": Estimate(offset, _ci(offset, cov[2, 2]), "rad"),
    }
    segs = _segments_of(series_list, axis)
    t_plot, meas_plot, model_plot = _plot_window(series_list, windows, y_meas, fun, segs)
    return Fit(name, params, float(np.sqrt(np.mean(fun**2))), _r2(y_all, fun), len(fun), "rad",
               tuple(segs), t_plot, meas_plot, model_plot)


def _segments_of(series_list: Sequence[FlightSeries], prefix: str) -> list[str]:
    return [seg.name for s in series_list for seg in s.segments if seg.name.startswith(prefix + "_")]


def _plot_window(series_list: Sequence[FlightSeries], windows: list[tuple[np.ndarray, FlightSeries]],
                 y_meas: list[np.ndarray], residual: np.ndarray, segs: list[str],
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measured and modelled over the window holding the first named excitation (else the first window)."""
    first = next((seg for s in series_list for seg in s.segments if seg.name in segs), None)
    offset = 0
    for (grid, _), y in zip(windows, y_meas, strict=True):
        n = len(grid)
        if first is None or grid[0] <= first.t0_s <= grid[-1]:
            keep = slice(None)
            if first is not None:
                keep = (grid >= first.t0_s - 1.0) & (grid <= first.t1_s + 2.0)
            model = y + residual[offset:offset + n]
            return grid[keep], y[keep], model[keep]
        offset += n
    return np.zeros(0), np.zeros(0), np.zeros(0)


# ---------------------------------------------------------------------------------------------- translation
@dataclass(frozen=True)
class _Kinematics:
    """Uniform-grid velocity, acceleration, attitude and thrust setpoint over the flying spans."""

    t_s: np.ndarray
    vel_enu_mps: np.ndarray
    acc_enu_mps2: np.ndarray
    body_z_enu: np.ndarray
    thrust_cmd: np.ndarray
    valid: np.ndarray


def _kinematics(series: FlightSeries, thrust_delay_s: float) -> _Kinematics | None:
    vel = series.vel_enu_mps
    if len(vel) < 20 or len(series.att_rad) < 10 or len(series.thrust_cmd) < 10:
        return None
    dt = float(np.median(np.diff(vel.t_s)))
    if not dt > 0.0:
        return None
    t = np.arange(vel.t_s[0], vel.t_s[-1], dt)
    v = np.column_stack([_interp(vel, t, i) for i in range(3)])
    width = max(round(0.25 / dt) | 1, 5)
    acc = savgol_filter(v, width, 2, deriv=1, delta=dt, axis=0)
    att = np.column_stack([_interp(series.att_rad, t, i) for i in range(3)])
    roll, pitch, yaw = att.T
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    body_z = np.column_stack([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr])
    thrust = _hold(series.thrust_cmd, t - thrust_delay_s)
    # a gap in the telemetry (longer than 3 samples) is no evidence: no derivative across it
    gaps = np.interp(t, vel.t_s[1:], np.diff(vel.t_s)) > 3.0 * dt
    valid = in_spans(series.airborne, t) & ~gaps & (t >= series.thrust_cmd.t_s[0] + thrust_delay_s)
    valid &= (thrust > SATURATED_THRUST[0]) & (thrust < SATURATED_THRUST[1])
    edge = width // 2 + 1
    valid[:edge] = False
    valid[-edge:] = False
    return _Kinematics(t, v, acc, body_z, thrust, valid)


def _regression_rows(
    series_list: Sequence[FlightSeries], thrust_delay_s: float,
    build: Callable[[_Kinematics, np.ndarray], tuple[np.ndarray, np.ndarray]],
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Each log's regressor rows and right-hand side over its valid samples, with their times."""
    rows, rhs, tt = [], [], []
    for s in series_list:
        kin = _kinematics(s, thrust_delay_s)
        if kin is None:
            continue
        a_mat, b_vec = build(kin, kin.valid)
        rows.append(a_mat)
        rhs.append(b_vec)
        tt.append(kin.t_s[kin.valid])
    return rows, rhs, tt


THRUST_DELAYS_S = np.arange(0.0, 0.2 + 1e-9, 0.01)
THRUST_DELAY_S = 0.03  # assumed when the logs cannot say (a motor lag of 25 ms plus a tick)


def fit_thrust_delay(series_list: Sequence[FlightSeries]) -> Estimate | None:
    """The thrust's dead time: the delay of the thrust setpoint that best explains the vertical acceleration
    (a_z + g against u_T(t - d) cos(roll) cos(pitch) and v_z), on one sample set for every delay; None when
    the logs have no vertical evidence. Not the attitude's: a transport delay is in both, an attitude loop's
    own lag only in the attitude."""
    data = []
    for s in series_list:
        kin = _kinematics(s, float(THRUST_DELAYS_S[-1]))
        if kin is None:
            continue
        held = [_hold(s.thrust_cmd, kin.t_s - d) for d in THRUST_DELAYS_S]
        mask = kin.valid.copy()
        for h in held:
            mask &= (h > SATURATED_THRUST[0]) & (h < SATURATED_THRUST[1])
        data.append((kin, held, mask))
    if not data or sum(int(m.sum()) for _, _, m in data) < 200:
        return None
    def rows(j: int) -> np.ndarray:
        return np.vstack([np.column_stack([h[j][m] * k.body_z_enu[m, 2], -k.vel_enu_mps[m, 2]]) for k, h, m in data])

    b_vec = np.concatenate([k.acc_enu_mps2[m, 2] + GRAVITY_MPS2 for k, _, m in data])
    _, keep = _robust_lstsq(rows(0), b_vec)  # one outlier set for every delay: the residuals compare
    ssr, n, resid_best = [], 0, np.zeros(0)
    for j in range(len(THRUST_DELAYS_S)):
        a_mat = rows(j)[keep]
        coef = np.linalg.lstsq(a_mat, b_vec[keep], rcond=None)[0]
        r = a_mat @ coef - b_vec[keep]
        ssr.append(float(r @ r))
        n = len(r)
        if ssr[-1] == min(ssr):
            resid_best = r
    ssr_arr = np.asarray(ssr)
    k = int(np.argmin(ssr_arr))
    s2 = ssr_arr[k] / max(n - 2, 1)
    within = (ssr_arr - ssr_arr[k]) / s2 * (_effective_n(resid_best) / n) <= Z95**2
    step = float(THRUST_DELAYS_S[1] - THRUST_DELAYS_S[0])
    return Estimate(float(THRUST_DELAYS_S[k]), (float(THRUST_DELAYS_S[within].min()) - step / 2,
                                                float(THRUST_DELAYS_S[within].max()) + step / 2), "s")


def fit_vertical(series_list: Sequence[FlightSeries], thrust_delay_s: float = THRUST_DELAY_S,
                 speed_mps: float = DRAG_SPEED_MPS) -> Fit | Refused:
    """Hover thrust (and vertical drag, as ``fit_horizontal_drag``) from the vertical acceleration against
    thrust and tilt."""
    name = "vertical"
    def vertical_rows(kin: _Kinematics, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        vz = kin.vel_enu_mps[m, 2]
        return (np.column_stack([kin.thrust_cmd[m] * kin.body_z_enu[m, 2], -vz, -vz * np.abs(vz)]),
                kin.acc_enu_mps2[m, 2] + GRAVITY_MPS2)

    rows, rhs, tt = _regression_rows(series_list, thrust_delay_s, vertical_rows)
    n = sum(len(r) for r in rhs)
    if not n or sum(len(t) * float(np.median(np.diff(t))) for t in tt if len(t) > 1) < MIN_FLIGHT_S:
        return Refused("hover_thrust", f"too short: under {MIN_FLIGHT_S:g} s of unsaturated flight with thrust, "
                                       "attitude and velocity")
    a_mat, b_vec = np.vstack(rows), np.concatenate(rhs)
    thrust_excitation = float(np.std(a_mat[:, 0]))
    notes = []
    moving_s = _moving_s(a_mat[:, 1], np.concatenate(tt))
    if moving_s < MIN_MOVING_S or thrust_excitation < MIN_THRUST_EXCITATION:
        # without vertical motion the drag term is not identified: left out of the fit (the model keeps its own)
        notes.append(f"vertical drag: no excitation ({moving_s:.1f} s faster than {MIN_SPEED_MPS} m/s "
                        f"vertically, needs {MIN_MOVING_S:g} s)")
        a_mat = a_mat[:, :1]
        quadratic = False
    else:
        a_mat, quadratic, note = _drag_terms(a_mat, 1, speed_mps)
        if note:
            notes.append(f"vertical {note}")
    coef, cov, a_mat, b_vec, tt, trimmed = _robust_fit(a_mat, b_vec, tt)
    residual = a_mat @ coef - b_vec
    c, var_c = float(coef[0]), float(cov[0, 0])
    if not c > 0.0:
        return Refused("hover_thrust", f"the vertical acceleration does not follow the thrust (gain {c:.3f})")
    prior = _hover_prior(series_list)
    hover_evidence = GRAVITY_MPS2 / c
    var_hover = var_c * (GRAVITY_MPS2 / c**2) ** 2
    hover, var_post = hover_evidence, var_hover
    if prior is not None:
        var_prior = (HOVER_PRIOR_REL * prior[1]) ** 2
        hover = (hover_evidence / var_hover + prior[1] / var_prior) / (1.0 / var_hover + 1.0 / var_prior)
        var_post = 1.0 / (1.0 / var_hover + 1.0 / var_prior)
    params = {"hover_thrust": Estimate(hover, _ci(hover, var_post)),
              "hover_thrust_evidence": Estimate(hover_evidence, _ci(hover_evidence, var_hover))}
    if prior is not None:
        params[f"prior_{prior[0]}"] = Estimate(prior[1], (prior[1], prior[1]))
    if a_mat.shape[1] > 1:
        params["drag_z_per_kg"] = _secant(coef, cov, 1, speed_mps, quadratic)
    if trimmed:
        notes.append(f"{trimmed} outlying samples left out")
    t_all = np.concatenate(tt)
    keep = slice(0, min(len(t_all), 2000))
    return Fit(name, params, float(np.sqrt(np.mean(residual**2))), _r2(b_vec, residual), len(b_vec), "m/s²",
               tuple(_segments_of(series_list, "thrust")), t_all[keep], b_vec[keep] - GRAVITY_MPS2,
               (a_mat @ coef)[keep] - GRAVITY_MPS2, tuple(notes))


def _moving_s(vel: np.ndarray, t_s: np.ndarray) -> float:
    """Seconds of samples faster than ``MIN_SPEED_MPS`` (the grid's own step per sample)."""
    if len(t_s) < 2:
        return 0.0
    return float(np.count_nonzero(np.abs(vel) > MIN_SPEED_MPS)) * float(np.median(np.diff(t_s)))


def _hover_prior(series_list: Sequence[FlightSeries]) -> tuple[str, float] | None:
    found = [s.hover_thrust_param for s in series_list if s.hover_thrust_param is not None]
    return found[0] if found else None


def _drag_terms(a_mat: np.ndarray, i_lin: int, speed_mps: float) -> tuple[np.ndarray, bool, str | None]:
    """Keep the quadratic drag column (after the linear one at ``i_lin``) only if the flight reached the speed
    the secant is for: below it the curvature is not seen, and extrapolating it is worse than a linear fit."""
    fastest = float(np.percentile(np.abs(a_mat[:, i_lin]), 99))
    if fastest >= 0.8 * speed_mps:
        return a_mat, True, None
    note = f"drag linear: speeds only up to {fastest:.2f} m/s, under the {speed_mps:g} m/s it is written for"
    return np.delete(a_mat, i_lin + 1, axis=1), False, note


def _secant(coef: np.ndarray, cov: np.ndarray, i_lin: int, speed_mps: float, quadratic: bool) -> Estimate:
    """The linear model's drag for a drag k1 v + k2 v|v|: its secant k1 + k2 v at ``speed_mps``."""
    grad = np.zeros(len(coef))
    grad[i_lin] = 1.0
    if quadratic:
        grad[i_lin + 1] = speed_mps
    value = float(grad @ coef)
    return Estimate(value, _ci(value, float(grad @ cov @ grad)), "1/s")


def fit_horizontal_drag(series_list: Sequence[FlightSeries], hover_thrust: float, axis: int,
                        thrust_delay_s: float = THRUST_DELAY_S,
                        speed_mps: float = DRAG_SPEED_MPS) -> Fit | Refused:
    """Drag per kg along world axis ``axis`` (0 = x east, 1 = y north): a - c u (R e3) = -k1 v - k2 v|v| + b,
    reported as the secant k1 + k2 ``speed_mps`` (eq. 1's drag is linear: right at the speed it is fitted for;
    a plain linear fit would be right at no stated speed, and 9 % low at 1 m/s on the plant's drag)."""
    label = "xyz"[axis]
    name = f"drag {label}"
    c = GRAVITY_MPS2 / hover_thrust
    def drag_rows(kin: _Kinematics, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = kin.vel_enu_mps[m, axis]
        return (np.column_stack([-v, -v * np.abs(v), np.ones(int(m.sum()))]),
                kin.acc_enu_mps2[m, axis] - c * kin.thrust_cmd[m] * kin.body_z_enu[m, axis])

    rows, rhs, tt = _regression_rows(series_list, thrust_delay_s, drag_rows)
    if not rhs or sum(len(r) for r in rhs) < 50:
        return Refused(f"drag_{label}", "too short: no unsaturated flight with thrust, attitude and velocity")
    a_mat, b_vec = np.vstack(rows), np.concatenate(rhs)
    moving_s = _moving_s(a_mat[:, 0], np.concatenate(tt))
    if moving_s < MIN_MOVING_S:
        return Refused(f"drag_{label}", f"no excitation: {moving_s:.1f} s faster than {MIN_SPEED_MPS} m/s along "
                                        f"{label} (needs {MIN_MOVING_S:g} s): fly the identification mission's "
                                        "legs (leg_m > 0)")
    a_mat, quadratic, note = _drag_terms(a_mat, 0, speed_mps)
    coef, cov, a_mat, b_vec, tt, trimmed = _robust_fit(a_mat, b_vec, tt)
    residual = a_mat @ coef - b_vec
    params = {f"drag_{label}_per_kg": _secant(coef, cov, 0, speed_mps, quadratic),
              f"drag_{label}_lin_per_kg": Estimate(float(coef[0]), _ci(float(coef[0]), float(cov[0, 0])), "1/s")}
    if quadratic:
        params[f"drag_{label}_quad_per_kg"] = Estimate(float(coef[1]), _ci(float(coef[1]), float(cov[1, 1])), "1/m")
    params[f"bias_{label}_mps2"] = Estimate(float(coef[-1]), _ci(float(coef[-1]), float(cov[-1, -1])), "m/s²")
    notes = [n for n in (note, f"{trimmed} outlying samples left out" if trimmed else None) if n]
    t_all = np.concatenate(tt)
    keep = slice(0, min(len(t_all), 4000))
    return Fit(name, params, float(np.sqrt(np.mean(residual**2))), _r2(b_vec, residual), len(b_vec), "m/s²",
               (), t_all[keep], b_vec[keep], (a_mat @ coef)[keep], tuple(notes))


# ---------------------------------------------------------------------------------------------- noise
def measurement_noise(series_list: Sequence[FlightSeries]) -> dict[str, Estimate]:
    """1 sigma of each fused measurement's white noise: its residual about a local cubic over ~0.3 s."""
    out: dict[str, Estimate] = {}
    for key, pick, unit in (("position_m", lambda s: s.pos_enu_m, "m"),
                            ("velocity_mps", lambda s: s.vel_enu_mps, "m/s"),
                            ("attitude_rad", lambda s: s.att_rad, "rad")):
        sigmas, counts = [], []
        for s in series_list:
            sig = pick(s)
            if len(sig) < 50:
                continue
            dt = float(np.median(np.diff(sig.t_s)))
            mask = in_spans(s.airborne, sig.t_s) & np.append(np.diff(sig.t_s) < 1.5 * dt, False)
            values = sig.values[mask][:, :2] if key == "attitude_rad" else sig.values[mask]
            width = max(round(0.3 / dt) | 1, 7)
            if len(values) < 5 * width:
                continue
            smooth = savgol_filter(values, width, 3, axis=0)
            h0 = float(savgol_coeffs(width, 3)[width // 2])
            resid = (values - smooth) / math.sqrt(1.0 - h0)
            mad = np.median(np.abs(resid - np.median(resid, axis=0)), axis=0) * 1.4826
            sigmas.append(float(np.sqrt(np.mean(mad**2))))
            counts.append(len(values))
        if sigmas:
            sigma = float(np.average(sigmas, weights=counts))
            n = sum(counts)
            out[key] = Estimate(sigma, (sigma * (1 - Z95 / math.sqrt(2 * n)), sigma * (1 + Z95 / math.sqrt(2 * n))),
                                unit)
    return out

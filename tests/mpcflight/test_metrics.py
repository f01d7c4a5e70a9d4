"""Flight metrics on data with known answers, and the flight summary of a synthetic merged log."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from flightcore.frames import enu_to_ned
from flightcore.runlog import RunLog
from mpcflight.analysis.metrics import (
    error_stats,
    position_errors,
    rmse,
    solve_time_stats,
    step_response,
)
from mpcflight.analysis.summary import format_summary, summarize
from mpcflight.logread import LogError, merge_logs

# --------------------------------------------------------------------------------------------- errors


def test_constant_3cm_offset_gives_rmse_3cm() -> None:
    t = np.linspace(0.0, 10.0, 401)
    ref = np.column_stack([np.sin(t), np.cos(t), 1.0 + 0.1 * t])
    true = ref + np.array([0.0, 0.03, 0.0])
    errors = position_errors(t, ref, t, true)
    assert rmse(errors) == pytest.approx(0.03, abs=1e-12)
    stats = error_stats(errors)
    assert stats.count == 401
    assert (stats.mean_m, stats.max_m) == (pytest.approx(0.03), pytest.approx(0.03))
    assert stats.std_m == pytest.approx(0.0, abs=1e-12)
    assert stats.axis_mean_m == pytest.approx((0.0, 0.03, 0.0))
    assert stats.axis_rmse_m == pytest.approx((0.0, 0.03, 0.0))


def test_rmse_is_of_the_norm_not_per_axis_average() -> None:
    errors = np.array([[0.03, 0.04, 0.0], [0.0, 0.0, 0.0]])  # norms 5 cm and 0
    assert rmse(errors) == pytest.approx(math.sqrt((0.05**2 + 0.0) / 2))
    stats = error_stats(errors)
    assert stats.mean_m == pytest.approx(0.025)
    assert stats.std_m == pytest.approx(0.025)
    assert stats.max_m == pytest.approx(0.05)
    assert stats.axis_max_abs_m == pytest.approx((0.03, 0.04, 0.0))
    assert rmse([0.3, -0.4]) == pytest.approx(math.sqrt((0.09 + 0.16) / 2))  # 1-D: scalar errors


def test_true_position_is_interpolated_linearly_at_reference_times() -> None:
    t_true = np.array([0.0, 1.0, 2.0])
    p_true = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 0.0], [1.0, 2.0, 4.0]])
    t_ref = np.array([0.25, 1.0, 1.5])
    p_ref = np.zeros((3, 3))
    errors = position_errors(t_ref, p_ref, t_true, p_true)
    np.testing.assert_allclose(errors, [[0.25, 0.5, 0.0], [1.0, 2.0, 0.0], [1.0, 2.0, 2.0]])


def test_position_errors_reject_bad_input_by_name() -> None:
    t = np.array([0.0, 1.0])
    p = np.zeros((2, 3))
    with pytest.raises(ValueError, match="t_ref_s spans"):
        position_errors(np.array([1.5]), np.zeros((1, 3)), t, p)
    with pytest.raises(ValueError, match="t_true_s must be strictly increasing"):
        position_errors(t, p, np.array([0.0, 0.0]), p)
    with pytest.raises(ValueError, match="pos_true_enu_m has a non-finite value at index 1"):
        position_errors(t, p, t, np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="pos_ref_enu_m must have shape"):
        position_errors(t, np.zeros((3, 3)), t, p)
    with pytest.raises(ValueError, match="errors_m"):
        rmse(np.zeros((0, 3)))


# --------------------------------------------------------------------------------------------- solver timing


def test_solve_time_stats_of_1_to_100_ms() -> None:
    times = np.arange(1, 101) * 1e-3
    stats = solve_time_stats(times, deadline_s=0.095)
    assert stats.count == 100
    assert stats.mean_s == pytest.approx(50.5e-3)
    assert stats.std_s == pytest.approx(math.sqrt((100**2 - 1) / 12) * 1e-3)  # discrete uniform
    assert stats.p50_s == pytest.approx(50.5e-3)
    assert stats.p99_s == pytest.approx(99.01e-3)  # rank 0.99 * 99 = 98.01 between 99 and 100 ms
    assert stats.max_s == pytest.approx(100e-3)
    assert stats.deadline_misses == 5
    assert solve_time_stats(times).deadline_misses is None
    with pytest.raises(ValueError, match="solve_times_s has a non-finite value at index 2"):
        solve_time_stats([0.001, 0.002, float("nan")])
    with pytest.raises(ValueError, match="deadline_s"):
        solve_time_stats(times, deadline_s=0.0)


# --------------------------------------------------------------------------------------------- step response


def test_piecewise_linear_step_with_20_percent_overshoot() -> None:
    # step at t = 1: ramp 0 -> 1.2 over [1, 2], back to 1.0 over [2, 3], then flat
    t = np.linspace(0.0, 5.0, 5001)
    y = np.interp(t, [0.0, 1.0, 2.0, 3.0, 5.0], [0.0, 0.0, 1.2, 1.0, 1.0])
    m = step_response(t, y, initial=0.0, target=1.0, t_step_s=1.0)
    assert m.overshoot_pct == pytest.approx(20.0)
    assert m.rise_time_s == pytest.approx(0.8 / 1.2)  # 10 % at 1 + 0.1/1.2, 90 % at 1 + 0.9/1.2
    assert m.settling_time_s == pytest.approx(1.9)  # 1.2 - 0.2 (t - 2) <= 1.02 from t = 2.9


def test_first_order_response_matches_the_closed_form() -> None:
    tau = 0.3
    t = np.linspace(0.0, 5.0, 50001)
    for initial, target in ((0.0, 2.0), (5.0, 1.0)):  # up and down
        y = target + (initial - target) * np.exp(-t / tau)
        m = step_response(t, y, initial=initial, target=target)
        assert m.overshoot_pct == 0.0
        assert m.rise_time_s == pytest.approx(tau * math.log(9.0), rel=1e-6)
        assert m.settling_time_s == pytest.approx(tau * math.log(50.0), rel=1e-6)


def test_second_order_response_designed_for_20_percent_overshoot() -> None:
    zeta = -math.log(0.2) / math.sqrt(math.pi**2 + math.log(0.2) ** 2)
    wn = 4.0
    wd = wn * math.sqrt(1.0 - zeta**2)

    def y(t: float | np.ndarray) -> float | np.ndarray:
        return 1.0 - np.exp(-zeta * wn * t) * (
            np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t)
        )

    t = np.linspace(0.0, 6.0, 60001)
    m = step_response(t, y(t), initial=0.0, target=1.0)
    assert m.overshoot_pct == pytest.approx(20.0, abs=1e-3)
    t_peak = math.pi / wd
    rise = brentq(lambda s: y(s) - 0.9, 0.0, t_peak) - brentq(lambda s: y(s) - 0.1, 0.0, t_peak)
    assert m.rise_time_s == pytest.approx(rise, abs=1e-6)
    assert m.settling_time_s is not None and m.settling_time_s > t_peak


def test_step_response_that_never_gets_there() -> None:
    t = np.linspace(0.0, 1.0, 101)
    m = step_response(t, 0.5 * t, initial=0.0, target=1.0)
    assert m.rise_time_s is None and m.settling_time_s is None and m.overshoot_pct == 0.0
    with pytest.raises(ValueError, match="differ"):
        step_response(t, t, initial=1.0, target=1.0)
    with pytest.raises(ValueError, match="response must have the shape"):
        step_response(t, t[:-1], initial=0.0, target=1.0)


# --------------------------------------------------------------------------------------------- summary

NS = 1_000_000_000
TRACK_OFFSET_ENU_M = np.array([0.03, -0.04, 0.0])  # |.| = 5 cm during "track"
OTHER_OFFSET_ENU_M = np.array([0.2, 0.0, 0.0])  # elsewhere: must not count as tracking error
EST_OFFSET_ENU_M = np.array([0.0, 0.0, 0.01])


def _phase(t: float) -> str:
    if t < 1.0:
        return "takeoff"
    if t < 2.0:
        return "start_hold"
    if t < 6.0:
        return "track"
    if t < 7.0:
        return "end_hold"
    return "land"


def _ref_enu(t: float, hover: bool) -> np.ndarray:
    """Piecewise linear with breaks on both sample grids, so linear interpolation of truth is exact."""
    if hover:
        return np.array([1.0, 2.0, 3.0]) if t >= 1.0 else np.array([1.0, 2.0, 3.0 * t])
    if t < 1.0:
        return np.array([0.0, 0.0, t])
    x = 0.5 * min(max(t - 2.0, 0.0), 4.0)
    return np.array([x, 0.25 * x, 1.0])


def _write_flight(tmp_path: Path, *, hover: bool = False) -> tuple[Path, Path]:
    plant, comp = tmp_path / "plant.mcap", tmp_path / "companion.mcap"
    with RunLog(plant) as log:
        for i in range(801):  # 100 Hz truth over [0, 8] s
            t_ns = i * 10_000_000
            t = t_ns / NS
            offset = TRACK_OFFSET_ENU_M if _phase(t) == "track" else OTHER_OFFSET_ENU_M
            if hover:
                offset = np.array([0.0, 0.0, 0.02]) if t >= 1.0 else np.zeros(3)
            pos_enu = _ref_enu(t, hover) + offset
            log.log(
                "/plant/truth",
                t_ns,
                {
                    "t_s": t,
                    "pos_ned_m": enu_to_ned(pos_enu),
                    "vel_ned_mps": np.zeros(3),
                    "q_frd_ned": np.array([1.0, 0.0, 0.0, 0.0]),
                    "omega_frd_radps": np.zeros(3),
                    "wind_ned_mps": np.zeros(3),
                    "on_ground": t < 0.5,
                },
            )
        log.log("/plant/events", 0, {"t_s": 0.0, "kind": "arm", "message": "armed"})
    with RunLog(comp) as log:
        for k in range(320):  # 40 Hz over [0, 8) s
            t_ns = k * 25_000_000
            t = t_ns / NS
            ref = _ref_enu(t, hover)
            moving = not hover and _phase(t) == "track"
            log.log(
                "/companion/reference",
                t_ns,
                {
                    "t_s": t,
                    "pos_enu_m": ref,
                    "vel_enu_mps": np.array([0.5, 0.125, 0.0]) if moving else np.zeros(3),
                    "acc_enu_mps2": np.zeros(3),
                    "yaw_rad": 0.0,
                    "phase": _phase(t),
                },
            )
            level = 1 if 100 <= k < 105 else 2 if 200 <= k < 202 else 0
            log.log(
                "/companion/control",
                t_ns,
                {
                    "t_s": t,
                    "controller": "lmpc",
                    "status": "solved",
                    "solve_time_s": 0.002 if k % 2 == 0 else 0.004,
                    "iterations": 5,
                    "fallback_level": level,
                    "fallback_reason": {1: "solver_failed", 2: "stale"}.get(level, ""),
                    "deadline_miss": k in (10, 20, 30),
                    "thrust_n": 15.2,
                    "thrust_norm": 0.5,
                    "att_cmd_rad": np.zeros(3),
                },
            )
            truth_now = ref + (TRACK_OFFSET_ENU_M if _phase(t) == "track" else OTHER_OFFSET_ENU_M)
            if hover:
                truth_now = ref + (np.array([0.0, 0.0, 0.02]) if t >= 1.0 else np.zeros(3))
            log.log(
                "/companion/estimate",
                t_ns,
                {
                    "t_s": t,
                    "pos_enu_m": truth_now - EST_OFFSET_ENU_M,
                    "vel_enu_mps": np.zeros(3),
                    "att_rad": np.zeros(3),
                    "dist_enu_n": np.zeros(3),
                    "cov_diag": np.full(12, 1e-3),
                },
            )
        log.log("/companion/events", 7_000_000_000, {"t_s": 7.0, "kind": "phase", "message": "land"})
    return plant, comp


def test_summary_of_a_synthetic_flight(tmp_path: Path) -> None:
    plant, comp = _write_flight(tmp_path)
    merged = merge_logs([plant, comp], tmp_path / "run.mcap")
    s = summarize(merged)
    assert s.log_complete and s.incomplete_parts == ()
    assert s.duration_s == pytest.approx(8.0)
    assert not s.is_hover and s.hover is None
    assert s.track is not None
    assert s.track.count == 160  # 4 s of track phase at 40 Hz
    assert s.track.rmse_m == pytest.approx(0.05, abs=1e-9)
    assert s.track.mean_m == pytest.approx(0.05, abs=1e-9)
    assert s.track.max_m == pytest.approx(0.05, abs=1e-9)
    assert s.track.axis_mean_m == pytest.approx(tuple(TRACK_OFFSET_ENU_M), abs=1e-9)
    assert s.track_duration_s == pytest.approx(4.0 - 0.025)
    assert s.estimate is not None and s.estimate.rmse_m == pytest.approx(0.01, abs=1e-9)
    assert s.solve is not None
    assert s.solve.mean_s == pytest.approx(0.003) and s.solve.max_s == pytest.approx(0.004)
    assert s.control_ticks == 320 and s.deadline_misses == 3
    assert s.controllers == {"lmpc": 320}
    assert s.fallbacks == {1: 5, 2: 2}
    assert s.fallback_reasons == {"solver_failed": 5, "stale": 2}
    assert [(e.kind, e.source) for e in s.events] == [
        ("arm", "/plant/events"),
        ("phase", "/companion/events"),
    ]
    assert s.warnings == ()
    text = format_summary(s)
    assert "RMSE 5.0 cm" in text and "complete" in text and "level 1: 5" in text


def test_summary_of_a_hover(tmp_path: Path) -> None:
    plant, comp = _write_flight(tmp_path, hover=True)
    s = summarize(merge_logs([plant, comp], tmp_path / "run.mcap"))
    assert s.is_hover
    assert s.hover is not None
    assert s.hover.count == 240  # start_hold + track + end_hold, [1, 7) s at 40 Hz
    assert s.hover.rmse_m == pytest.approx(0.02, abs=1e-9)
    assert s.hover.axis_mean_m == pytest.approx((0.0, 0.0, 0.02), abs=1e-9)
    assert "hover" in format_summary(s)


def test_summary_reports_an_unfinished_part(tmp_path: Path) -> None:
    plant, comp = _write_flight(tmp_path)
    data = comp.read_bytes()
    comp.write_bytes(data[: len(data) - 100])  # summary section cut: every message is still there
    s = summarize(merge_logs([plant, comp], tmp_path / "run.mcap"))
    assert not s.log_complete
    assert len(s.incomplete_parts) == 1 and str(comp) in s.incomplete_parts[0]
    assert s.track is not None and s.track.rmse_m == pytest.approx(0.05, abs=1e-9)
    assert "INCOMPLETE" in format_summary(s)


def test_summary_names_a_malformed_field_and_skips_nan(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    with RunLog(path) as log:
        log.log("/plant/truth", 0, {"t_s": 0.0, "pos_ned_m": [0.0, 0.0, np.nan]})
        log.log("/plant/truth", 10, {"t_s": 1e-8, "pos_ned_m": [0.0, 0.0, 0.0]})
    s = summarize(path)
    assert any("/plant/truth: 1 samples" in w for w in s.warnings)
    assert s.track is None and "n/a" in format_summary(s)

    with RunLog(path) as log:
        log.log("/companion/reference", 0, {"t_s": 0.0, "pos_enu_m": [0.0, 0.0, 1.0]})
    with pytest.raises(LogError, match=r"bad\.mcap.*/companion/reference.*'phase'"):
        summarize(path)
    with RunLog(path) as log:
        log.log("/plant/truth", 0, {"t_s": 0.0, "pos_ned_m": [0.0, 0.0]})
    with pytest.raises(LogError, match="'pos_ned_m' must be a list of 3"):
        summarize(path)

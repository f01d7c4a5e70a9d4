"""`analyze` on synthetic flights whose answers are known: the expected numbers are derived here from the
flight's definition (closed forms, numpy over the same sample grid), not copied from the analysis."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from flightcore import px4
from mpcflight.analysis.metrics import ErrorAccumulator, error_stats
from mpcflight.analysis.summary import _TRUTH_HISTORY, _Truth, summarize
from mpcflight.analysis.tables import comparison, run_row
from mpcflight.cli import main
from tests.mpcflight.test_log_synth import MODEL, Flight, Reference, Truth, hover_flight, write_flight

CONTROL_DT = 0.025


def _ticks(duration_s: float) -> np.ndarray:
    return np.arange(0, round(duration_s / CONTROL_DT) + 1) * CONTROL_DT


def _phase(t: float, duration_s: float) -> str:
    return "start_hold" if t < 1.0 else "track" if t < duration_s - 1.0 else "end_hold"


def _moving(duration_s: float, offset: np.ndarray, vel_offset: np.ndarray, **kw) -> Flight:
    """Reference moving at 0.5 m/s east (linear, so the truth's linear interpolation is exact)."""
    v_ref = np.array([0.5, 0.0, 0.0])

    def ref(t: float) -> Reference:
        return Reference(np.array([0.5 * t, 0.0, 1.0]), v_ref, _phase(t, duration_s))

    return Flight(duration_s, truth=lambda t: Truth(ref(t).pos_enu_m + offset, v_ref + vel_offset),
                  reference=ref, **kw)


def test_known_offset_gives_known_errors_and_003_metrics(tmp_path: Path) -> None:
    offset, vel_offset = np.array([0.03, -0.04, 0.0]), np.array([0.1, 0.0, 0.0])
    duration = 6.0
    s = summarize(write_flight(tmp_path, _moving(duration, offset, vel_offset)))
    t = _ticks(duration)
    n_track = int(np.count_nonzero([_phase(x, duration) == "track" for x in t]))
    assert s.log_complete and s.warnings == ()
    assert s.track is not None and s.track.count == n_track
    assert s.track.rmse_m == pytest.approx(0.05, abs=1e-9)
    assert s.track.axis_mean_m == pytest.approx(tuple(offset), abs=1e-9)
    assert s.track.axis_std_m == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert s.track.max_m == pytest.approx(0.05, abs=1e-9)
    n_003 = (n_track + 1) // 2  # the 40 Hz ticks on 003's 20 Hz grid: every other one
    assert s.seed003 is not None and s.seed003.samples == n_003
    assert s.global_error_m == pytest.approx(0.05 * n_003, rel=1e-9)  # 003: sum of |e|
    assert s.step_error_m == pytest.approx(0.05, abs=1e-9)  # 003: mean |e| per step
    assert s.seed003.velocity_error_mps == pytest.approx(0.1, abs=1e-9)
    assert s.seed003.velocity_error_sum_mps == pytest.approx(0.1 * n_003, rel=1e-9)
    assert s.velocity is not None and s.velocity.mean_m == pytest.approx(0.1, abs=1e-9)
    assert s.flight_time_s == pytest.approx(duration)  # first to last reference sample
    assert s.completion_time_s == pytest.approx(s.track_duration_s)  # not a gates mission: the track's span
    assert s.track_duration_s == pytest.approx(max(x for x in t if _phase(x, duration) == "track") - 1.0)
    assert s.estimate is not None and s.estimate.rmse_m == pytest.approx(0.0, abs=1e-12)
    assert s.mission == "synthetic" and s.controller == "lmpc" and s.version


def _second_order(t: np.ndarray, zeta: float, wn: float) -> np.ndarray:
    wd = wn * math.sqrt(1 - zeta**2)
    return 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))


def test_known_steps_give_known_overshoot_rise_and_settling(tmp_path: Path) -> None:
    zeta, wn = 0.45, 4.0
    a, b = np.array([-0.5, 0.0, 1.5]), np.array([0.5, 0.0, 1.5])
    steps = (2.0, 6.0)  # on both sample grids
    duration = 11.0

    def ref_pos(t: float) -> np.ndarray:
        return b if steps[0] <= t < steps[1] else a

    def truth(t: float) -> Truth:
        if t < steps[0]:
            return Truth(a.copy())
        start, frm, to = (steps[0], a, b) if t < steps[1] else (steps[1], b, a)
        y = float(_second_order(np.array([t - start]), zeta, wn)[0])
        return Truth(frm + (to - frm) * y)

    flight = Flight(duration, truth=truth, reference=lambda t: Reference(ref_pos(t), np.zeros(3), _phase(t, duration)))
    s = summarize(write_flight(tmp_path, flight))
    assert [st.t_step_s for st in s.steps] == pytest.approx(list(steps))
    assert all(st.size_m == pytest.approx(1.0) for st in s.steps)
    overshoot = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    f = lambda x, level: float(_second_order(np.array([x]), zeta, wn)[0]) - level  # noqa: E731
    t_peak = math.pi / (wn * math.sqrt(1 - zeta**2))
    rise = brentq(f, 1e-6, t_peak, args=(0.9,)) - brentq(f, 1e-6, t_peak, args=(0.1,))
    dense = np.linspace(0, 4.0, 400_001)
    outside = np.flatnonzero(np.abs(_second_order(dense, zeta, wn) - 1) > 0.02)
    settling = dense[outside[-1]]
    for st in s.steps:
        # 100 Hz truth: the peak and the crossings are found between samples (linear interpolation)
        assert st.metrics.overshoot_pct == pytest.approx(overshoot, abs=0.05)
        assert st.metrics.rise_time_s == pytest.approx(rise, abs=2e-3)
        assert st.metrics.settling_time_s == pytest.approx(settling, abs=5e-3)
    row = run_row(s)
    assert row["steps"] == 2 and row["overshoot_pct"] == pytest.approx(overshoot, abs=0.05)


def test_disturbance_solver_fallbacks_modes_saturation_and_recipe(tmp_path: Path) -> None:
    duration = 6.0
    aero, vel, bias = np.array([0.3, -0.2, 0.05]), np.array([0.5, 0.0, 0.0]), np.array([0.1, 0.0, -0.05])
    d_true = aero + np.asarray(MODEL.drag_lin_n_per_mps) * vel  # the part of the force eq. 1 does not model
    solve = [0.001 * (1 + k % 10) for k in range(len(_ticks(duration)))]
    recipe = {"af_lmpc": 0.752, "pfm_lmpc": 0.65, "af_nmpc": 0.995, "pfm_nmpc": 0.932}

    def ref(t: float) -> Reference:
        return Reference(np.array([0.5 * t, 0.0, 1.0]), vel, _phase(t, duration))

    flight = Flight(
        duration, truth=lambda t: Truth(ref(t).pos_enu_m, vel, aero), reference=ref,
        disturbance=lambda t, tr: d_true + bias, solve_time_s=lambda k: solve[k],
        fallback_level=lambda k: 1 if 100 <= k < 105 else 0, saturated=lambda t: 1.0 <= t < 2.0,
        custom_mode=lambda t: px4.OFFBOARD_MODE if t < 3.0 else px4.HOLD_MODE, armed=lambda t: t < 3.5,
        recipe=recipe,
    )
    s = summarize(write_flight(tmp_path, flight))
    d = s.disturbance
    assert d is not None and d.truth_has_model_drag
    assert d.error.axis_mean_m == pytest.approx(tuple(bias), abs=1e-9)
    assert d.estimate_mean_n == pytest.approx(float(np.linalg.norm(d_true + bias)), abs=1e-9)
    assert d.truth_mean_n == pytest.approx(float(np.linalg.norm(d_true)), abs=1e-9)
    assert s.solve is not None
    assert s.solve.mean_s == pytest.approx(np.mean(solve)) and s.solve.p99_s == pytest.approx(np.percentile(solve, 99))
    assert s.solve.std_s == pytest.approx(np.std(solve)) and s.solve.max_s == pytest.approx(max(solve))
    assert s.control_period_s == pytest.approx(CONTROL_DT)
    assert s.fallbacks == {1: 5} and s.fallback_reasons == {"solver_failed": 5}
    assert [(m.t_s, m.mode, m.armed) for m in s.mode_changes] == [
        (0.0, "OFFBOARD", True), (3.0, "AUTO.LOITER", True), (3.5, "AUTO.LOITER", False)]
    t_truth = np.arange(0, round(duration / 0.01) + 1) * 0.01
    armed = t_truth < 3.5
    saturated = armed & (t_truth >= 1) & (t_truth < 2)
    assert s.saturation_fraction == pytest.approx(np.count_nonzero(saturated) / np.count_nonzero(armed))
    assert s.feasibility == pytest.approx(recipe) and s.feasibility_source == "/companion/recipe"


def test_several_runs_compare_grouped_by_mission_and_controller(tmp_path: Path) -> None:
    logs = []
    for i, cm in enumerate((1.0, 2.0, 3.0)):
        logs.append(write_flight(tmp_path / f"a{i}", hover_flight(3.0, (0.0, 0.01 * cm, 0.0))))
    other = hover_flight(3.0, (0.05, 0.0, 0.0))
    other.mission = "other"
    logs.append(write_flight(tmp_path / "b", other))
    rows = [run_row(summarize(p)) for p in logs]
    groups = {(g["mission"], g["controller"]): g for g in comparison(rows)}
    assert set(groups) == {("synthetic", "lmpc"), ("other", "lmpc")}
    g = groups[("synthetic", "lmpc")]
    assert g["trials"] == 3
    assert g["rmse_cm"][0] == pytest.approx(2.0, abs=1e-6)
    assert g["rmse_cm"][1] == pytest.approx(float(np.std([1.0, 2.0, 3.0])), abs=1e-6)
    assert groups[("other", "lmpc")]["rmse_cm"] == pytest.approx((5.0, 0.0), abs=1e-6)


def test_analyze_cli_writes_markdown_csv_json_and_a_report(tmp_path: Path, capsys) -> None:
    logs = [write_flight(tmp_path / f"r{i}", hover_flight(3.0, (0.0, 0.0, 0.01 * (i + 1)))) for i in range(2)]
    out = tmp_path / "out"
    rc = main(["analyze", *map(str, logs), "--md", str(out / "t.md"), "--csv", str(out / "t.csv"),
               "--json", str(out / "t.json"), "--report", "--report-dir", str(out), "--no-recipe"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Comparison" in text and "RMSE 1.0 cm" in text and "RMSE 2.0 cm" in text
    md = (out / "t.md").read_text()
    assert "## Comparison (mean ± std over trials)" in md and "1.500 ± 0.500" in md
    rows = list(csv.DictReader(io.StringIO((out / "t.csv").read_text())))
    assert [float(r["RMSE [cm]"]) for r in rows] == pytest.approx([1.0, 2.0])
    doc = json.loads((out / "t.json").read_text())
    assert doc["comparison"][0]["trials"] == 2 and len(doc["runs"]) == 2
    assert doc["runs"][0]["summary"]["track"]["rmse_m"] == pytest.approx(0.01)
    for log in logs:
        page = (out / log.with_suffix(".html").name).read_text()
        assert page.count("<img ") >= 7 and "src='http" not in page and "<script" not in page


def test_truncated_corrupt_and_foreign_files_give_clear_errors(tmp_path: Path, capsys) -> None:
    log = write_flight(tmp_path, hover_flight(4.0, (0.0, 0.02, 0.0)))
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    assert main(["analyze", str(cut), "--no-recipe"]) == 0
    captured = capsys.readouterr()
    assert "incomplete" in captured.err and "truncated at byte" in captured.err
    assert "INCOMPLETE" in captured.out and "RMSE 2.0 cm" in captured.out  # what it holds is analysed
    bad = bytearray(data)
    chunk = data.index(b"\x06", 64)  # a Chunk record's opcode after the header
    bad[chunk + 60 : chunk + 90] = b"\xff" * 30
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(bad))
    assert main(["analyze", str(corrupt), "--no-recipe"]) == 2
    err = capsys.readouterr().err
    assert "corrupt.mcap" in err and ("corrupt run log at byte" in err or "not an MCAP" in err)
    foreign = tmp_path / "notes.mcap"
    foreign.write_text("not a log")
    assert main(["analyze", str(foreign)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    assert main(["analyze", str(tmp_path / "missing.mcap")]) == 2
    assert "cannot open" in capsys.readouterr().err


def test_a_cut_short_part_reports_what_was_lost(tmp_path: Path) -> None:
    from mpcflight.logread import inspect, merge_logs

    plant, comp = write_flight(tmp_path, hover_flight(6.0), merge=False)
    data = comp.read_bytes()
    comp.write_bytes(data[: int(len(data) * 0.6)])  # killed: the tail of the companion's part is gone
    end_s = inspect(comp).end_ns * 1e-9
    s = summarize(merge_logs([plant, comp], tmp_path / "run.mcap"))
    assert not s.log_complete
    [part] = [p for p in s.parts if not p.complete]
    assert part.process == "companion" and part.end_s == pytest.approx(end_s)
    assert part.seen_until_s == pytest.approx(6.0)  # the plant received setpoints until the end
    assert part.lost_s == pytest.approx(6.0 - end_s)


def test_streaming_statistics_equal_the_batch_ones() -> None:
    rng = np.random.default_rng(7)
    e = rng.normal([0.01, -0.02, 0.005], 0.03, size=(3 * ErrorAccumulator.BATCH + 17, 3))
    acc = ErrorAccumulator()
    for row in e:
        acc.add(row)
    got, want = acc.stats(), error_stats(e)
    assert got is not None and got.count == want.count
    for name in ("rmse_m", "mean_m", "std_m", "max_m"):
        assert getattr(got, name) == pytest.approx(getattr(want, name), rel=1e-12)
    for name in ("axis_rmse_m", "axis_mean_m", "axis_std_m", "axis_max_abs_m"):
        assert getattr(got, name) == pytest.approx(getattr(want, name), rel=1e-10)
    assert acc.sum_norm_m == pytest.approx(float(np.linalg.norm(e, axis=1).sum()), rel=1e-12)


def test_truth_pairing_keeps_bounded_history_and_interpolates() -> None:
    got: list[tuple[float, np.ndarray]] = []
    truth = _Truth(lambda tag, t, payload, x: got.append((t, x)))
    for i in range(50_000):
        t = i * 0.01
        truth.add(t, np.array([2.0 * t]))
        if i % 4 == 1:
            truth.query(t - 0.005, "track", None)  # between two samples, after the truth passed it
        assert len(truth.t) <= 2 * _TRUTH_HISTORY
    truth.query(1e9, "track", None)
    truth.finish()
    assert truth.dropped["track"] == 1
    assert all(x[0] == pytest.approx(2.0 * t) for t, x in got)


def test_a_crashed_companion_was_alive_until_the_last_of_its_setpoints_the_plant_logged() -> None:
    """Accepted or refused, a setpoint the plant received says the companion was still running then."""
    from dataclasses import replace

    from mpcflight.analysis.summary import _seen_until
    from mpcflight.logread import LogInfo, TopicInfo

    def topic(name: str, last_s: float) -> TopicInfo:
        return TopicInfo(name, 1, "s", "jsonschema", "json", first_ns=0, last_ns=int(last_s * 1e9))

    info = LogInfo(Path("x.mcap"), False, 0, 0, None, "mpcflight-plant", "", {}, 0, 0, {}, [], 0, None)
    topics = {t.topic: t for t in (topic("/plant/setpoint", 4.0), topic("/plant/mavlink_rx/HEARTBEAT", 4.5),
                                   topic("/plant/truth", 9.0), topic("mavlink/ATTITUDE", 8.0))}
    assert _seen_until(replace(info, topics=topics), "companion") == 4.5
    topics["/plant/setpoint_rejected"] = topic("/plant/setpoint_rejected", 6.0)
    assert _seen_until(replace(info, topics=topics), "companion") == 6.0
    assert _seen_until(replace(info, topics=topics), "plant") == 8.0  # what the companion logged receiving

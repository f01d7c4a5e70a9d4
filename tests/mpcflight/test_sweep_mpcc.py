"""Sweeps over the MPCC's weights (seed 000's beta trade-off): dotted paths into ``controller.mpcc``, their short
names, and the table of path metrics (lap time, contour error) per cell."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import yaml

from companion.mission.schema import parse_mission
from mpcflight.sweep.runner import report_sweep
from mpcflight.sweep.spec import BudgetConfig, SweepError, load_sweep
from mpcflight.sweep.store import ResultStore
from mpcflight.sweep.table import aggregate, format_table, write_table

ROOT = Path(__file__).resolve().parents[2]
BETA = ROOT / "sweeps" / "mpcc_beta.yaml"
BETAS, Q_CONTOURS = [1, 2, 5, 10, 20, 40], [500, 2000, 5000]


def _mission(tmp_path: Path) -> Path:
    """A figure-eight for the MPCC whose controller block names no ``mpcc`` settings: the sweep makes them."""
    doc = {"name": "eight", "vehicle_model": "default_quad", "controller": {"type": "mpcc"},
           "trajectory": {"type": "lissajous", "centre_enu_m": [0.0, 0.0, 1.5], "amplitude_m": [1.5, 0.5, 0.0],
                          "omega_radps": [0.7853981634, 1.5707963268, 0.0], "duration_s": 8.0, "repeats": 2},
           "plant": {"airframe": "default_quad", "seed": 1}, "seed": 0}
    path = tmp_path / "eight.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_shipped_beta_sweep_expands_over_progress_reward_and_q_contour():
    sweep = load_sweep(BETA)
    runs = sweep.runs()
    assert len(runs) == len(BETAS) * len(Q_CONTOURS)
    assert sweep.table_axes() == ("controller.mpcc.progress_reward", "controller.mpcc.q_contour")
    assert sweep.spec.table.metric == "lap_time_s"
    seen = set()
    for run in runs:
        mpcc = parse_mission(run.mission_yaml).controller.mpcc
        beta, q_c = run.params["controller.mpcc.progress_reward"], run.params["controller.mpcc.q_contour"]
        assert (mpcc.progress_reward, mpcc.q_contour) == (beta, q_c)
        assert mpcc.max_progress_mps is None and mpcc.approach == "nmpc"  # the controller's cap, the mission's approach
        assert (run.controller, run.rate_hz, run.horizon_steps) == ("mpcc", 20.0, 50)
        seen.add((beta, q_c))
    assert seen == {(b, q) for b in BETAS for q in Q_CONTOURS}
    assert runs[0].run_id == "progress_reward-1__q_contour-500__t0"


def test_dotted_paths_and_short_names_reach_into_a_missing_mpcc_block(tmp_path):
    mission = _mission(tmp_path)
    sweep = load_sweep(mission=mission, grid=["beta=10,40", "mpcc.q_lag=500,2000"],
                       sets=["controller.mpcc.q_contour=300", "controller.mpcc.max_progress_mps=2.5"])
    runs = sweep.runs()
    assert len(runs) == 4
    for run in runs:
        assert set(run.params) == {"controller.mpcc.progress_reward", "controller.mpcc.q_lag"}
        mpcc = parse_mission(run.mission_yaml).controller.mpcc
        assert mpcc.progress_reward == run.params["controller.mpcc.progress_reward"]
        assert mpcc.q_lag == run.params["controller.mpcc.q_lag"]
        assert (mpcc.q_contour, mpcc.max_progress_mps) == (300.0, 2.5)
    replaced = load_sweep(mission=mission, grid=["beta=10", "controller.mpcc.progress_reward=20"])
    assert replaced.spec.grid == {"controller.mpcc.progress_reward": [20]}  # the command line replaces an axis
    twice = tmp_path / "twice.yaml"  # a file that names one axis twice is an error
    twice.write_text(yaml.safe_dump({"name": "twice", "mission": str(mission),
                                     "grid": {"beta": [10], "controller.mpcc.progress_reward": [20]}}))
    with pytest.raises(SweepError, match="given twice"):
        load_sweep(twice)


def test_a_bad_mpcc_value_or_field_stops_the_sweep_naming_it(tmp_path):
    mission = _mission(tmp_path)
    with pytest.raises(SweepError, match=r"controller\.mpcc\.progress_reward.*>= 0"):
        load_sweep(mission=mission, grid=["beta=10,-1"]).runs()
    with pytest.raises(SweepError, match=r"progres_reward"):
        load_sweep(mission=mission, grid=["controller.mpcc.progres_reward=10"]).runs()


def _record(beta: float, q_c: float, trial: int, lap_s: float, contour_m: float) -> dict:
    return {"run_id": f"b{beta}-q{q_c}-t{trial}", "cell_id": f"b{beta}-q{q_c}", "trial": trial,
            "params": {"controller.mpcc.progress_reward": beta, "controller.mpcc.q_contour": q_c},
            "controller": "mpcc", "rate_hz": 20.0, "horizon_steps": 50, "status": "ok", "fingerprint": "f",
            "wall_s": 30.0, "cpu_s": 25.0, "rtf": 1.0, "rtf_per_core": 1.2, "rmse_m": 0.5, "mean_m": 0.4,
            "max_m": 0.9, "solve_mean_s": 0.004, "solve_p99_s": 0.01, "solve_max_s": 0.02, "deadline_misses": 0,
            "fallback_ticks": 0, "controller_flown": "mpcc", "laps": 3, "lap_time_s": lap_s,
            "lap_times_s": [lap_s] * 3, "contour_mean_m": contour_m, "contour_std_m": 0.5 * contour_m,
            "contour_max_m": 3.0 * contour_m}


def _beta_records() -> list[dict]:
    """Faster and wider with beta, tighter with q_contour (the shape seed 000 describes)."""
    return [_record(b, q, t, 12.0 / (1 + b / 20) + 0.01 * t, 0.002 * b / (q / 200) ** 0.5 * (1 + 0.1 * t))
            for t in range(2) for b in BETAS for q in Q_CONTOURS]


def test_table_shows_lap_time_and_contour_error_per_cell(tmp_path):
    recs = _beta_records()
    laps = aggregate(recs, BudgetConfig(), "lap_time_s")
    cell = next(c for c in laps if c.params == {"controller.mpcc.progress_reward": 40,
                                                 "controller.mpcc.q_contour": 2000})
    expect = [12.0 / 3 + 0.01 * t for t in range(2)]
    assert cell.value_mean == pytest.approx(sum(expect) / 2) and cell.lap_time_s_mean == cell.value_mean
    assert cell.lap_time_s_std == pytest.approx(0.01 / 2**0.5) and cell.laps_mean == 3
    assert cell.contour_mean_cm_mean == pytest.approx(100 * 0.002 * 40 / 10**0.5 * 1.05)
    assert cell.contour_max_cm_mean == pytest.approx(3 * cell.contour_mean_cm_mean)
    rows, cols = "controller.mpcc.progress_reward", "controller.mpcc.q_contour"
    text = format_table(laps, rows, cols, "sweep mpcc_beta")
    assert "lap time [s]" in text and f"{cell.value_mean:.2f} ± {cell.value_std:.2f}" in text
    contour = format_table(aggregate(recs, BudgetConfig(), "contour_max_cm"), rows, cols, "sweep mpcc_beta")
    assert "max contour error [cm]" in contour
    write_table(laps, tmp_path / "table.csv")
    with open(tmp_path / "table.csv", newline="") as fh:
        row = next(r for r in csv.DictReader(fh) if r["cell_id"] == cell.cell_id)
    assert float(row["lap_time_s_mean"]) == pytest.approx(cell.value_mean)
    assert float(row["contour_std_cm_mean"]) == pytest.approx(cell.contour_std_cm_mean)


def test_sweep_report_prints_the_also_tables(tmp_path):
    sweep = load_sweep(BETA)
    store = ResultStore(tmp_path)
    first = [r for r in _beta_records() if r["trial"] == 0]  # the same cell order: beta outer, q_contour inner
    for rec, run in zip(first, sweep.runs(), strict=True):
        store.append(rec | {"run_id": run.run_id, "cell_id": run.cell_id, "fingerprint": run.fingerprint,
                            "params": run.params})
    outcome = report_sweep(sweep, tmp_path, echo=lambda _: None)
    for label in ("lap time [s]", "mean contour error [cm]", "contour error std [cm]", "max contour error [cm]"):
        assert label in outcome.report
    assert outcome.files["heatmap"].exists()

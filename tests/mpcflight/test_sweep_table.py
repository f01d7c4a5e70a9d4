"""From run records to the sweep's table: statistics, the budget filter, files, heat map, resume bookkeeping."""

from __future__ import annotations

import csv
import json
import statistics
from pathlib import Path

import numpy as np
import pytest

from mpcflight.sweep.paper import TABLE_I_LMPC
from mpcflight.sweep.spec import BudgetConfig, load_sweep
from mpcflight.sweep.store import ResultStore
from mpcflight.sweep.table import aggregate, format_table, horizon_structure, write_heatmap, write_table

ROOT = Path(__file__).resolve().parents[2]
BASE = ROOT / "sweeps" / "missions" / "lissajous_table1.yaml"
RNG = np.random.default_rng(7)


def _record(rate: float, steps: int, trial: int, rmse_m: float, p99_s: float, status: str = "ok") -> dict:
    rec = {"run_id": f"r{rate:g}-n{steps}-t{trial}", "cell_id": f"r{rate:g}-n{steps}", "trial": trial,
           "params": {"controller.rate_hz": rate, "controller.horizon_steps": steps}, "controller": "lmpc",
           "rate_hz": rate, "horizon_steps": steps, "status": status, "fingerprint": "f", "wall_s": 10.0 + trial,
           "cpu_s": 8.0, "rtf": 1.5, "rtf_per_core": 2.0}
    if status == "ok":
        rec.update(rmse_m=rmse_m, mean_m=0.8 * rmse_m, max_m=2.5 * rmse_m, solve_mean_s=0.4 * p99_s,
                   solve_p50_s=0.3 * p99_s, solve_p99_s=p99_s, solve_max_s=1.5 * p99_s, deadline_misses=0,
                   fallback_ticks=0, controller_flown="lmpc")
    else:
        rec["error"] = "the flight failed"
    return rec


def _grid_records(rmse_of, trials: int = 3) -> list[dict]:
    out = []
    for trial in range(trials):
        for rate in (20.0, 40.0, 60.0):
            for steps in (20, 40, 70):
                out.append(_record(rate, steps, trial, rmse_of(steps / rate) * (1 + 0.05 * RNG.standard_normal()),
                                   0.002))
    return out


def test_mean_std_over_trials_and_failures_kept_apart():
    recs = [_record(40.0, 70, t, r, 0.001) for t, r in enumerate([0.021, 0.025, 0.019, 0.030])]
    recs.append(_record(40.0, 70, 4, 0.0, 0.0, status="failed"))
    (cell,) = aggregate(recs, BudgetConfig())
    cm = [100 * r["rmse_m"] for r in recs if r["status"] == "ok"]
    assert cell.trials_ok == 4 and cell.trials_failed == 1
    assert cell.value_mean == pytest.approx(statistics.mean(cm))
    assert cell.value_std == pytest.approx(statistics.stdev(cm))
    assert cell.max_cm_mean == pytest.approx(statistics.mean(2.5 * c for c in cm))
    assert cell.wall_s_mean == pytest.approx(statistics.mean(r["wall_s"] for r in recs))
    assert cell.errors == ["the flight failed"]
    (single,) = aggregate(recs[:1], BudgetConfig())
    assert single.value_std == 0.0


@pytest.mark.parametrize("statistic", ["mean", "p50", "p99", "max"])
def test_budget_filter_is_the_worst_trial_against_the_fraction_of_the_sample_time(statistic):
    fraction, rate = 0.6, 40.0
    limit_s = fraction / rate
    scale = {"mean": 0.4, "p50": 0.3, "p99": 1.0, "max": 1.5}[statistic]  # how _record derives each statistic
    under = [_record(rate, 20, t, 0.02, 0.9 * limit_s / scale) for t in range(3)]
    over = [*under[:2], _record(rate, 20, 2, 0.02, 1.1 * limit_s / scale)]
    budget = BudgetConfig(fraction=fraction, statistic=statistic)
    (ok,) = aggregate(under, budget)
    (bad,) = aggregate(over, budget)
    assert ok.budget_ms == pytest.approx(1e3 * limit_s)
    assert ok.within_budget is True
    assert bad.within_budget is False
    assert bad.budget_statistic_ms == pytest.approx(1.1e3 * limit_s)


def test_structure_reads_the_span_dependence():
    falling = aggregate(_grid_records(lambda span: 0.02 + 0.05 / span), BudgetConfig())
    s = horizon_structure(falling)
    assert s.spearman_rho < -0.8
    assert s.worst_is_fastest_shortest and s.worst[:2] == (60.0, 20)
    assert s.best[:2] == (20.0, 70)
    # 1/span flattens: the drop between the longest quarters is far below that between the shortest
    assert 0.0 < s.saturation < 0.5
    rising = horizon_structure(aggregate(_grid_records(lambda span: 0.02 + 0.01 * span), BudgetConfig()))
    assert rising.spearman_rho > 0.8 and not rising.worst_is_fastest_shortest
    assert horizon_structure(falling[:3]) is None


def test_table_files_round_trip(tmp_path):
    cells = aggregate(_grid_records(lambda span: 0.02 + 0.05 / span), BudgetConfig())
    parquet = write_table(cells, tmp_path / "table.csv", tmp_path / "table.parquet")
    with open(tmp_path / "table.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(cells) == 9
    for row, cell in zip(rows, cells, strict=True):
        assert float(row["controller.rate_hz"]) == cell.rate_hz
        assert float(row["rmse_cm_mean"]) == pytest.approx(cell.rmse_cm_mean)
        assert float(row["horizon_s"]) == pytest.approx(cell.horizon_steps / cell.rate_hz)
        assert row["within_budget"] == "True"
    pq = pytest.importorskip("pyarrow.parquet")
    table = pq.read_table(parquet).to_pylist()
    assert [r["rmse_cm_mean"] for r in table] == pytest.approx([c.rmse_cm_mean for c in cells])


def test_heatmap_and_text_table_beside_the_paper(tmp_path):
    recs = _grid_records(lambda span: 0.02 + 0.05 / span, trials=2)
    recs.append(_record(60.0, 70, 9, 0.0, 0.0, status="failed"))
    for r in recs:
        if r["rate_hz"] == 60.0 and r["horizon_steps"] == 70 and r["status"] == "ok":
            r["solve_mean_s"] = r["solve_p99_s"] = 0.05  # over 60 % of 1/60 s
    cells = aggregate(recs, BudgetConfig())
    path = write_heatmap(cells, "controller.rate_hz", "controller.horizon_steps", tmp_path / "h.png", "t", "table1")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = format_table(cells, "controller.rate_hz", "controller.horizon_steps", "t", "table1")
    ours = next(c for c in cells if (c.rate_hz, c.horizon_steps) == (40.0, 40))
    paper = TABLE_I_LMPC[(40, 40)]
    assert f"{ours.value_mean:.1f} ± {ours.value_std:.1f} | {paper[0]:.1f} ± {paper[1]:.1f}" in text
    slow = next(c for c in cells if (c.rate_hz, c.horizon_steps) == (60.0, 70))
    paper = TABLE_I_LMPC[(60, 70)]
    assert f"{slow.value_mean:.1f} ± {slow.value_std:.1f}* (1 failed) | {paper[0]:.1f} ± {paper[1]:.1f}" in text
    assert "over budget" in text and "RMSE [cm]" in text
    assert write_heatmap([], None, None, tmp_path / "none.png", "t") is None


def test_store_resume_counts_only_matching_finished_runs(tmp_path):
    sweep = load_sweep(mission=BASE, grid=["rate_hz=20,40,60"])
    runs = sweep.runs()
    store = ResultStore(tmp_path)
    assert store.resume(runs).pending == runs
    store.append({"run_id": runs[0].run_id, "fingerprint": runs[0].fingerprint, "status": "ok"})
    store.append({"run_id": runs[1].run_id, "fingerprint": "changed", "status": "ok"})
    store.append({"run_id": runs[2].run_id, "fingerprint": runs[2].fingerprint, "status": "failed"})
    with open(store.path, "a") as fh:
        fh.write('{"run_id": "cut sho')  # the line a kill interrupted
    plan = store.resume(runs)
    assert [r["run_id"] for r in plan.done] == [runs[0].run_id, runs[2].run_id]
    assert plan.pending == [runs[1]] and plan.stale == 1
    assert store.skipped_lines == 1
    retry = store.resume(runs, retry_failed=True)
    assert retry.pending == [runs[1], runs[2]] and retry.retried == 1
    store.append({"run_id": runs[1].run_id, "fingerprint": runs[1].fingerprint, "status": "ok", "n": 2})
    assert store.records()[runs[1].run_id]["n"] == 2  # a later line replaces an earlier one
    assert json.loads(store.path.read_text().splitlines()[0])["run_id"] == runs[0].run_id

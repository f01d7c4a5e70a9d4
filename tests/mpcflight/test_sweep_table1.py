"""The Table I grid flown for real (5 frequencies x 6 horizons, lockstep, LMPC, 10 % mass and drag mismatch).

One trial per cell and the Lissajous's first 4 s instead of 10 s keep it to 30 short flights (about 60 s of CPU);
the trials of the full grid differ by under 0.1 cm (docs/sweeps.md), and the shape is the full grid's. What the
paper's Table I shows and this checks: the error falls as the horizon's time span N/f grows, then levels off
where model mismatch takes over; short horizons at high frequency (its lower-left corner) are the worst.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from mpcflight.sweep import load_sweep, run_sweep
from mpcflight.sweep.paper import TABLE_I_LMPC
from mpcflight.sweep.table import horizon_structure

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]  # the first test flies the grid
TABLE1 = Path(__file__).resolve().parents[2] / "sweeps" / "table1.yaml"


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    sweep = load_sweep(TABLE1, sets=["trajectory.duration_s=4"], trials=1)
    outcome = run_sweep(sweep, tmp_path_factory.mktemp("table1"), workers=2, progress=False, echo=lambda _: None)
    assert outcome.complete and outcome.failed == 0, outcome.report
    return outcome


def test_the_grid_is_the_papers(grid):
    cells = {(int(c.rate_hz), c.horizon_steps) for c in grid.cells}
    assert cells == {(f, n) for f in (20, 30, 40, 50, 60) for n in (20, 30, 40, 50, 60, 70)}
    assert all(c.trials_ok == 1 and c.trials_failed == 0 for c in grid.cells)


def test_error_falls_with_the_horizons_span_then_levels_off(grid):
    rmse = {(int(c.rate_hz), c.horizon_steps): c.rmse_cm_mean for c in grid.cells}
    s = horizon_structure(grid.cells)
    assert s is not None and s.spearman_rho < -0.2, s
    q = s.quartile_means
    assert q[0] > 2.0 * max(q[1:]), q  # the shortest spans are far worse than the rest ...
    assert max(q[1:]) < 1.3 * min(q[1:]), q  # ... and past them it levels off (mismatch, not the horizon)
    # the lower-left corner: at 20 steps the error grows with the frequency (a shorter look ahead), as in the
    # paper's first column; at 60 Hz it falls with the horizon until the span reaches about a second
    column = [rmse[(f, 20)] for f in (20, 30, 40, 50, 60)]
    assert column == sorted(column) and column[-1] > 3.0 * column[0], column
    row = [rmse[(60, n)] for n in (20, 30, 40, 50)]
    assert row == sorted(row, reverse=True), row
    assert s.worst_is_fastest_shortest and s.worst[:2] == (60.0, 20), s.worst
    for f in (20, 30, 40, 50, 60):  # every row ends within a few mm of its best: the error has saturated
        best = min(rmse[(f, n)] for n in (20, 30, 40, 50, 60, 70))
        assert rmse[(f, 70)] < best + 0.5, (f, rmse[(f, 70)], best)


def test_the_report_sits_beside_the_papers_table(grid):
    report = grid.report
    assert "paper Table I (LMPC)" in report
    for (f, n), (mean, std) in TABLE_I_LMPC.items():
        assert f"{mean:.1f} ± {std:.1f}" in report, (f, n)
    assert "Spearman rho" in report and "worst" in report
    assert (grid.out_dir / "heatmap.png").stat().st_size > 10_000

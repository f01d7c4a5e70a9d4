"""From run records to the sweep's table: mean ± std over trials per cell, the budget filter, files and a heat map.

The budget filter is the paper's (section III-A): a (frequency, horizon) pair counts only if its solve time stays
under ``fraction`` of the sample time; the per-run statistic (the mean by default: the paper's "CPU usage"; p99 is
stricter) is taken at its worst over the cell's trials. Lockstep solve times are wall times measured inside the
companion on a machine that may be busy with other work: pessimistic (``mpcflight bench`` times solves alone).
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from matplotlib.colors import LogNorm
from matplotlib.patches import Rectangle
from rich.console import Console
from rich.markup import escape
from rich.table import Table
from scipy.stats import spearmanr

from mpcflight.analysis.plots import subplots
from mpcflight.sweep.paper import PAPER_ROWS, PAPER_TABLES
from mpcflight.sweep.spec import BudgetConfig

__all__ = [
    "CellStats",
    "Structure",
    "aggregate",
    "format_table",
    "horizon_structure",
    "write_heatmap",
    "write_runs_csv",
    "write_table",
]

# a table metric: (the run record's field, the scale to the table's unit)
_METRIC_FIELD = {"rmse_cm": ("rmse_m", 100.0), "mean_cm": ("mean_m", 100.0), "max_cm": ("max_m", 100.0),
                 "lap_time_s": ("lap_time_s", 1.0), "contour_mean_cm": ("contour_mean_m", 100.0),
                 "contour_std_cm": ("contour_std_m", 100.0), "contour_max_cm": ("contour_max_m", 100.0),
                 "global_error_m": ("global_error_m", 1.0), "step_error_m": ("step_error_m", 1.0),
                 "velocity_error_mps": ("velocity_error_mps", 1.0),
                 "velocity_error_sum_mps": ("velocity_error_sum_mps", 1.0),
                 "flight_time_s": ("completion_time_s", 1.0), "gates_passed": ("gates_passed", 1.0)}
_METRIC_LABEL = {"rmse_cm": "RMSE [cm]", "mean_cm": "mean error [cm]", "max_cm": "max error [cm]",
                 "lap_time_s": "lap time [s]", "contour_mean_cm": "mean contour error [cm]",
                 "contour_std_cm": "contour error std [cm]", "contour_max_cm": "max contour error [cm]",
                 "global_error_m": "003 global error [m]", "step_error_m": "003 step error [m]",
                 "velocity_error_mps": "003 velocity error, mean [m/s]",
                 "velocity_error_sum_mps": "003 velocity error, sum [m/s]",
                 "flight_time_s": "003 flight time, to completion [s]", "gates_passed": "gates passed"}
# decimals of a cell: mm for errors in cm, 10 ms for times (seconds apart between settings), 003's as printed
_METRIC_DIGITS = {"lap_time_s": 2, "flight_time_s": 2, "global_error_m": 3, "step_error_m": 4,
                  "velocity_error_mps": 3, "velocity_error_sum_mps": 2, "gates_passed": 1}


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    arr = np.asarray(values, dtype=float)
    return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else 0.0


def _scalar(value: Any) -> Any:
    """A CSV/Parquet cell: numbers and strings as they are, anything else as JSON."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return json.dumps(value, sort_keys=True)


@dataclass
class CellStats:
    cell_id: str
    params: dict[str, Any]
    controller: str
    rate_hz: float
    horizon_steps: int
    trials_ok: int
    trials_failed: int
    metric: str
    value_mean: float | None  # the table's metric (its unit: cm, s for lap_time_s), mean over the successful trials
    value_std: float | None  # sample standard deviation (0 for one trial)
    rmse_cm_mean: float | None
    rmse_cm_std: float | None
    max_cm_mean: float | None
    lap_time_s_mean: float | None  # path metrics (a path or closed-shape mission): mean lap time of a run ...
    lap_time_s_std: float | None  # ... over the trials
    laps_mean: float | None
    contour_mean_cm_mean: float | None
    contour_std_cm_mean: float | None
    contour_max_cm_mean: float | None
    solve_mean_ms: float | None
    solve_p99_ms: float | None  # worst p99 over the trials
    solve_max_ms: float | None
    budget_ms: float
    budget_statistic_ms: float | None  # the statistic the filter uses, worst over the trials
    within_budget: bool | None  # None without solve times
    deadline_misses: int
    fallback_ticks: int
    wall_s_mean: float | None
    cpu_s_mean: float | None
    rtf_mean: float | None
    rtf_per_core_mean: float | None
    controllers_flown: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    @property
    def horizon_s(self) -> float:
        return self.horizon_steps / self.rate_hz

    def row(self) -> dict[str, Any]:
        """A flat row for CSV / Parquet: grid values first (by their dotted names), then the statistics."""
        out = {k: _scalar(v) for k, v in self.params.items()}
        for key, value in asdict(self).items():
            if key in ("params", "errors"):
                continue
            out[key] = _scalar(value)
        out["horizon_s"] = self.horizon_s
        out["errors"] = "; ".join(self.errors)
        return out


def aggregate(records: list[dict[str, Any]], budget: BudgetConfig, metric: str = "rmse_cm") -> list[CellStats]:
    """One CellStats per cell, in the order the cells first appear in ``records``."""
    if metric not in _METRIC_FIELD:
        raise ValueError(f"metric: expected one of {', '.join(_METRIC_FIELD)}, got {metric!r}")
    cells: dict[str, list[dict[str, Any]]] = {}
    for rec in records:
        cells.setdefault(rec["cell_id"], []).append(rec)
    out = []
    for cell_id, recs in cells.items():
        ok = [r for r in recs if r.get("status") == "ok"]
        first = recs[0]

        def values(key: str, scale: float = 1.0, rs: list[dict[str, Any]] = ok) -> list[float]:
            return [float(r[key]) * scale for r in rs if isinstance(r.get(key), int | float)]

        rate = float(first.get("rate_hz") or 0.0)
        value_mean, value_std = _mean_std(values(*_METRIC_FIELD[metric]))
        lap_mean, lap_std = _mean_std(values("lap_time_s"))
        rmse_mean, rmse_std = _mean_std(values("rmse_m", 100.0))
        stat = values(f"solve_{budget.statistic}_s", 1e3)
        budget_ms = budget.fraction * 1e3 / rate if rate > 0 else math.nan
        worst_stat = max(stat) if stat else None
        out.append(CellStats(
            cell_id=cell_id,
            params=dict(first.get("params") or {}),
            controller=str(first.get("controller", "")),
            rate_hz=rate,
            horizon_steps=int(first.get("horizon_steps") or 0),
            trials_ok=len(ok),
            trials_failed=len(recs) - len(ok),
            metric=metric,
            value_mean=value_mean,
            value_std=value_std,
            rmse_cm_mean=rmse_mean,
            rmse_cm_std=rmse_std,
            max_cm_mean=_mean_std(values("max_m", 100.0))[0],
            lap_time_s_mean=lap_mean,
            lap_time_s_std=lap_std,
            laps_mean=_mean_std(values("laps"))[0],
            contour_mean_cm_mean=_mean_std(values("contour_mean_m", 100.0))[0],
            contour_std_cm_mean=_mean_std(values("contour_std_m", 100.0))[0],
            contour_max_cm_mean=_mean_std(values("contour_max_m", 100.0))[0],
            solve_mean_ms=_mean_std(values("solve_mean_s", 1e3))[0],
            solve_p99_ms=max(values("solve_p99_s", 1e3), default=None),
            solve_max_ms=max(values("solve_max_s", 1e3), default=None),
            budget_ms=budget_ms,
            budget_statistic_ms=worst_stat,
            within_budget=None if worst_stat is None else bool(worst_stat <= budget_ms),
            deadline_misses=int(sum(values("deadline_misses"))),
            fallback_ticks=int(sum(values("fallback_ticks"))),
            wall_s_mean=_mean_std(values("wall_s", rs=recs))[0],
            cpu_s_mean=_mean_std(values("cpu_s", rs=recs))[0],
            rtf_mean=_mean_std(values("rtf"))[0],
            rtf_per_core_mean=_mean_std(values("rtf_per_core"))[0],
            controllers_flown=sorted({str(r["controller_flown"]) for r in ok if r.get("controller_flown")}),
            errors=sorted({str(r.get("error")) for r in recs if r.get("status") != "ok" and r.get("error")}),
        ))
    return out


# ------------------------------------------------------------------------------------------------ files
def write_runs_csv(records: list[dict[str, Any]], path: Path) -> None:
    """Every run, one row each (grid values by their dotted names, then the record's fields)."""
    params = list(dict.fromkeys(k for r in records for k in (r.get("params") or {})))
    skip = {"params", "traceback"}
    fields = list(dict.fromkeys(k for r in records for k in r if k not in skip))
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=params + fields)
        w.writeheader()
        for r in records:
            row = {k: _scalar((r.get("params") or {}).get(k)) for k in params}
            row.update({k: _scalar(r.get(k)) for k in fields})
            w.writerow(row)


def write_table(cells: list[CellStats], csv_path: Path, parquet_path: Path | None = None) -> Path | None:
    """The per-cell table as CSV, and as Parquet when pyarrow is installed (returns the Parquet path, if any)."""
    rows = [c.row() for c in cells]
    columns = list(dict.fromkeys(k for r in rows for k in r))
    with open(csv_path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=columns)
        w.writeheader()
        w.writerows(rows)
    if parquet_path is None:
        return None
    table = pa.Table.from_pylist([{k: r.get(k) for k in columns} for r in rows])
    pq.write_table(table, parquet_path)
    return parquet_path


# ------------------------------------------------------------------------------------------------ layout
def _axis_values(cells: list[CellStats], key: str | None) -> list[Any]:
    if key is None:
        return [None]
    seen: dict[str, Any] = {}
    for c in cells:
        v = c.params.get(key)
        seen.setdefault(json.dumps(v, sort_keys=True, default=str), v)
    return list(seen.values())


def _groups(cells: list[CellStats], rows: str | None, cols: str | None) -> dict[str, list[CellStats]]:
    """Cells split by the grid axes that are neither rows nor columns (one table / panel each)."""
    out: dict[str, list[CellStats]] = {}
    for c in cells:
        rest = {k: v for k, v in c.params.items() if k not in (rows, cols)}
        label = ", ".join(f"{k}={_show(v)}" for k, v in rest.items())
        out.setdefault(label, []).append(c)
    return out


def _show(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, dict) and isinstance(value.get("name"), str) and isinstance(value.get("set"), dict):
        return value["name"]  # a variant
    if isinstance(value, list | dict):
        return json.dumps(value)
    return str(value)


def _lookup(cells: list[CellStats], rows: str | None, cols: str | None, rv: Any, cv: Any) -> CellStats | None:
    for c in cells:
        if (rows is None or c.params.get(rows) == rv) and (cols is None or c.params.get(cols) == cv):
            return c
    return None


def _paper_key(cell: CellStats) -> tuple[int, int]:
    return round(cell.rate_hz), int(cell.horizon_steps)


def format_table(
    cells: list[CellStats], rows: str | None, cols: str | None, title: str, paper: str = "none",
    budget: BudgetConfig | None = None,
) -> str:
    """Plain-text tables (one per value of the other axes), ``mean ± std`` per cell, beside the paper's if asked."""
    out = io.StringIO()
    console = Console(file=out, width=200, color_system=None, force_terminal=False, highlight=False)
    paper_title, paper_table = PAPER_TABLES.get(paper, ("", {}))
    metric = cells[0].metric if cells else ""
    if metric != "rmse_cm":  # seed 004's tables are RMSE only
        paper_title, paper_table = "", {}
    rows_title, paper_rows = PAPER_ROWS.get(paper, ("", {}))
    if not any(metric in v for v in paper_rows.values()):
        rows_title, paper_rows = "", {}
    paper_title = paper_title or rows_title
    unit = _METRIC_LABEL[metric] if cells else ""
    for label, group in _groups(cells, rows, cols).items():
        heading = (f"{title}{': ' + label if label else ''}  ({unit}, mean ± std over trials"
                   f"{'; ours | ' + paper_title if paper_table or paper_rows else ''})")
        t = Table(title=escape(heading), title_justify="left")
        t.add_column(f"{(rows or '').split('.')[-1]} \\ {(cols or '').split('.')[-1]}", justify="right")
        col_values = _axis_values(group, cols)
        for cv in col_values:
            t.add_column(escape(_show(cv)) if cols else escape(unit), justify="right")
        for rv in _axis_values(group, rows):
            cells_text = []
            for cv in col_values:
                c = _lookup(group, rows, cols, rv, cv)
                text = _cell_text(c)
                if paper_table and c is not None:
                    ref = paper_table.get(_paper_key(c))
                    text += f" | {ref[0]:.1f} ± {ref[1]:.1f}" if ref else " | -"
                elif paper_rows and c is not None:
                    value = paper_rows.get(_show(rv), {}).get(metric)
                    text += f" | {value:.{_digits(metric)}f}" if value is not None else " | -"
                cells_text.append(text)
            t.add_row(escape(_show(rv)) if rows else "", *(escape(c) for c in cells_text))
        console.print(t)
    if any(c.within_budget is False for c in cells):
        b = budget or BudgetConfig()
        console.print(escape(f"* over budget: solve time {b.statistic} above {100 * b.fraction:g} % of the sample time "
                      "(the paper's filter; '-' in its Table II)"))
    return out.getvalue()


def _digits(metric: str) -> int:
    return _METRIC_DIGITS.get(metric, 1)


def _cell_text(c: CellStats | None) -> str:
    if c is None:
        return ""
    if c.value_mean is None:
        return "failed" if c.trials_failed else "-"
    digits = _digits(c.metric)
    text = f"{c.value_mean:.{digits}f} ± {c.value_std:.{digits}f}"
    if c.within_budget is False:
        text += "*"
    if c.trials_failed:
        text += f" ({c.trials_failed} failed)"
    return text


# ------------------------------------------------------------------------------------------------ structure
@dataclass(frozen=True)
class Structure:
    """How the metric depends on the horizon's time span N / f (the paper's reading of Table I)."""

    spearman_rho: float  # rank correlation of span and metric: < 0 when longer spans track better
    spearman_p: float
    quartile_spans_s: tuple[float, ...]  # mean span of each quarter of the cells sorted by span
    quartile_means: tuple[float, ...]  # mean metric in each quarter
    worst: tuple[float, int, float]  # (rate Hz, steps, metric)
    best: tuple[float, int, float]
    worst_is_fastest_shortest: bool  # the paper's lower-left corner: highest frequency, fewest steps

    @property
    def saturation(self) -> float:
        """Drop between the two longest-span quarters over the drop between the two shortest (small: saturated)."""
        q = self.quartile_means
        first = q[0] - q[1]
        return (q[-2] - q[-1]) / first if len(q) >= 4 and first > 0 else math.nan

    def describe(self) -> str:
        q = ", ".join(f"{s:.2f} s: {m:.1f}" for s, m in zip(self.quartile_spans_s, self.quartile_means, strict=True))
        return (
            f"metric vs horizon span N/f: Spearman rho {self.spearman_rho:+.2f} (p {self.spearman_p:.2g}); "
            f"by quarter of span [{q}]; saturation {self.saturation:.2f} (drop in the longest quarters over the "
            f"drop in the shortest); worst {self.worst[2]:.1f} at {self.worst[0]:g} Hz x {self.worst[1]} steps"
            f"{' (highest frequency, shortest horizon)' if self.worst_is_fastest_shortest else ''}; "
            f"best {self.best[2]:.1f} at {self.best[0]:g} Hz x {self.best[1]} steps"
        )


def horizon_structure(cells: list[CellStats]) -> Structure | None:
    """None when fewer than four cells have a value, or the sweep is not over frequency and horizon both (nothing
    to rank: a sweep over other parameters, such as the MPCC's weights, or the horizon alone beside another axis)."""
    have = [c for c in cells if c.value_mean is not None]
    if len(have) < 4 or len({c.rate_hz for c in have}) < 2 or len({c.horizon_steps for c in have}) < 2:
        return None
    spans = np.array([c.horizon_s for c in have])
    if np.unique(spans).size < 2:
        return None
    vals = np.array([c.value_mean for c in have], dtype=float)
    rho, p = spearmanr(spans, vals)
    order = np.argsort(spans, kind="stable")
    quarters = [q for q in np.array_split(order, 4) if q.size]
    worst, best = have[int(np.argmax(vals))], have[int(np.argmin(vals))]
    corner = max(c.rate_hz for c in have), min(c.horizon_steps for c in have)
    return Structure(
        spearman_rho=float(rho),
        spearman_p=float(p),
        quartile_spans_s=tuple(float(spans[q].mean()) for q in quarters),
        quartile_means=tuple(float(vals[q].mean()) for q in quarters),
        worst=(worst.rate_hz, worst.horizon_steps, float(worst.value_mean)),
        best=(best.rate_hz, best.horizon_steps, float(best.value_mean)),
        worst_is_fastest_shortest=(worst.rate_hz, worst.horizon_steps) == corner,
    )


# ------------------------------------------------------------------------------------------------ figure
def write_heatmap(
    cells: list[CellStats], rows: str | None, cols: str | None, path: Path, title: str, paper: str = "none"
) -> Path | None:
    """A heat map like the paper's Tables I-II: colour = mean metric, text = mean ± std, over budget hatched.

    One panel per value of the other grid axes, and the paper's table as a last panel when asked.
    Returns None when there is nothing to draw (no cell with a value).
    """
    if not any(c.value_mean is not None for c in cells):
        return None
    groups = _groups(cells, rows, cols)
    paper_title, paper_table = PAPER_TABLES.get(paper, ("", {}))
    panels = len(groups) + (1 if paper_table else 0)
    row_vals, col_vals = _axis_values(cells, rows), _axis_values(cells, cols)
    fig_w = max(4.0, 1.0 + 1.15 * len(col_vals)) * min(panels, 3)
    fig_h = max(3.0, 1.2 + 0.55 * len(row_vals)) * math.ceil(panels / 3)
    fig, axes = subplots(math.ceil(panels / 3), min(panels, 3), figsize=(fig_w, fig_h), squeeze=False)
    values = [c.value_mean for c in cells if c.value_mean is not None]
    vmin, vmax = min(values), max(values)
    if paper_table:
        vmin = min(vmin, *(m for m, _ in paper_table.values()))
        vmax = max(vmax, *(m for m, _ in paper_table.values()))
    norm = LogNorm(vmin=max(vmin, 1e-3), vmax=max(vmax, vmin * 1.01, 1e-3))
    flat = axes.ravel()
    unit = _METRIC_LABEL[cells[0].metric]
    image = None
    for ax, (label, group) in zip(flat, groups.items(), strict=False):
        grid = np.full((len(row_vals), len(col_vals)), np.nan)
        for i, rv in enumerate(row_vals):
            for j, cv in enumerate(col_vals):
                c = _lookup(group, rows, cols, rv, cv)
                if c is None or c.value_mean is None:
                    continue
                grid[i, j] = c.value_mean
                over = c.within_budget is False
                d = _digits(c.metric)
                ax.text(j, i, f"{c.value_mean:.{d}f}\n± {c.value_std:.{d}f}" + ("\nover budget" if over else ""),
                        ha="center", va="center", fontsize=7, color=_ink(norm, c.value_mean))
                if over:
                    ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, hatch="///",
                                                              edgecolor="grey", linewidth=0))
        image = ax.imshow(grid, cmap="viridis_r", norm=norm, aspect="auto")
        _label_axes(ax, rows, cols, row_vals, col_vals, f"{title}{chr(10) + label if label else ''}")
    if paper_table:
        ax = flat[len(groups)]
        prow = sorted({k[0] for k in paper_table})
        pcol = sorted({k[1] for k in paper_table})
        grid = np.full((len(prow), len(pcol)), np.nan)
        for (f, n), (m, s) in paper_table.items():
            i, j = prow.index(f), pcol.index(n)
            grid[i, j] = m
            ax.text(j, i, f"{m:.1f}\n± {s:.1f}", ha="center", va="center", fontsize=7, color=_ink(norm, m))
        ax.imshow(grid, cmap="viridis_r", norm=norm, aspect="auto")
        _label_axes(ax, "frequency [Hz]", "horizon [steps]", prow, pcol, paper_title)
    for ax in flat[panels:]:
        ax.set_visible(False)
    if image is not None:
        fig.colorbar(image, ax=list(flat[:panels]), label=unit, shrink=0.8)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    return path


def _ink(norm: Any, value: float) -> str:
    """Text colour readable on the cell: white on the dark (large) end of viridis_r."""
    return "white" if float(norm(value)) > 0.55 else "black"


def _label_axes(ax: Any, rows: str | None, cols: str | None, row_vals: list[Any], col_vals: list[Any],
                title: str) -> None:
    ax.set_xticks(range(len(col_vals)), [_show(v) for v in col_vals] if cols else [""])
    ax.set_yticks(range(len(row_vals)), [_show(v) for v in row_vals] if rows else [""])
    ax.set_xlabel(cols.split(".")[-1] if cols else "")
    ax.set_ylabel(rows.split(".")[-1] if rows else "")
    ax.set_title(title, fontsize=9)

"""``analyze``'s tables: one row of headline numbers per run, and runs grouped by mission and controller with
mean ± std over trials; written as Markdown, CSV or JSON.

Columns are the paper's: position error (Fig. 6, 8), solver time and deadline misses (Table IV), step response
(Table VI), 003's metrics, seed 000's path metrics (lap time, contour error; MPCC's own contour and lag), the
disturbance estimate, fallbacks, mode changes and the mission's AF/PFM.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mpcflight.analysis.summary import FlightSummary

__all__ = ["COLUMNS", "comparison", "flown_controller", "fmt_value", "run_row", "to_csv", "to_json", "to_markdown"]

# (key, heading, unit) of the per-run row, in print order
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("log", "log", ""),
    ("mission", "mission", ""),
    ("controller", "controller", ""),
    ("seed", "seed", ""),
    ("complete", "complete", ""),
    ("lost_s", "data lost", "s"),
    ("rmse_cm", "RMSE", "cm"),
    ("mean_cm", "mean |e|", "cm"),
    ("std_cm", "std |e|", "cm"),
    ("max_cm", "max |e|", "cm"),
    ("mean_x_cm", "mean e_x", "cm"),
    ("mean_y_cm", "mean e_y", "cm"),
    ("mean_z_cm", "mean e_z", "cm"),
    ("std_x_cm", "std e_x", "cm"),
    ("std_y_cm", "std e_y", "cm"),
    ("std_z_cm", "std e_z", "cm"),
    ("max_x_cm", "max |e_x|", "cm"),
    ("max_y_cm", "max |e_y|", "cm"),
    ("max_z_cm", "max |e_z|", "cm"),
    ("solve_mean_ms", "solve mean", "ms"),
    ("solve_std_ms", "solve std", "ms"),
    ("solve_p99_ms", "solve p99", "ms"),
    ("solve_max_ms", "solve max", "ms"),
    ("deadline_ms", "deadline", "ms"),
    ("deadline_misses", "deadline misses", ""),
    ("steps", "steps", ""),
    ("rise_s", "rise time", "s"),
    ("overshoot_pct", "overshoot", "%"),
    ("settling_s", "settling time", "s"),
    ("global_error_m", "global error", "m"),
    ("step_error_m", "step error", "m"),
    ("velocity_error_mps", "velocity error", "m/s"),
    ("flight_time_s", "flight time", "s"),
    ("laps", "laps", ""),
    ("lap_time_s", "lap time", "s"),
    ("contour_mean_cm", "contour mean", "cm"),
    ("contour_std_cm", "contour std", "cm"),
    ("contour_max_cm", "contour max", "cm"),
    ("progress_mean_mps", "progress speed", "m/s"),
    ("progress_max_mps", "progress max", "m/s"),
    ("mpcc_contour_mean_cm", "MPCC contour mean", "cm"),
    ("mpcc_lag_mean_cm", "MPCC lag mean", "cm"),
    ("mpcc_lag_std_cm", "MPCC lag std", "cm"),
    ("dist_mean_n", "|d_est| mean", "N"),
    ("dist_std_n", "|d_est| std", "N"),
    ("dist_truth_n", "|d_true| mean", "N"),
    ("dist_error_rms_n", "d error rms", "N"),
    ("ekf_rmse_cm", "EKF RMSE", "cm"),
    ("fallback_ticks", "fallback ticks", ""),
    ("mode_changes", "mode changes", ""),
    ("saturation_pct", "saturation", "%"),
    ("af_lmpc_pct", "AF LMPC", "%"),
    ("pfm_lmpc_pct", "PFM LMPC", "%"),
    ("af_nmpc_pct", "AF NMPC", "%"),
    ("pfm_nmpc_pct", "PFM NMPC", "%"),
)
_TEXT = {"log", "mission", "controller", "seed", "complete"}


def _mean(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def flown_controller(summary: FlightSummary) -> str:
    """The controller that flew most ticks, else the one the mission asked for. A contouring controller (MPCC)
    that flew is the flight's even with fewer ticks: it flies the track, its approach kind the rest."""
    if summary.contouring is not None and summary.controllers.get(summary.controller):
        return summary.controller
    if summary.controllers:
        return max(summary.controllers.items(), key=lambda kv: kv[1])[0]
    return summary.controller


def run_row(summary: FlightSummary) -> dict[str, Any]:
    """One run's headline numbers (None where the log cannot tell)."""
    row: dict[str, Any] = dict.fromkeys(k for k, _, _ in COLUMNS)
    row |= {"log": summary.path.name, "mission": summary.mission or summary.path.stem,
            "controller": flown_controller(summary), "seed": summary.seed,
            "complete": "yes" if summary.log_complete else "no", "lost_s": summary.lost_s}
    if (e := summary.track or summary.hover) is not None:
        row |= {"rmse_cm": 100 * e.rmse_m, "mean_cm": 100 * e.mean_m, "std_cm": 100 * e.std_m, "max_cm": 100 * e.max_m}
        for i, axis in enumerate("xyz"):
            row[f"mean_{axis}_cm"] = 100 * e.axis_mean_m[i]
            row[f"std_{axis}_cm"] = 100 * e.axis_std_m[i]
            row[f"max_{axis}_cm"] = 100 * e.axis_max_abs_m[i]
    if (s := summary.solve) is not None:
        row |= {"solve_mean_ms": 1e3 * s.mean_s, "solve_std_ms": 1e3 * s.std_s, "solve_p99_ms": 1e3 * s.p99_s,
                "solve_max_ms": 1e3 * s.max_s}
        row["deadline_ms"] = 1e3 * s.deadline_s if s.deadline_s is not None else None
    if summary.control_ticks:
        row["deadline_misses"] = summary.deadline_misses
        row["fallback_ticks"] = sum(summary.fallbacks.values())
    if summary.steps:
        m = [st.metrics for st in summary.steps]
        row |= {"steps": len(m), "rise_s": _mean([x.rise_time_s for x in m]),
                "overshoot_pct": _mean([x.overshoot_pct for x in m]),
                "settling_s": _mean([x.settling_time_s for x in m])}
    if summary.track is not None:
        row |= {"global_error_m": summary.global_error_m, "step_error_m": summary.step_error_m}
    if (m := summary.seed003) is not None:
        row["velocity_error_mps"] = m.velocity_error_mps
    row["flight_time_s"] = summary.completion_time_s
    if (p := summary.path_metrics) is not None:
        row |= {"laps": p.laps, "lap_time_s": p.lap_time_mean_s, "contour_mean_cm": 100 * p.contour_mean_m,
                "contour_std_cm": 100 * p.contour_std_m, "contour_max_cm": 100 * p.contour_max_m,
                "progress_mean_mps": p.progress_mean_mps, "progress_max_mps": p.progress_max_mps}
    if (c := summary.contouring) is not None:
        row |= {"mpcc_contour_mean_cm": 100 * c.contour_mean_m, "mpcc_lag_mean_cm": 100 * c.lag_mean_m,
                "mpcc_lag_std_cm": 100 * c.lag_std_m}
    if (d := summary.disturbance) is not None:
        row |= {"dist_mean_n": d.estimate_mean_n, "dist_std_n": d.estimate_std_n, "dist_truth_n": d.truth_mean_n,
                "dist_error_rms_n": d.error.rmse_m}
    if summary.estimate is not None:
        row["ekf_rmse_cm"] = 100 * summary.estimate.rmse_m
    row["mode_changes"] = len(summary.mode_changes)
    if summary.saturation_fraction is not None:
        row["saturation_pct"] = 100 * summary.saturation_fraction
    for key, value in summary.feasibility.items():
        row[f"{key}_pct"] = 100 * value
    return row


def comparison(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Runs grouped by (mission, controller): trial count, and (mean, std) of every numeric column."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((str(row["mission"]), str(row["controller"])), []).append(row)
    out = []
    for (mission, controller), members in sorted(groups.items()):
        entry: dict[str, Any] = {"mission": mission, "controller": controller, "trials": len(members)}
        for key, _, _ in COLUMNS:
            if key in _TEXT:
                continue
            vals = [float(r[key]) for r in members if isinstance(r.get(key), int | float)]
            entry[key] = (float(np.mean(vals)), float(np.std(vals))) if vals else None
        out.append(entry)
    return out


def fmt_value(value: Any, digits: int = 3) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, tuple):
        mean, std = value
        return f"{fmt_value(mean, digits)} ± {fmt_value(std, digits)}"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "n/a"
        return f"{value:.{digits}g}" if abs(value) >= 1e4 or (value != 0 and abs(value) < 1e-3) else f"{value:.3f}"
    return str(value)


def _heading(key: str, heading: str, unit: str) -> str:
    return f"{heading} [{unit}]" if unit else heading


def to_markdown(rows: Sequence[dict[str, Any]], groups: Sequence[dict[str, Any]] | None = None) -> str:
    """Runs as rows; then, for several runs, the comparison (mean ± std over trials)."""
    cols = [(k, h, u) for k, h, u in COLUMNS if any(r.get(k) is not None for r in rows)]
    lines = ["## Runs", "", "| " + " | ".join(_heading(*c) for c in cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt_value(r.get(k)) for k, _, _ in cols) + " |" for r in rows]
    if groups:
        gcols = [(k, h, u) for k, h, u in COLUMNS if k not in _TEXT and any(g.get(k) is not None for g in groups)]
        lines += ["", "## Comparison (mean ± std over trials)", "",
                  "| mission | controller | trials | " + " | ".join(_heading(*c) for c in gcols) + " |",
                  "|" + "---|" * (3 + len(gcols))]
        lines += ["| " + " | ".join([g["mission"], g["controller"], str(g["trials"])]
                                    + [fmt_value(g.get(k)) for k, _, _ in gcols]) + " |" for g in groups]
    return "\n".join(lines) + "\n"


def to_csv(rows: Sequence[dict[str, Any]]) -> str:
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow([_heading(*c) for c in COLUMNS])
    for r in rows:
        writer.writerow(["" if r.get(k) is None else r[k] for k, _, _ in COLUMNS])
    return out.getvalue()


def _plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def to_json(summaries: Sequence[FlightSummary]) -> str:
    """Everything: each run's full summary (events included), its row, and the comparison."""
    rows = [run_row(s) for s in summaries]
    doc = {"runs": [{"row": r, "summary": _plain(s)} for r, s in zip(rows, summaries, strict=True)],
           "comparison": [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()}
                          for g in comparison(rows)]}
    return json.dumps(doc, indent=2, allow_nan=False, default=str) + "\n"

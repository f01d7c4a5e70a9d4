"""`mpcflight analyze LOG...`: each run's numbers, a comparison over several, tables and a flight report."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.table import Table

from companion.model.vehicle_model import VehicleModel, load_vehicle_model
from flightcore.cli_args import writable_dir, writable_file
from mpcflight.analysis.feasibility import mission_feasibility
from mpcflight.analysis.report import ReportSeries, write_report
from mpcflight.analysis.summary import describe_parts, format_summary, summarize
from mpcflight.analysis.tables import comparison, fmt_value, run_row, to_csv, to_json, to_markdown
from mpcflight.commands import VERBS
from mpcflight.identify.model_fit import identify
from mpcflight.identify.project_log import EXCITATION, log_vehicle_model, read_project_log
from mpcflight.identify.series import IdentifyError
from mpcflight.logread import LogError, inspect

if TYPE_CHECKING:
    from mpcflight.logread import LogInfo


def run(args: argparse.Namespace) -> int:
    summaries = []
    failed = 0
    for path in args.logs:
        observer = None
        if args.report:
            observer = ReportSeries()
        try:
            empty = _nothing_to_analyse(inspect(path))
            if empty:
                print(f"analyze: {path}: nothing to analyse: {empty}", file=sys.stderr)
                failed += 1
                continue
            summary = summarize(path, observer)  # the same bytes' inspect() is remembered: read once
        except LogError as exc:
            print(f"analyze: {exc}", file=sys.stderr)
            failed += 1
            continue
        except OSError as exc:
            print(f"analyze: {path}: cannot read: {exc.strerror or exc}", file=sys.stderr)
            failed += 1
            continue
        if not summary.feasibility and not args.no_recipe:
            values, source = mission_feasibility(str(path))
            summary = dataclasses.replace(summary, feasibility=values, feasibility_source=source)
        if not summary.log_complete:
            print(f"analyze: {path} is incomplete; analysed what it holds:", file=sys.stderr)
            for line in describe_parts(summary):
                print(f"  {line}", file=sys.stderr)
        print(format_summary(summary))
        if observer is not None:
            out = _report_path(path, args.report_dir)
            write_report(summary, observer, out, _identification(path))
            print(f"report: {out}")
        summaries.append(summary)
    if not summaries:
        return 2
    rows = [run_row(s) for s in summaries]
    groups = comparison(rows) if len(rows) > 1 else []
    if groups:
        _print_comparison(Console(width=160, highlight=False), groups)
    for target, text in ((args.md, to_markdown(rows, groups)), (args.csv, to_csv(rows)), (args.json, None)):
        if target is None:
            continue
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(text if text is not None else to_json(summaries))
        except OSError as exc:  # checked when parsed; gone since
            print(f"analyze: cannot write {target}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        print(f"wrote {target}")
    return 1 if failed else 0


def _nothing_to_analyse(info: LogInfo) -> str:
    """Why a log holds nothing a summary could be made of ("" if it holds messages): a writer killed before
    its first chunk leaves a header, metadata and attachments, and not one message."""
    if info.message_count:
        return ""
    if info.complete:
        return "the log holds no messages"
    return (f"no messages: the log ends at byte {info.truncated_at_byte}, before its first chunk "
            "(its writer stopped before it logged anything)")


def _report_path(log: Path, report_dir: Path | None) -> Path:
    name = log.with_suffix(".html").name
    return (report_dir / name) if report_dir is not None else log.with_suffix(".html")


_COMPARED = (("rmse_cm", "RMSE cm"), ("max_cm", "max cm"), ("solve_mean_ms", "solve ms"),
             ("solve_p99_ms", "p99 ms"), ("deadline_misses", "misses"), ("overshoot_pct", "overshoot %"),
             ("settling_s", "settling s"), ("velocity_error_mps", "vel err m/s"), ("lap_time_s", "lap s"),
             ("contour_mean_cm", "contour cm"), ("contour_max_cm", "contour max cm"), ("af_lmpc_pct", "AF LMPC %"),
             ("pfm_lmpc_pct", "PFM LMPC %"))


def _print_comparison(console, groups) -> None:
    compared = [(k, h) for k, h in _COMPARED if any(g.get(k) is not None for g in groups)]  # no all-n/a column
    table = Table(title="Comparison: mean ± std over trials", box=None, padding=(0, 1))
    for heading in ("mission", "controller", "trials", *(h for _, h in compared)):
        table.add_column(heading, no_wrap=True)
    for g in groups:
        table.add_row(g["mission"], g["controller"], str(g["trials"]), *(fmt_value(g.get(k)) for k, _ in compared))
    console.print(table)


def _identification(path: Path) -> object | None:
    """``identify`` on a log of the identification mission (it holds the pulses), for the report; None else."""
    try:
        if EXCITATION not in inspect(path).topics:
            return None
        logged = log_vehicle_model(path)
        base = VehicleModel.model_validate(logged) if logged else load_vehicle_model("default_quad")
        return identify([read_project_log(path)], base)
    except (IdentifyError, LogError, ValueError) as exc:
        print(f"analyze: {path}: no identification in the report: {exc}", file=sys.stderr)
        return None


def register(sub: argparse._SubParsersAction) -> None:
    a = sub.add_parser("analyze", help=VERBS["analyze"])
    a.add_argument("logs", type=Path, nargs="+", metavar="LOG", help="MCAP run logs (merged or one process's)")
    a.add_argument("--md", type=writable_file, metavar="FILE", help="write the tables as Markdown")
    a.add_argument("--csv", type=writable_file, metavar="FILE", help="write one row per run as CSV")
    a.add_argument("--json", type=writable_file, metavar="FILE", help="write every number (and the events) as JSON")
    a.add_argument("--report", action="store_true", help="write a self-contained HTML flight report per log")
    a.add_argument("--report-dir", type=writable_dir, metavar="DIR",
                   help="where the reports go (default: beside the log)")
    a.add_argument("--no-recipe", action="store_true",
                   help="do not evaluate the recipe on the attached mission when the log holds no AF/PFM")
    a.set_defaults(func=run)

"""Run a sweep: fly the runs that have no result yet, on local processes or Dask, then write the table.

Interrupting (Ctrl-C, SIGTERM) stops the flights in progress and keeps every finished run; the same command
continues where it stopped. Output folder::

    sweep.yaml        the sweep as resolved (for the record)
    runs.jsonl        one record per finished run (the resume state)
    missions/ logs/ output/   each run's mission variant, merged MCAP log, and what its processes printed
    runs.csv table.csv table.parquet heatmap.png report.txt
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil
import yaml

from mpcflight.sweep.backends import make_backend
from mpcflight.sweep.progress import SweepProgress
from mpcflight.sweep.spec import RunSpec, Sweep
from mpcflight.sweep.store import ResultStore
from mpcflight.sweep.table import (
    CellStats,
    aggregate,
    format_table,
    horizon_structure,
    write_heatmap,
    write_runs_csv,
    write_table,
)
from mpcflight.sweep.worker import fly_run, kill_descendants

__all__ = ["SweepOutcome", "job_for", "report_sweep", "run_sweep"]


@dataclass
class SweepOutcome:
    out_dir: Path
    total: int  # runs in the sweep
    already_done: int  # finished before this call
    flown: int  # flown by this call
    failed: int  # failed among all counted runs
    interrupted: bool
    wall_s: float
    backend: str = ""
    cells: list[CellStats] = field(default_factory=list)
    files: dict[str, Path] = field(default_factory=dict)
    report: str = ""

    @property
    def complete(self) -> bool:
        return not self.interrupted and self.already_done + self.flown == self.total


def job_for(run: RunSpec, out_dir: Path) -> dict[str, Any]:
    return {"run_id": run.run_id, "cell_id": run.cell_id, "trial": run.trial, "params": run.params,
            "fingerprint": run.fingerprint, "mission_yaml": run.mission_yaml, "controller": run.controller,
            "rate_hz": run.rate_hz, "horizon_steps": run.horizon_steps,
            "out_dir": str(Path(out_dir).resolve())}


@contextlib.contextmanager
def _term_as_interrupt() -> Iterator[None]:
    """SIGTERM ends a sweep like Ctrl-C (finished runs kept); only possible from the main thread."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _detail(rec: dict[str, Any]) -> str:
    if rec.get("status") != "ok":
        return f"FAILED {rec.get('error', '')}"[:160]
    p99 = rec.get("solve_p99_s")
    lap = rec.get("lap_time_s")
    path = f", lap {lap:.2f} s, contour {100 * rec['contour_mean_m']:.1f} cm" if lap is not None else ""
    return (f"RMSE {100 * rec['rmse_m']:.1f} cm{path}, solve p99 {1e3 * p99:.1f} ms" if p99 is not None
            else f"RMSE {100 * rec['rmse_m']:.1f} cm{path}") + f", {rec.get('wall_s', 0):.0f} s"


def run_sweep(
    sweep: Sweep,
    out_dir: Path,
    *,
    cluster: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    retry_failed: bool = False,
    echo: Callable[[str], None] = print,
) -> SweepOutcome:
    """Fly what is missing (all of it the first time), then aggregate every result that matches the sweep."""
    t0 = time.monotonic()
    runs = sweep.runs()  # validates every variant before anything flies
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "sweep.yaml").write_text(
        yaml.safe_dump({"source": sweep.source, **sweep.spec.model_dump()}, sort_keys=False), encoding="utf-8"
    )
    store = ResultStore(out_dir)
    plan = store.resume(runs, retry_failed)
    cells = len({r.cell_id for r in runs})
    notes = []
    if plan.done:
        notes.append(f"{len(plan.done)} already finished")
    if plan.stale:
        notes.append(f"{plan.stale} stale (mission changed since) flown again")
    if plan.retried:
        notes.append(f"{plan.retried} failed flown again")
    if store.skipped_lines:
        notes.append(f"{store.skipped_lines} unreadable result lines ignored")
    echo(f"sweep {sweep.name}: {len(runs)} runs ({cells} cells x {sweep.spec.trials} trials) -> {out_dir}"
         + (f"; {', '.join(notes)}" if notes else "") + f"; {len(plan.pending)} to fly")
    interrupted = False
    flown = 0
    backend_name = ""
    if plan.pending:
        before = {p.pid for p in psutil.Process().children()}  # not ours to stop on an interrupt
        backend = make_backend(cluster, workers)
        backend_name = f"{backend.name}, {backend.workers} workers"
        echo(f"running on {backend_name}")
        bar = SweepProgress(len(plan.pending), sweep.name, progress)
        try:
            with _term_as_interrupt():
                for _, rec in backend.run(fly_run, [job_for(run, out_dir) for run in plan.pending]):
                    store.append(rec)
                    flown += 1
                    bar.advance(rec["run_id"], rec.get("status") == "ok", _detail(rec))
        except KeyboardInterrupt:
            interrupted = True
            kill_descendants(os.getpid(), spare=before)  # the workers and the flights in progress
        finally:
            bar.close()
            backend.close(cancel=interrupted)
            if interrupted:  # a worker the pool was starting while we killed the others must not fly on
                kill_descendants(os.getpid(), spare=before)
        if interrupted:
            echo(f"sweep {sweep.name} interrupted: {flown} runs finished this time, "
                 f"{len(plan.pending) - flown} left; run the same command again to continue")
    outcome = report_sweep(sweep, out_dir, echo=echo if not interrupted else (lambda _: None))
    outcome.already_done = len(plan.done)
    outcome.flown = flown
    outcome.interrupted = interrupted
    outcome.wall_s = time.monotonic() - t0
    outcome.backend = backend_name
    return outcome


def report_sweep(sweep: Sweep, out_dir: Path, echo: Callable[[str], None] = print) -> SweepOutcome:
    """Aggregate the results that match the sweep's runs; write runs.csv, table.csv/.parquet, heatmap.png, report."""
    out_dir = Path(out_dir)
    runs = sweep.runs()
    recs = ResultStore(out_dir).records()
    records = [recs[r.run_id] for r in runs if r.run_id in recs and recs[r.run_id].get("fingerprint") == r.fingerprint]
    outcome = SweepOutcome(out_dir, len(runs), len(records), 0, sum(r.get("status") != "ok" for r in records),
                           False, 0.0)
    if not records:
        outcome.report = f"sweep {sweep.name}: no results yet in {out_dir}"
        echo(outcome.report)
        return outcome
    spec = sweep.spec
    rows, cols = sweep.table_axes()
    cells = aggregate(records, spec.budget, spec.table.metric)
    files = {"runs": out_dir / "runs.csv", "table": out_dir / "table.csv"}
    write_runs_csv(records, files["runs"])
    parquet = write_table(cells, files["table"], out_dir / "table.parquet")
    if parquet is not None:
        files["parquet"] = parquet
    title = f"sweep {sweep.name}"
    heat = write_heatmap(cells, rows, cols, out_dir / "heatmap.png", title, spec.paper)
    if heat is not None:
        files["heatmap"] = heat
    parts = [format_table(cells, rows, cols, title, spec.paper, spec.budget)]
    for metric in spec.table.also:  # further tables of the same cells (path metrics beside the error)
        if metric != spec.table.metric:
            parts.append(format_table(aggregate(records, spec.budget, metric), rows, cols, title, spec.paper,
                                      spec.budget))
    # the LMPC paper's reading of span against error: for a sweep over frequency and horizon (not one where they
    # differ only because the controllers do, as the LMPC's 40 Hz beside a velocity MPC's 20)
    swept = {"controller.rate_hz", "controller.horizon_steps"} <= set(sweep.axes)
    structure = horizon_structure(cells) if swept else None
    if structure is not None:
        parts.append(structure.describe())
    ok = [r for r in records if r.get("status") == "ok"]
    if ok:
        walls = [r["wall_s"] for r in ok if r.get("wall_s")]
        rtf = [r["rtf"] for r in ok if r.get("rtf")]
        per_core = [r["rtf_per_core"] for r in ok if r.get("rtf_per_core")]
        parts.append(
            f"{len(ok)} runs ok, {outcome.failed} failed; per run: wall {sum(walls) / len(walls):.1f} s, "
            f"lockstep real-time factor {sum(rtf) / max(len(rtf), 1):.2f} (sim s per wall s), "
            f"{sum(per_core) / max(len(per_core), 1):.2f} per core (sim s per CPU s of the flight)"
        )
    flown = sorted({c for cell in cells for c in cell.controllers_flown})
    asked = sorted({cell.controller for cell in cells})
    if flown and set(flown) != set(asked):
        parts.append(f"note: the sweep asked for {', '.join(asked)} but the companion flew {', '.join(flown)}")
    failed = [c for c in cells if c.errors]
    for c in failed[:5]:
        parts.append(f"failed in {c.cell_id}: {c.errors[0]}")
    parts.append("files: " + ", ".join(str(p) for p in files.values()))
    outcome.cells = cells
    outcome.files = files
    outcome.report = "\n".join(parts)
    (out_dir / "report.txt").write_text(outcome.report + "\n", encoding="utf-8")
    files["report"] = out_dir / "report.txt"
    echo(outcome.report)
    return outcome

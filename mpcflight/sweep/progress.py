"""Sweep progress: a rich bar with an ETA on a terminal, one line per finished run otherwise (CI logs)."""

from __future__ import annotations

import sys
import time

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class SweepProgress:
    def __init__(self, total: int, label: str, enabled: bool = True) -> None:
        self.total = total
        self.done = 0
        self.failed = 0
        self.enabled = enabled and total > 0
        self._t0 = time.monotonic()
        self._bar: Progress | None = None
        if self.enabled and sys.stderr.isatty():
            self._bar = Progress(
                TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                TextColumn("{task.fields[status]}"), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                console=Console(stderr=True),  # where the isatty test looked: stdout keeps only the report
            )
            self._bar.start()
            self._task = self._bar.add_task(label, total=total, status="")

    def eta_s(self) -> float | None:
        """Remaining runs at the mean pace so far (the pool runs in parallel, so this is wall time)."""
        if self.done == 0:
            return None
        return (time.monotonic() - self._t0) / self.done * (self.total - self.done)

    def advance(self, run_id: str, ok: bool, detail: str) -> None:
        self.done += 1
        self.failed += 0 if ok else 1
        if not self.enabled:
            return
        status = f"{self.failed} failed" if self.failed else ""
        if self._bar is not None:
            self._bar.update(self._task, advance=1, status=status)
            return
        eta = self.eta_s()
        eta_text = f"ETA {int(eta // 60)}:{int(eta % 60):02d}" if eta is not None else ""
        print(f"[{self.done}/{self.total}] {run_id}: {detail}  {eta_text}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

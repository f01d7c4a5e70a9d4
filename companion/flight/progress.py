"""Mission progress on the terminal: a rich bar on a TTY, a line every 10 % otherwise (CI logs)."""

from __future__ import annotations

import sys
from typing import Any

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class MissionProgress:
    def __init__(self, total_s: float, label: str, enabled: bool = True) -> None:
        self.total_s = max(total_s, 1e-6)
        self.label = label
        self.enabled = enabled
        self._tty = enabled and sys.stderr.isatty()
        self._next_pct = 10
        self._bar: Progress | None = None
        self._task = None
        if self._tty:
            self._bar = Progress(
                TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[status]}"),
                TimeElapsedColumn(), TimeRemainingColumn(), transient=False,
            )
            self._bar.start()
            self._task = self._bar.add_task(label, total=self.total_s, status="")

    def update(self, mission_t_s: float, status: str) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(self._task, completed=min(mission_t_s, self.total_s), status=status)
            return
        pct = 100.0 * mission_t_s / self.total_s
        if pct >= self._next_pct:
            print(f"{self.label}: {min(pct, 100.0):3.0f} %  {status}", file=sys.stderr, flush=True)
            self._next_pct += 10

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


def contouring_status(state: Any) -> str:
    """Where a contouring controller is (``control.contouring.ContouringState``), as people read it: the lap it
    flies of how many, the distance into that lap of its length, the contour error ("lap 2/3, 4.1 m of 8.8 m,
    contour 3.2 cm")."""
    length = float(state.length_m)
    laps = max(1, round(float(state.end_m) / length)) if length > 0.0 else 1
    lap = min(max(int(state.lap) + 1, 1), laps)  # progress just behind the start (s < 0) is still lap 1
    into = float(state.progress_m) - (lap - 1) * length
    return f"lap {lap}/{laps}, {into:.1f} m of {length:.1f} m, contour {100.0 * float(state.contour_m):.1f} cm"

"""The sweep's progress: a bar with an ETA on a terminal, one line per run with an ETA in a CI log."""

from __future__ import annotations

import io
import re

import pytest

from mpcflight.sweep import progress as progress_module
from mpcflight.sweep.progress import SweepProgress


class _Clock:
    def __init__(self) -> None:
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def clock(monkeypatch) -> _Clock:
    clock = _Clock()
    monkeypatch.setattr(progress_module.time, "monotonic", clock)
    return clock


def test_log_lines_count_the_runs_and_give_the_eta_at_the_pace_so_far(clock, capsys):
    bar = SweepProgress(4, "grid")
    assert bar.eta_s() is None  # no pace yet
    clock.now_s += 30.0
    bar.advance("r1", True, "ok 3.1 cm")
    clock.now_s += 90.0
    bar.advance("r2", False, "FAILED: no heartbeat")
    assert bar.eta_s() == pytest.approx(120.0)  # 60 s a run so far, two runs left
    bar.close()
    lines = capsys.readouterr().err.splitlines()
    assert lines == ["[1/4] r1: ok 3.1 cm  ETA 1:30", "[2/4] r2: FAILED: no heartbeat  ETA 2:00"]
    assert (bar.done, bar.failed) == (2, 1)


def test_no_progress_prints_nothing_but_still_counts(clock, capsys):
    bar = SweepProgress(2, "grid", enabled=False)
    bar.advance("r1", False, "FAILED")
    bar.close()
    assert capsys.readouterr() == ("", "")
    assert (bar.done, bar.failed) == (1, 1)


def test_on_a_terminal_a_bar_with_the_eta_goes_to_stderr(monkeypatch, capsys):
    terminal = _Terminal()
    monkeypatch.setattr(progress_module.sys, "stderr", terminal)
    bar = SweepProgress(3, "table1")
    for run_id in ("a", "b", "c"):
        bar.advance(run_id, run_id != "b", "")
    bar.close()
    drawn = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", terminal.getvalue())  # the bar's cursor moves and colours
    last = drawn.strip().splitlines()[-1]
    assert "table1" in last and "3/3" in last and "1 failed" in last and "ETA" in last
    assert capsys.readouterr().out == ""  # stdout keeps only the report

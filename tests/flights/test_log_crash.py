"""Crash safety of the run log: a writer killed with SIGKILL loses at most about a second on either clock, wall
or log time (a lockstep run is faster than real time); real flights with one process killed mid-run are
analysed, and `analyze` says what was lost. The flights are marked slow."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from companion.mission.schema import load_mission
from mpcflight.analysis.summary import summarize
from mpcflight.cli import main
from mpcflight.fly import FlyOptions, fly
from mpcflight.logread import inspect, read_messages
from tests.flightcore.test_log_layout import independent_reader

REPO = Path(__file__).resolve().parents[2]
LOST_BOUND_S = 1.2  # the 1 s flush interval, plus a control tick and the flusher's own timing

_FAST_WRITER = """
import sys, time
from flightcore.runlog import RunLog
log = RunLog(sys.argv[1], flush_interval_s=1.0)
t_ns = 0
wall0 = time.monotonic()
while True:
    log.log("/fast", t_ns, {"t_s": t_ns * 1e-9, "payload": list(range(20))})
    t_ns += 10_000_000  # 10 ms of log time per message, a message every ~1 ms of wall: 10x real time
    if t_ns % 100_000_000 == 0:
        print(t_ns, flush=True)
    time.sleep(0.001)
"""


def test_sigkill_loses_at_most_about_a_second_of_log_time_when_faster_than_real_time(tmp_path: Path) -> None:
    path = tmp_path / "fast.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _FAST_WRITER, str(path)], cwd=REPO, stdout=subprocess.PIPE,
                            text=True)
    last = 0
    deadline = time.monotonic() + 30.0
    assert proc.stdout is not None
    for line in proc.stdout:
        last = int(line)
        if last >= 5_000_000_000 or time.monotonic() > deadline:  # 5 s of log time written (about 0.5 s wall)
            break
    proc.kill()
    proc.wait()
    info = inspect(path)
    assert not info.complete
    lost_s = (last - info.end_ns) * 1e-9
    assert info.end_ns > 0 and lost_s <= LOST_BOUND_S, f"lost {lost_s:.2f} s of log time"


# --------------------------------------------------------------------------------------------- real flights


def _mission(tmp_path: Path) -> Path:
    data = yaml.safe_load((REPO / "missions" / "lissajous_2.yaml").read_text())
    data |= {"name": "kill_test", "start_hold_s": 1.0, "end_hold_s": 1.0}
    path = tmp_path / "kill_test.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _tracked_s(part: Path) -> float:
    """How much of the track phase the companion's part already holds (log time, so machine load is moot)."""
    times = [m.data["t_s"] for m in read_messages(part, {"/companion/reference"}) if m.data.get("phase") == "track"]
    return times[-1] - times[0] if times else 0.0


def _killer(which: str, after_track_s: float = 3.0):
    """on_started callback: once the companion's part holds this much of the track, SIGKILL one process."""
    state: dict[str, float] = {}

    def on_started(plant: subprocess.Popen, companion: subprocess.Popen, parts: Path) -> None:
        def run() -> None:
            deadline = time.monotonic() + 120.0
            part = parts / "companion.mcap"
            while time.monotonic() < deadline and companion.poll() is None:
                time.sleep(0.3)
                try:
                    if part.exists() and _tracked_s(part) >= after_track_s:
                        break
                except ValueError:
                    pass  # mid-write: try again
            victim = companion if which == "companion" else plant
            state["killed_at"] = time.monotonic()
            victim.send_signal(signal.SIGKILL)

        threading.Thread(target=run, daemon=True).start()

    return on_started, state


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["companion", "plant"])
def test_a_flight_with_a_process_killed_is_analysed_and_the_loss_reported(tmp_path: Path, victim: str, capsys) -> None:
    path = _mission(tmp_path)
    on_started, state = _killer(victim)
    result = fly(load_mission(path), path, FlyOptions(log_dir=tmp_path / "logs", progress=False,
                                                      on_started=on_started))
    assert "killed_at" in state, "the flight ended before the kill"
    assert result.log_path is not None and result.log_path.exists()
    s = summarize(result.log_path)
    assert not s.log_complete
    [part] = [p for p in s.parts if not p.complete]
    assert part.process == victim
    assert part.lost_s is not None and part.lost_s <= LOST_BOUND_S, f"{victim} lost {part.lost_s} s"
    # 3 s of track were logged before the kill; the plant may have lost up to LOST_BOUND_S of its truth
    assert s.track is not None and s.track.count >= (3.0 - LOST_BOUND_S) * 40
    capsys.readouterr()
    assert main(["analyze", str(result.log_path), "--no-recipe"]) == 0
    out = capsys.readouterr()
    assert "incomplete" in out.err and f"{victim} log" in out.err and "lost" in out.err
    assert "INCOMPLETE" in out.out
    # the merged log is a finished MCAP file; the killed process's own part reads up to its cut
    parts = sorted((tmp_path / "logs" / ".parts").glob("*/"))[0]
    independent_reader(result.log_path)
    independent_reader(parts / f"{victim}.mcap", allow_unfinished=True)

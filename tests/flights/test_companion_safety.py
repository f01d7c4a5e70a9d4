"""The companion never abandons the vehicle: Ctrl-C mid-mission holds and lands; a dead autopilot is noticed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mpcflight.logread import read_messages
from tests.plant_harness import REPO, running_plant

pytestmark = pytest.mark.slow


def _companion(tmp_path: Path, port: int, mission: str, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "mpcflight", "run", str(REPO / "missions" / mission), "--url",
           f"udpin:127.0.0.1:{port}", "--log", str(tmp_path / "companion.mcap"), "--no-progress", *extra]
    return subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _wait_for_track(log_path: Path, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.5)
        if log_path.exists():
            try:
                if any(m.data.get("phase") == "track" for m in read_messages(log_path, {"/companion/reference"})):
                    return
            except ValueError:
                pass  # the writer is mid-chunk; try again
    raise AssertionError("the flight never reached the tracking phase")


def test_ctrl_c_holds_and_lands(tmp_path):
    with running_plant(tmp_path) as plant:
        comp = _companion(tmp_path, plant.client_port, "default.yaml")
        _wait_for_track(tmp_path / "companion.mcap", comp)
        comp.send_signal(signal.SIGINT)
        out, _ = comp.communicate(timeout=90)
        assert comp.returncode == 130, out  # interrupted, and safely down
        assert "stopped: landed and disarmed" in out
    events = [m.data["message"] for m in read_messages(tmp_path / "companion.mcap", {"/companion/events"})]
    assert any("stop requested" in e for e in events)
    loop = [m.data for m in read_messages(plant.log_path, {"/plant/attitude_loop"})]
    truth = [m.data for m in read_messages(plant.log_path, {"/plant/truth"})]
    assert not loop[-1]["armed"], "disarmed at the end"
    assert truth[-1]["on_ground"]
    vz = np.array([t["vel_ned_mps"][2] for t in truth])
    on_ground = np.array([t["on_ground"] for t in truth])
    touchdowns = np.flatnonzero(on_ground[1:] & ~on_ground[:-1])
    assert vz[touchdowns[-1]] < 1.0, "a gentle touchdown"


def test_dead_autopilot_is_reported(tmp_path):
    with running_plant(tmp_path, "--lockstep") as plant:
        comp = _companion(tmp_path, plant.client_port, "default.yaml", "--lockstep")
        _wait_for_track(tmp_path / "companion.mcap", comp)
        plant.proc.kill()
        out, _ = comp.communicate(timeout=60)
    assert comp.returncode == 1
    assert "link lost" in out or "stopped ticking" in out

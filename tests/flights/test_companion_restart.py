"""Process faults, end to end: the companion killed and restarted mid-flight, the plant restarted under it.

* Companion killed (SIGKILL) mid-flight: the plant's offboard-loss failsafe holds (the Hold-then-Land timing
  itself is tested in tests/plant/test_plant_failsafe.py). A companion started then takes the vehicle over: it does
  not arm or take off again, streams, switches to Offboard and flies its mission from where the vehicle is.
* Plant restarted (SIGKILL, a new process on the same ports): the companion notices the reset clock, discards
  its state and never sends the new plant a setpoint (its lockstep clock never starts, it stays disarmed).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from flightcore import px4
from mpcflight.logread import read_messages
from tests.flights.test_companion_safety import _wait_for_track
from tests.plant_harness import REPO, MavClient, free_udp_port

pytestmark = pytest.mark.slow

MISSION = {
    "name": "restart_hover",
    "controller": {"type": "lmpc"},
    "trajectory": {"type": "hover", "position_enu_m": [0.0, 0.0, 1.5], "duration_s": 30.0},
    "takeoff_altitude_m": 1.5,
    "start_hold_s": 0.5,
    "end_hold_s": 0.5,
}
ENV = dict(os.environ, PYTHONPATH=str(REPO))


def _plant(tmp_path: Path, name: str, client_port: int, plant_port: int, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "plant", "--lockstep", "--offboard-port", str(client_port), "--offboard-local-port",
           str(plant_port), "--gcs-port", "0", "--log", str(tmp_path / f"{name}.mcap"), "--stats",
           str(tmp_path / f"{name}_stats.json"), *extra]
    out = open(tmp_path / f"{name}_output.txt", "w")  # noqa: SIM115  (a file, not a pipe: a full pipe stalls it)
    return subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=out, stderr=subprocess.STDOUT)


def _companion(tmp_path: Path, name: str, mission: Path, port: int) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "mpcflight", "run", str(mission), "--url", f"udpin:127.0.0.1:{port}", "--lockstep",
           "--log", str(tmp_path / f"{name}.mcap"), "--no-progress"]
    return subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _events(path: Path) -> list[str]:
    return [m.data["message"] for m in read_messages(path, {"/companion/events"})]


def test_companion_killed_then_restarted_takes_over_from_the_failsafe_hold(tmp_path):
    mission = tmp_path / "first.yaml"
    mission.write_text(yaml.safe_dump(MISSION))
    # The second companion flies a short mission somewhere else: from the hold point, without a take-off.
    second = tmp_path / "second.yaml"
    second.write_text(yaml.safe_dump(MISSION | {"name": "restart_second", "takeoff_altitude_m": 1.0,
                                                "trajectory": {"type": "hover", "position_enu_m": [0.5, 0.0, 1.2],
                                                               "duration_s": 2.0}}))
    # COM_FAIL_ACT_T at its maximum: the failsafe holds long enough for the new process to start on a loaded CI
    conditions = tmp_path / "conditions.yaml"
    conditions.write_text(yaml.safe_dump({"params": {"COM_FAIL_ACT_T": 25.0}}))
    client_port, plant_port, gcs_port = free_udp_port(), free_udp_port(), free_udp_port()
    plant = _plant(tmp_path, "plant", client_port, plant_port, "--conditions", str(conditions),
                   "--gcs-port", str(gcs_port))
    gcs = MavClient(gcs_port)
    first = next_comp = None
    try:
        first = _companion(tmp_path, "first", mission, client_port)
        _wait_for_track(tmp_path / "first.mcap", first)
        first.send_signal(signal.SIGKILL)
        first.wait()
        gcs.drain()  # heartbeats from before the flight
        deadline = time.monotonic() + 30.0
        state = None
        while time.monotonic() < deadline and state != (True, px4.HOLD_MODE):
            state = gcs.heartbeat_mode()
        assert state is not None and state == (True, px4.HOLD_MODE), "the failsafe holds, armed"
        next_comp = _companion(tmp_path, "second", second, client_port)
        out, _ = next_comp.communicate(timeout=180)
        assert next_comp.returncode == 0, out
        assert "landed and disarmed" in out
    finally:
        gcs.close()
        for proc in (first, next_comp, plant):
            if proc is not None:
                _stop(proc)
    events = _events(tmp_path / "second.mcap")
    assert any("armed and airborne" in e and "taking over without arming" in e for e in events), events
    assert not any(e.startswith("arm:") for e in events), "no arming command to an armed vehicle"
    loop = [m.data for m in read_messages(tmp_path / "plant.mcap", {"/plant/attitude_loop"})]
    truth = [m.data for m in read_messages(tmp_path / "plant.mcap", {"/plant/truth"})]
    modes = []
    for d in loop:
        if d["armed"] and (not modes or modes[-1][1] != d["custom_mode"]):
            modes.append((d["t_s"], d["custom_mode"]))
    assert [m for _, m in modes] == [px4.OFFBOARD_MODE, px4.HOLD_MODE, px4.OFFBOARD_MODE, px4.LAND_MODE], modes
    t_hold, t_takeover = modes[1][0], modes[2][0]
    t = np.array([d["t_s"] for d in truth])
    pos_enu = np.array([[d["pos_ned_m"][1], d["pos_ned_m"][0], -d["pos_ned_m"][2]] for d in truth])
    held = (t > t_hold) & (t < t_takeover)
    assert np.all(pos_enu[held, 2] > 1.2), "the failsafe held the altitude"
    after = (t > t_takeover) & (t < modes[3][0])
    assert np.all(pos_enu[after, 2] > 0.9), "no take-off from the ground: flown from where it was"
    assert np.min(np.linalg.norm(pos_enu[after] - [0.5, 0.0, 1.2], axis=1)) < 0.05, "flew the second mission"
    assert not loop[-1]["armed"] and truth[-1]["on_ground"]


def test_plant_restarted_under_a_running_companion_gets_no_setpoint(tmp_path):
    mission = tmp_path / "mission.yaml"
    mission.write_text(yaml.safe_dump(MISSION))
    client_port, plant_port = free_udp_port(), free_udp_port()
    old = _plant(tmp_path, "old", client_port, plant_port)
    comp = new = None
    try:
        comp = _companion(tmp_path, "companion", mission, client_port)
        _wait_for_track(tmp_path / "companion.mcap", comp)
        old.send_signal(signal.SIGKILL)
        old.wait()
        new = _plant(tmp_path, "new", client_port, plant_port)
        out, _ = comp.communicate(timeout=60)
        time.sleep(1.0)  # anything the companion sent on its way out has arrived
    finally:
        for proc in (comp, new, old):
            if proc is not None:
                _stop(proc)
    assert comp.returncode == 1, out
    assert "autopilot restarted mid-flight" in out
    events = _events(tmp_path / "companion.mcap")
    # the companion heard the new plant (its reset clock is what it reacted to) and answered it nothing
    assert any("autopilot restarted" in e and "time_boot_ms went from" in e for e in events), events
    stats = json.loads((tmp_path / "new_stats.json").read_text())
    offboard = stats["links"]["offboard"]
    assert offboard["rx_by_type"].get("SET_ATTITUDE_TARGET", 0) == 0, "no setpoint from stale state"
    assert offboard["setpoints_accepted"] == 0
    assert stats["t_s"] == 0.0, "its lockstep clock never started"
    loop = [m.data for m in read_messages(tmp_path / "new.mcap", {"/plant/attitude_loop"})]
    assert not any(d["armed"] for d in loop)

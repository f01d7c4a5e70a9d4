"""The companion (`mpcflight run --url tcp:...`) against the plant's ArduCopter personality, end to end: one test
per ArduCopter defect of issue 13 (items 6-11), each judged from the plant's ground truth and logs.

* Late position: no LOCAL_POSITION_NED until the EKF origin is set (12 s here, 42 s on the real SITL): the
  companion waits (it gave up after 10 s).
* A second run after a landing: the vehicle is in LAND, which does not arm: GUIDED first, then arm.
* Take-off after the 2 s arming delay and the spool-up: no commanded thrust in the EKF meanwhile, no reset, no
  overshoot (it launched to 4-7 m).
* Parameters: every write recorded and restored (GUID_OPTIONS stayed 8 for good); no stream asked that
  ArduCopter cannot send (ALTITUDE: "No ap_message for mavlink id (141)").
* A fault in the companion: the safe hover does not climb (thrust from MOT_THST_HOVER, not the model's weight),
  the hold is BRAKE (LOITER without a throttle stick descended at 2.5 m/s into the ground), then a landing.
* The companion killed: the GCS failsafe it armed on its own heartbeat lands the vehicle.

Real time over TCP (as ArduPilot SITL): ``serial``-worthy only in that each flight takes its wall time.
``COMPANION_REPO`` (default: this tree) runs the companion from another checkout, to show these fail there.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from mpcflight.logread import read_messages
from tests.flights.test_companion_safety import _wait_for_track
from tests.plant_harness import REPO, free_tcp_port

pytestmark = pytest.mark.slow

COMPANION_REPO = Path(os.environ.get("COMPANION_REPO", REPO))
ORIGIN_DELAY_S = 12.0  # > the 10 s the old companion waited
BRAKE, GUIDED, LAND = 17, 4, 9
MISSION = {
    "name": "copter_hover",
    "controller": {"type": "lmpc"},
    "trajectory": {"type": "hover", "position_enu_m": [0.0, 0.0, 1.0], "duration_s": 4.0},
    "takeoff_altitude_m": 1.0,
    "start_hold_s": 0.5,
    "end_hold_s": 0.5,
}


@dataclass
class CopterPlant:
    proc: subprocess.Popen
    port: int
    log_path: Path

    def url(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"


@contextlib.contextmanager
def copter_plant(tmp: Path, origin_delay_s: float = 3.0) -> Iterator[CopterPlant]:
    port = free_tcp_port()
    log_path = tmp / "plant.mcap"
    cmd = [sys.executable, "-m", "plant", "--autopilot", "ardupilot", "--tcp-port", str(port), "--gcs-port", "0",
           "--origin-delay", str(origin_delay_s), "--log", str(log_path)]
    out_path = tmp / "plant_output.txt"
    with open(out_path, "w") as out:
        proc = subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=out,
                                stderr=subprocess.STDOUT)
    plant = CopterPlant(proc, port, log_path)
    try:
        deadline = time.monotonic() + 20.0
        while "Waiting for connection" not in out_path.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
        yield plant
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        print(out_path.read_text()[-3000:])


def _mission(tmp: Path, name: str, **changes) -> Path:
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(MISSION | {"name": name} | changes))
    return path


def _companion(tmp: Path, name: str, mission: Path, url: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "mpcflight", "run", str(mission), "--url", url, "--log", str(tmp / f"{name}.mcap"),
           "--no-progress"]
    if COMPANION_REPO == REPO:
        cmd += ["--no-summary"]
    return subprocess.Popen(cmd, cwd=COMPANION_REPO, env=dict(os.environ, PYTHONPATH=str(COMPANION_REPO)),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _events(path: Path) -> list[str]:
    return [m.data["message"] for m in read_messages(path, {"/companion/events"})]


def _truth(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, altitude m, climb rate m/s, on_ground) of the plant's ground truth."""
    truth = [m.data for m in read_messages(path, {"/plant/truth"})]
    return (np.array([d["t_s"] for d in truth]), np.array([-d["pos_ned_m"][2] for d in truth]),
            np.array([-d["vel_ned_mps"][2] for d in truth]), np.array([d["on_ground"] for d in truth]))


def _modes(path: Path) -> list[tuple[float, int, bool]]:
    """(t_s, custom mode, armed) at each change, from the plant's attitude loop."""
    out: list[tuple[float, int, bool]] = []
    for m in read_messages(path, {"/plant/attitude_loop"}):
        d = m.data
        if not out or (out[-1][1], out[-1][2]) != (d["custom_mode"], d["armed"]):
            out.append((d["t_s"], d["custom_mode"], d["armed"]))
    return out


def _touchdown_speeds(vz: np.ndarray, on_ground: np.ndarray) -> np.ndarray:
    touch = np.flatnonzero(on_ground[1:] & ~on_ground[:-1]) + 1
    return np.abs(vz[np.maximum(touch - 1, 0)])


def _read_params(url: str, names: tuple[str, ...]) -> dict[str, float]:
    """A pymavlink client after the companion left (the TCP server takes the next connection)."""
    conn = mavutil.mavlink_connection(url, source_system=250, source_component=190)
    try:
        conn.wait_heartbeat(timeout=10)
        out = {}
        for name in names:
            for _ in range(5):
                conn.mav.param_request_read_send(conn.target_system, conn.target_component, name.encode(), -1)
                msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
                if msg is not None and msg.param_id == name:
                    out[name] = float(msg.param_value)
                    break
        return out
    finally:
        conn.close()


# ------------------------------------------------------------------------------------------ two runs, one plant
@dataclass
class TwoRuns:
    tmp: Path
    plant: CopterPlant
    outputs: list[str]
    returncodes: list[int | None]
    params_after: dict[str, float]
    wall_first_ekf_s: float


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory) -> TwoRuns:
    tmp = tmp_path_factory.mktemp("copter_two_runs")
    outputs, rcs = [], []
    with copter_plant(tmp, origin_delay_s=ORIGIN_DELAY_S) as plant:
        t0 = time.monotonic()
        for name in ("first", "second"):
            comp = _companion(tmp, name, _mission(tmp, name), plant.url())
            try:
                out, _ = comp.communicate(timeout=150)
            except subprocess.TimeoutExpired:
                comp.kill()
                out, _ = comp.communicate()
            outputs.append(out)
            rcs.append(comp.returncode)
        wall_s = time.monotonic() - t0
        params = _read_params(plant.url(), ("GUID_OPTIONS", "FS_GCS_ENABLE", "SYSID_MYGCS"))
    return TwoRuns(tmp, plant, outputs, rcs, params, wall_s)


def test_waits_for_a_position_that_comes_late(two_runs):
    """No LOCAL_POSITION_NED for 12 s after the first connection: the old companion gave up at 10 s."""
    assert two_runs.returncodes[0] == 0, two_runs.outputs[0]
    events = _events(two_runs.tmp / "first.mcap")
    assert any(e.startswith("waiting for the autopilot: no position") for e in events), events
    assert any("ready after" in e for e in events), events


def test_second_run_after_a_landing_switches_to_guided_then_arms(two_runs):
    """After a flight the vehicle is in LAND: "Arm: LAND mode not armable" ended every second run."""
    assert two_runs.returncodes[1] == 0, two_runs.outputs[1]
    modes = _modes(two_runs.plant.log_path)
    armed_modes = [m for _, m, armed in modes if armed]
    assert armed_modes.count(GUIDED) >= 2, modes
    second_arm = [t for (t, m, a), prev in zip(modes[1:], modes[:-1], strict=True) if a and not prev[2]][1]
    before = [m for t, m, _ in modes if t <= second_arm]
    assert LAND in before, f"the first flight left the vehicle in LAND: {modes}"
    assert before[-1] == GUIDED, f"armed in GUIDED, not LAND: {modes}"


def test_takeoff_waits_for_the_motors_without_ekf_blowup_or_overshoot(two_runs):
    """ArduCopter idles its motors 2 s after arming and spools up 0.5 s: the companion fed the commanded thrust
    to its EKF meanwhile (disturbance -9.9 N, EKF reset) and the vehicle launched to 4-7 m."""
    _, alt, _, _ = _truth(two_runs.plant.log_path)
    assert alt.max() <= MISSION["takeoff_altitude_m"] + 0.5, f"highest {alt.max():.2f} m"
    for name in ("first", "second"):
        log = two_runs.tmp / f"{name}.mcap"
        events = _events(log)
        assert not [e for e in events if "EKF reset" in e or "diverged" in e], events
        est = [m.data for m in read_messages(log, {"/companion/estimate"})]
        dz = np.array([e["dist_enu_n"][2] for e in est])
        assert np.abs(dz).max() < 3.0, f"{name}: disturbance estimate up to {np.abs(dz).max():.1f} N"


def test_every_parameter_write_is_recorded_and_restored(two_runs):
    """GUID_OPTIONS=8 was written for good, never restored, not in the log."""
    assert two_runs.params_after.get("GUID_OPTIONS") == 0.0, two_runs.params_after
    assert two_runs.params_after.get("FS_GCS_ENABLE") == 0.0, two_runs.params_after
    assert two_runs.params_after.get("SYSID_MYGCS") == 255.0, two_runs.params_after
    events = _events(two_runs.tmp / "first.mcap")
    assert any(e.startswith("parameter written: GUID_OPTIONS 0 -> 8") for e in events), events
    assert any(e.startswith("parameter restored: GUID_OPTIONS = 0") for e in events), events


def test_asks_only_for_streams_arducopter_can_send(two_runs):
    commands = [m.data for m in read_messages(two_runs.plant.log_path, {"/plant/commands"})]
    asked = {int(c["params"][0]) for c in commands if c["command"] == mav2.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED in asked
    assert mav2.MAVLINK_MSG_ID_ALTITUDE not in asked, sorted(asked)
    plant_events = [m.data["message"] for m in read_messages(two_runs.plant.log_path, {"/plant/events"})]
    assert not [e for e in plant_events if "No ap_message" in e], plant_events


# ------------------------------------------------------------------------------------------ a fault, then Hold
class TcpRelay:
    """companion <-> relay <-> plant over TCP; drops the plant's LOCAL_POSITION_NED frames once ``cut`` is set
    (a dead motion capture: the companion's stale-state fault). Frames are MAVLink 2 (0xFD), signed or not."""

    def __init__(self, plant_port: int) -> None:
        self.plant_port = plant_port
        self.cut = threading.Event()
        self.dropped = 0
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _frames(self, buf: bytearray) -> Iterator[bytes]:
        while True:
            start = buf.find(b"\xfd")
            if start < 0:
                buf.clear()
                return
            del buf[:start]
            if len(buf) < 10:
                return
            size = 12 + buf[1] + (13 if buf[2] & 1 else 0)
            if len(buf) < size:
                return
            frame = bytes(buf[:size])
            del buf[:size]
            yield frame

    def _run(self) -> None:
        self._server.settimeout(0.2)
        while not self._stop.is_set():
            try:
                comp, _ = self._server.accept()
            except OSError:
                continue
            plant = socket.create_connection(("127.0.0.1", self.plant_port))
            down = bytearray()
            with comp, plant:
                while not self._stop.is_set():
                    ready, _, _ = select.select([comp, plant], [], [], 0.05)
                    if comp in ready:
                        data = comp.recv(65536)
                        if not data:
                            break
                        plant.sendall(data)
                    if plant in ready:
                        data = plant.recv(65536)
                        if not data:
                            break
                        down += data
                        for frame in self._frames(down):
                            msg_id = struct.unpack("<I", frame[7:10] + b"\0")[0]
                            if self.cut.is_set() and msg_id == mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                                self.dropped += 1
                                continue
                            comp.sendall(frame)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._server.close()


def test_fault_safe_hover_does_not_climb_and_brake_holds_then_lands(tmp_path):
    mission = _mission(tmp_path, "fault", trajectory={"type": "hover", "position_enu_m": [0.0, 0.0, 1.5],
                                                      "duration_s": 30.0}, takeoff_altitude_m=1.5)
    with copter_plant(tmp_path) as plant:
        relay = TcpRelay(plant.port)
        comp = _companion(tmp_path, "companion", mission, f"tcp:127.0.0.1:{relay.port}")
        try:
            _wait_for_track(tmp_path / "companion.mcap", comp, timeout_s=90.0)
            time.sleep(2.0)
            relay.cut.set()
            out, _ = comp.communicate(timeout=90)
        finally:
            if comp.poll() is None:
                comp.kill()
            relay.close()
    assert relay.dropped > 0
    assert comp.returncode == 1 and "fault" in out and "landed and disarmed" in out, out
    events = _events(tmp_path / "companion.mcap")
    assert any(e.startswith("fault: ") and "safe hover" in e for e in events), events
    t, alt, vz, on_ground = _truth(plant.log_path)
    modes = _modes(plant.log_path)
    t_brake = next(tm for tm, m, a in modes if m == BRAKE and a)
    t_land = next(tm for tm, m, a in modes if m == LAND and a and tm > t_brake)
    t_fault = t_brake - 1.0  # hold_s (1 s) of safe hover before the hand-over
    alt_fault = float(np.interp(t_fault - 0.5, t, alt))
    safe = (t >= t_fault) & (t < t_brake)
    held = (t >= t_brake) & (t < t_land)
    assert abs(alt[safe] - alt_fault).max() < 0.3, f"safe hover: {alt[safe].min():.2f}..{alt[safe].max():.2f} m"
    assert abs(alt[held] - alt_fault).max() < 0.3, f"BRAKE: {alt[held].min():.2f}..{alt[held].max():.2f} m"
    assert t_land - t_brake >= 4.0, "held, then landed"
    speeds = _touchdown_speeds(vz, on_ground)
    assert len(speeds) and speeds.max() < 1.0, f"touchdown at {speeds} m/s"
    assert on_ground[-1] and not modes[-1][2], "landed and disarmed"


# ------------------------------------------------------------------------------------------ companion killed
def test_companion_killed_the_autopilots_gcs_failsafe_lands(tmp_path):
    """In GUIDED with attitude targets ArduCopter only levels after GUID_TIMEOUT and never lands: the companion
    arms the GCS failsafe on its own heartbeat (SYSID_MYGCS / MAV_GCS_SYSID, FS_GCS_ENABLE = Land)."""
    mission = _mission(tmp_path, "killed", trajectory={"type": "hover", "position_enu_m": [0.0, 0.0, 1.5],
                                                       "duration_s": 30.0}, takeoff_altitude_m=1.5)
    with copter_plant(tmp_path) as plant:
        comp = _companion(tmp_path, "companion", mission, plant.url())
        try:
            _wait_for_track(tmp_path / "companion.mcap", comp, timeout_s=90.0)
            time.sleep(1.0)
        finally:
            comp.send_signal(signal.SIGKILL)
            comp.wait()
        t_kill = time.monotonic()
        landed = False
        while time.monotonic() - t_kill < 40.0 and not landed:
            time.sleep(1.0)
            with contextlib.suppress(Exception):  # the log is being written: a chunk may be half there
                modes = _modes(plant.log_path)
                landed = any(m == LAND for _, m, _ in modes) and not modes[-1][2]
    _, _, vz, on_ground = _truth(plant.log_path)
    modes = _modes(plant.log_path)
    assert landed, f"the failsafe did not land it: {modes}"
    speeds = _touchdown_speeds(vz, on_ground)
    assert len(speeds) and speeds.max() < 1.0, f"touchdown at {speeds} m/s"
    assert on_ground[-1]

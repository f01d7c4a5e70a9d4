"""The plant's ArduCopter personality (``python -m plant --autopilot ardupilot``), over a real TCP socket, with
pymavlink as a client written for ArduCopter SITL: identity, streams on request, the EKF origin delay, arming
rules, the arming delay and spool-up, GUID_OPTIONS semantics, LOITER without a pilot, BRAKE, the guided timeout and
the GCS failsafe (docs/ardupilot.md; issue 13, items 6-11)."""

from __future__ import annotations

import contextlib
import math
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from tests.plant_harness import REPO, MavClient, free_tcp_port

GUIDED, LOITER, LAND, BRAKE, STABILIZE = 4, 5, 9, 17, 0
FAILED = mavlink.MAV_RESULT_FAILED


class TcpClient(MavClient):
    """MavClient's reader thread and helpers on ``tcp:127.0.0.1:PORT`` (as one connects to ArduCopter SITL)."""

    def __init__(self, port: int, source_system: int = 255, source_component: int = 190) -> None:
        deadline = time.monotonic() + 30.0
        while True:  # the plant process may still be starting
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                    pass
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        super().__init__(port, source_system, source_component, url=f"tcp:127.0.0.1:{port}")

    def copter_mode(self, mode: int) -> int | None:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(mode))

    def set_param(self, name: str, value: float) -> float | None:
        with self._lock:
            self.conn.mav.param_set_send(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)
        msg = self.recv("PARAM_VALUE", 3.0, lambda m: m.param_id == name)
        return None if msg is None else msg.param_value

    def stream(self, msg_id: int, rate_hz: float) -> int | None:
        return self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), 1e6 / rate_hz)

    def status_texts(self, timeout_s: float, contains: str) -> Any:
        return self.recv("STATUSTEXT", timeout_s, lambda m: contains in m.text)


@contextlib.contextmanager
def ardupilot_plant(tmp_path: Path, origin_delay_s: float = 1.0, *extra: str) -> Iterator[TcpClient]:
    port = free_tcp_port()
    cmd = [sys.executable, "-m", "plant", "--autopilot", "ardupilot", "--tcp-port", str(port), "--origin-delay",
           str(origin_delay_s), "--stats", str(tmp_path / "stats.json"), *extra]
    out_path = tmp_path / "plant_output.txt"
    with open(out_path, "w") as out:
        proc = subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=out,
                                stderr=subprocess.STDOUT)
    client = None
    try:
        client = TcpClient(port)
        yield client
    finally:
        if client is not None:
            client.close()
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        print(out_path.read_text()[-3000:])


def _level_q(roll_rad: float = 0.0) -> list[float]:
    return [math.cos(roll_rad / 2.0), math.sin(roll_rad / 2.0), 0.0, 0.0]


def _streams(c: TcpClient) -> None:
    for msg_id, rate in ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0), (mavlink.MAVLINK_MSG_ID_ATTITUDE, 50.0),
                         (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 5.0)):
        assert c.stream(msg_id, rate) == mavlink.MAV_RESULT_ACCEPTED


def _wait_origin(c: TcpClient, timeout_s: float = 10.0) -> Any:
    lp = c.recv("LOCAL_POSITION_NED", timeout_s)
    assert lp is not None, "no LOCAL_POSITION_NED after the origin delay"
    return lp


def test_identity_streams_origin_and_arming_rules(tmp_path):
    with ardupilot_plant(tmp_path, 4.0) as c:
        hb = c.wait_heartbeat()
        assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        assert hb.custom_mode == STABILIZE and hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        # only HEARTBEAT (and STATUSTEXT) until streams are requested
        kinds = set()
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            msg = c.next_message(0.2)
            if msg is not None:
                kinds.add(msg.get_type())
        assert kinds <= {"HEARTBEAT", "STATUSTEXT"}, kinds
        # ALTITUDE has no ap_message: refused, with ArduPilot's text
        c.drain()
        assert c.stream(mavlink.MAVLINK_MSG_ID_ALTITUDE, 10.0) == mavlink.MAV_RESULT_DENIED
        assert c.status_texts(2.0, "No ap_message for mavlink id (141)") is not None
        _streams(c)
        # before the origin: no position, arming refused, the pre-arm bit clear, position modes refused
        assert c.recv("LOCAL_POSITION_NED", 1.0) is None
        sys_status = c.recv("SYS_STATUS", 2.0)
        assert not sys_status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
        assert not sys_status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_AHRS
        c.drain()
        assert c.arm() == FAILED
        assert c.status_texts(2.0, "PreArm: EKF3 still initialising") is not None
        assert c.copter_mode(GUIDED) == FAILED
        assert c.status_texts(2.0, "requires position") is not None
        lp = _wait_origin(c)
        assert lp.time_boot_ms >= 3900, "position only once the origin is set"
        # parameters as numbers, not bytewise
        assert c.set_param("GUID_OPTIONS", 8.0) == 8.0
        assert c.param("SYSID_MYGCS") == 255.0
        # LAND (and BRAKE) are not armable
        assert c.copter_mode(LAND) == mavlink.MAV_RESULT_ACCEPTED
        c.drain()
        assert c.arm() == FAILED
        assert c.status_texts(2.0, "Arm: LAND mode not armable") is not None
        assert c.copter_mode(BRAKE) == mavlink.MAV_RESULT_ACCEPTED
        assert c.arm() == FAILED
        assert c.copter_mode(99) == FAILED
        assert c.copter_mode(GUIDED) == mavlink.MAV_RESULT_ACCEPTED
        assert c.arm() == mavlink.MAV_RESULT_ACCEPTED
        hb = c.recv("HEARTBEAT", 3.0, lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb is not None and hb.custom_mode == GUIDED


def _climb_to(c: TcpClient, alt_m: float, timeout_s: float = 15.0) -> Any:
    """Climb-rate semantics (GUID_OPTIONS 0): 0.8 climbs, then 0.5 holds."""
    c.setpoint = {"q": _level_q(), "thrust": 0.8}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        lp = c.local_position()
        if lp is not None and -lp.z >= alt_m:
            break
    c.setpoint = {"q": _level_q(), "thrust": 0.5}
    return lp


def _altitude_series(c: TcpClient, duration_s: float) -> list[tuple[float, float, float]]:
    out = []
    c.drain()  # from now on, not what queued up before
    t_end = time.monotonic() + duration_s
    while time.monotonic() < t_end:
        lp = c.recv("LOCAL_POSITION_NED", 1.0)
        if lp is not None:
            out.append((lp.time_boot_ms * 1e-3, -lp.z, -lp.vz))
    return out


@pytest.mark.slow
def test_arming_delay_thrust_semantics_hover_brake_loiter(tmp_path):
    with ardupilot_plant(tmp_path, 1.0) as c:
        c.wait_heartbeat()
        _streams(c)
        _wait_origin(c)
        hover = c.param("MOT_THST_HOVER")
        assert hover is not None and 0.36 <= hover <= 0.42
        assert c.set_param("GUID_OPTIONS", 8.0) == 8.0
        assert c.set_param("DISARM_DELAY", 3.0) == 3.0
        assert c.copter_mode(GUIDED) == mavlink.MAV_RESULT_ACCEPTED
        # full thrust right after arming: on the ground through the 2 s arming delay and the spool-up
        c.setpoint = {"q": _level_q(), "thrust": 1.0}
        assert c.arm() == mavlink.MAV_RESULT_ACCEPTED
        t_arm = c.local_position().time_boot_ms * 1e-3
        c.start_stream(50.0)
        lifted_at = None
        while lifted_at is None:
            lp = c.recv("LOCAL_POSITION_NED", 2.0)
            t = lp.time_boot_ms * 1e-3 - t_arm
            if -lp.z > 0.05:
                lifted_at = t
            assert t < 5.0, "never lifted off"
        assert 2.0 <= lifted_at <= 3.3, f"lifted {lifted_at:.2f} s after arming"
        # thrust as thrust (bit 3): MOT_THST_HOVER is what hovers (the packaged model's 0.605 would not)
        c.setpoint = {"q": _level_q(), "thrust": hover}
        time.sleep(1.0)
        series = _altitude_series(c, 2.0)
        accel = (series[-1][2] - series[0][2]) / (series[-1][0] - series[0][0])
        assert abs(accel) < 0.4, f"vertical acceleration {accel:.2f} m/s^2 at MOT_THST_HOVER"
        # climb-rate semantics (bit 3 clear): 0.5 holds altitude
        assert c.set_param("GUID_OPTIONS", 0.0) == 0.0
        _climb_to(c, 3.0)
        time.sleep(4.0)  # the climb's momentum settles
        series = _altitude_series(c, 3.0)
        alts = [a for _, a, _ in series]
        assert max(alts) - min(alts) < 0.1, f"0.5 held altitude within {max(alts) - min(alts):.3f} m"
        # guided timeout: a rolled target, then none: after GUID_TIMEOUT level, zero climb rate
        c.setpoint = {"q": _level_q(math.radians(8.0)), "thrust": 0.5}
        time.sleep(0.7)
        c.drain()
        roll = c.recv("ATTITUDE", 1.0).roll
        assert math.degrees(roll) > 5.0
        c.stop_stream()
        time.sleep(3.6)
        c.drain()
        att = c.recv("ATTITUDE", 1.0)
        assert abs(math.degrees(att.roll)) < 2.0, "level after GUID_TIMEOUT"
        alt_before = -c.local_position().z
        # BRAKE holds position and altitude without a pilot
        assert c.copter_mode(BRAKE) == mavlink.MAV_RESULT_ACCEPTED
        time.sleep(2.0)
        alts = [a for _, a, _ in _altitude_series(c, 3.0)]
        assert max(alts) - min(alts) < 0.05 and abs(alts[-1] - alt_before) < 0.3, (min(alts), max(alts))
        # LOITER with no RC: throttle at minimum, descends at PILOT_SPEED_UP (PILOT_SPEED_DN 0), lands, disarms
        assert c.copter_mode(LOITER) == mavlink.MAV_RESULT_ACCEPTED
        series = _altitude_series(c, 1.6)
        assert min(v for _, _, v in series) < -2.3, "descends at ~2.5 m/s"
        assert min(v for _, _, v in series) > -2.8
        hb = c.recv("HEARTBEAT", 20.0, lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb is not None, "landed and disarmed (DISARM_DELAY)"


@pytest.mark.slow
def test_gcs_failsafe_lands(tmp_path):
    with ardupilot_plant(tmp_path, 1.0) as c:
        c.wait_heartbeat()
        _streams(c)
        _wait_origin(c)
        assert c.set_param("FS_GCS_ENABLE", 5.0) == 5.0
        beating = threading.Event()
        beating.set()

        def heartbeats() -> None:
            while beating.is_set():
                with c._lock:
                    c.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                time.sleep(0.5)

        threading.Thread(target=heartbeats, daemon=True).start()
        assert c.copter_mode(GUIDED) == mavlink.MAV_RESULT_ACCEPTED
        assert c.arm() == mavlink.MAV_RESULT_ACCEPTED
        c.start_stream(50.0)
        _climb_to(c, 2.0)
        time.sleep(1.0)
        beating.clear()  # the ground station goes quiet; setpoints keep coming
        t_quiet = time.monotonic()
        assert c.status_texts(8.0, "GCS Failsafe") is not None
        hb = c.recv("HEARTBEAT", 3.0, lambda m: m.custom_mode == LAND)
        assert hb is not None and 4.5 < time.monotonic() - t_quiet < 7.5
        time.sleep(4.5)  # the failsafe's land-with-pause
        series = _altitude_series(c, 1.5)
        rate = (series[-1][1] - series[0][1]) / (series[-1][0] - series[0][0])
        assert -0.65 < rate < -0.35, f"lands at LAND_SPEED (0.5 m/s): {rate:.2f} m/s"
        hb = c.recv("HEARTBEAT", 15.0, lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb is not None, "disarmed on touchdown"
        c.stop_stream()

"""The plant's MAVLink surface as PX4 SITL shows it: acks, streams, message requests, params, missions."""

from __future__ import annotations

import json
import math
import struct
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4
from tests.plant_harness import MavClient, level_q, running_plant


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("plant")
    with running_plant(tmp) as p:
        client = MavClient(p.client_port)
        client.wait_heartbeat()
        yield p, client
        client.close()


def test_heartbeat_is_px4(plant):
    _, client = plant
    hb = client.recv("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 1)
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, "starts disarmed"
    assert hb.get_srcSystem() == 1


def test_default_streams_present(plant):
    _, client = plant
    for kind in ("SYS_STATUS", "EXTENDED_SYS_STATE", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
                 "HIGHRES_IMU", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "HOME_POSITION", "SYSTEM_TIME",
                 "BATTERY_STATUS"):
        assert client.recv(kind, 4.0) is not None, kind
    ext = client.recv("EXTENDED_SYS_STATE", 2.0)
    assert ext.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    status = client.recv("SYS_STATUS", 2.0)
    assert status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
    gps = client.recv("GLOBAL_POSITION_INT", 2.0)
    assert abs(gps.lat * 1e-7 - 47.397742) < 1e-4


def test_every_command_long_is_acked_unknown_unsupported(plant):
    _, client = plant
    assert client.command(31999, 1.0) == mavlink.MAV_RESULT_UNSUPPORTED
    assert client.command(mavlink.MAV_CMD_DO_SET_SERVO, 1.0, 1500.0) == mavlink.MAV_RESULT_UNSUPPORTED


def test_retries_are_idempotent(plant):
    _, client = plant
    first = client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ALTITUDE, 200_000)
    again = client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ALTITUDE, 200_000,
                           confirmation=1)
    assert first == again == mavlink.MAV_RESULT_ACCEPTED
    # A disarm while disarmed is accepted (already there), twice, with no state change.
    assert client.arm(False) == mavlink.MAV_RESULT_ACCEPTED
    assert client.arm(False) == mavlink.MAV_RESULT_ACCEPTED
    armed, _ = client.heartbeat_mode()
    assert not armed


def _rate_hz(client: MavClient, kind: str, seconds: float = 2.0) -> float:
    t0 = time.monotonic()
    n = 0
    while time.monotonic() - t0 < seconds:
        if client.recv(kind, 0.2) is not None:
            n += 1
    return n / seconds


def test_set_message_interval_changes_rate(plant):
    _, client = plant
    assert client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_VFR_HUD, 50_000) == 0
    assert 14.0 < _rate_hz(client, "VFR_HUD") < 26.0
    assert client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_VFR_HUD, -1) == 0
    time.sleep(0.2)
    assert _rate_hz(client, "VFR_HUD", 1.0) == 0.0
    client.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                                      mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0, 0, 0, 0, 0, 0)
    msg = client.recv("MESSAGE_INTERVAL", 2.0)
    assert msg is not None and msg.interval_us == round(1e6 / 30.0)


def test_request_message(plant):
    _, client = plant
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    ver = client.recv("AUTOPILOT_VERSION", 2.0)
    assert ver is not None and ver.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert (ver.flight_sw_version >> 24) == 1
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION) == 0
    assert client.recv("HOME_POSITION", 2.0) is not None
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 300) == 0  # PROTOCOL_VERSION
    raw = client.recv("UNKNOWN_300", 2.0)
    assert raw is not None
    frame = bytes(raw.get_msgbuf())
    version = struct.unpack("<H", frame[10:12])[0]  # MAVLink 2 header is 10 bytes
    assert version == 200
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 12345) == mavlink.MAV_RESULT_UNSUPPORTED
    # a retry (the answer was lost on the way: MAVSDK sends it again, confirmation + 1) gets the message again
    for confirmation in (1, 2):
        assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                              confirmation=confirmation) == 0
        assert client.recv("AUTOPILOT_VERSION", 2.0) is not None, confirmation


def test_parameter_protocol(plant):
    _, client = plant
    with client._lock:
        client.conn.mav.param_request_list_send(1, 1)
    seen = {}
    deadline = time.monotonic() + 5.0
    count = None
    while time.monotonic() < deadline and (count is None or len(seen) < count):
        msg = client.recv("PARAM_VALUE", 1.0)
        if msg is not None:
            seen[msg.param_index] = msg.param_id
            count = msg.param_count
    assert count is not None and len(seen) == count, "full parameter list"
    assert "COM_OF_LOSS_T" in seen.values() and "MPC_THR_HOVER" in seen.values()
    with client._lock:
        client.conn.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 1.5, mavlink.MAV_PARAM_TYPE_REAL32)
    echo = client.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OF_LOSS_T")
    assert echo is not None and math.isclose(echo.param_value, 1.5, rel_tol=1e-6)
    with client._lock:  # out of range: refused, the unchanged value echoed
        client.conn.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", -5.0, mavlink.MAV_PARAM_TYPE_REAL32)
    echo = client.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OF_LOSS_T")
    assert math.isclose(echo.param_value, 1.5, rel_tol=1e-6)
    assert math.isclose(client.param("COM_OF_LOSS_T"), 1.5, rel_tol=1e-6)
    with client._lock:
        client.conn.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
    client.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OF_LOSS_T")


def test_mission_list_is_empty(plant):
    _, client = plant
    with client._lock:
        client.conn.mav.mission_request_list_send(1, 1, mavlink.MAV_MISSION_TYPE_MISSION)
    msg = client.recv("MISSION_COUNT", 2.0)
    assert msg is not None and msg.count == 0


def test_timesync_answers(plant):
    _, client = plant
    with client._lock:
        client.conn.mav.timesync_send(0, 123456789)
    msg = client.recv("TIMESYNC", 2.0, lambda m: m.ts1 == 123456789 and m.tc1 != 0)
    assert msg is not None


def test_setpoints_for_other_systems_and_bad_values_are_refused(plant):
    _p, client = plant
    with client._lock:
        client.conn.mav.set_attitude_target_send(0, 7, 1, 0b111, level_q(), 0, 0, 0, 0.5)  # other system
        client.conn.mav.set_attitude_target_send(0, 1, 1, 0b111, [math.nan, 0, 0, 0], 0, 0, 0, 0.5)
        client.conn.mav.set_attitude_target_send(0, 1, 1, 0b111, [0.5, 0.0, 0.0, 0.0], 0, 0, 0, 0.5)
        client.conn.mav.set_attitude_target_send(0, 1, 1, 0b111, level_q(), 0, 0, 0, math.inf)
        client.conn.mav.set_attitude_target_send(0, 1, 1, 0b111, level_q(), 0, 0, 0, 1.7)
    time.sleep(0.3)
    # Offboard still refused: none of those counted as a stream.
    assert client.set_mode(px4.OFFBOARD_MODE) != mavlink.MAV_RESULT_ACCEPTED


def test_stats_count_rejections(tmp_path):
    with running_plant(tmp_path, log=False) as p:
        client = MavClient(p.client_port)
        client.wait_heartbeat()
        with client._lock:
            client.conn.mav.set_attitude_target_send(0, 1, 1, 0b111, [math.nan, 0, 0, 0], 0, 0, 0, 0.5)
            client.conn.mav.set_attitude_target_send(0, 1, 1, 0b111, [0.5, 0.0, 0.0, 0.0], 0, 0, 0, 0.5)
            client.conn.mav.set_attitude_target_send(0, 9, 1, 0b111, level_q(), 0, 0, 0, 0.5)
        time.sleep(0.3)
        client.close()
    stats = json.loads(p.stats_path.read_text())["links"]["offboard"]
    assert stats["setpoints_rejected"] == {"non-finite quaternion": 1, "non-unit quaternion": 1}
    assert stats["rx_foreign_target"] >= 1

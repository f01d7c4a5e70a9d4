"""What the plant does with SET_ATTITUDE_TARGET and COMMAND_LONG beyond the happy path, against the real parts:

* every setpoint and command it receives reaches its run log, the refused ones with the reason;
* the type_mask bits are read as PX4's mavlink receiver reads them for a multicopter (docs/architecture.md,
  "SET_ATTITUDE_TARGET"): per-axis rate ignore, attitude ignore, throttle ignore, THRUST_BODY_SET, NaN in an
  ignored field accepted;
* a retried command is answered again, not executed again, and a different command is never answered from the
  retry cache.
"""

from __future__ import annotations

import contextlib
import json
import math
import struct
import time
from collections.abc import Iterator, Sequence

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4
from mpcflight.logread import read_messages
from plant.autopilot.commander import PreflightStatus
from plant.autopilot.flight_stack import FlightStack
from plant.autopilot.params import ParamTable
from plant.dynamics.airframe import load_airframe
from plant.dynamics.multirotor import VehicleState
from plant.link.mavlink_endpoint import attitude_target_problem
from tests.flightcore.test_log_layout import independent_reader
from tests.plant_harness import MavClient, level_q, running_plant

NAN = math.nan
ROLL, PITCH, YAW, BODY, THROTTLE, ATTITUDE = 1, 2, 4, 32, 64, 128  # type_mask bits
RATES = ROLL | PITCH | YAW
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM


def attitude_target_frame(
    mav: mavlink.MAVLink, stamp_ms: int, mask: int, q: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    rates: Sequence[float] = (0.0, 0.0, 0.0), thrust: float = 0.0, thrust_body: Sequence[float] | None = None,
    target: tuple[int, int] = (1, 1),
) -> bytes:
    """A SET_ATTITUDE_TARGET frame as a client sends it; ``thrust_body``: with the float[3] extension that MAVLink
    C headers of PX4 v1.12+ carry (pymavlink's common dialect no longer declares it, so it is packed by hand)."""
    msg = mav.set_attitude_target_encode(stamp_ms, *target, mask, list(q), *rates, thrust)
    if thrust_body is None:
        return msg.pack(mav)
    values: list[float] = []
    for name in msg.ordered_fieldnames:
        value = getattr(msg, name)
        values.extend(value if isinstance(value, list) else [value])
    payload = msg.unpacker.pack(*values) + struct.pack("<3f", *thrust_body)
    return msg._pack(mav, msg.crc_extra, payload)


def received(frame: bytes) -> mavlink.MAVLink_message:
    """``frame`` as the plant's parser hands it over."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    (msg,) = parser.parse_buffer(frame)
    return msg


def _send(client: MavClient, frame: bytes) -> None:
    with client._lock:
        client.conn.write(frame)
        client.conn.mav.seq = (client.conn.mav.seq + 1) % 256


@contextlib.contextmanager
def _as_source(client: MavClient, component: int) -> Iterator[None]:
    """Send from another component id over the same socket (another program on the companion computer)."""
    with client._lock:
        saved = client.conn.mav.srcComponent
        client.conn.mav.srcComponent = component
    try:
        yield
    finally:
        with client._lock:
            client.conn.mav.srcComponent = saved


# ------------------------------------------------------------------------------------------------ type_mask
_LEVEL, _TB_UP = (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -0.7)

# (mask, q, rates, thrust, thrust_body) -> the refusal's reason, or what the flight stack flies: (kind, rates, thrust)
MASK_CASES = [
    pytest.param(RATES, _LEVEL, (0, 0, 0), 0.6, None, ("attitude", None, 0.6), id="attitude+throttle"),
    pytest.param(0, _LEVEL, (NAN, NAN, NAN), 0.6, None, ("attitude", None, 0.6), id="rates-unread-with-attitude"),
    pytest.param(RATES | THROTTLE, _LEVEL, (0, 0, 0), NAN, None, ("attitude", None, 0.0),
                 id="throttle-ignored-zero-thrust"),
    pytest.param(RATES | BODY, _LEVEL, (0, 0, 0), NAN, _TB_UP, ("attitude", None, 0.7), id="thrust-body"),
    pytest.param(RATES | BODY | THROTTLE, _LEVEL, (0, 0, 0), NAN, _TB_UP, ("attitude", None, 0.7),
                 id="thrust-body-over-throttle-ignore"),
    pytest.param(RATES | BODY, _LEVEL, (0, 0, 0), 0.6, None, ("attitude", None, 0.0), id="thrust-body-absent-zero"),
    pytest.param(RATES | BODY, _LEVEL, (0, 0, 0), 0.6, (0.0, 0.0, 0.3), "thrust_body z outside [-1, 0]",
                 id="thrust-body-down"),
    pytest.param(RATES | BODY, _LEVEL, (0, 0, 0), 0.6, (NAN, 0.0, -0.5), "non-finite thrust_body",
                 id="thrust-body-nan"),
    pytest.param(RATES, (NAN, 0, 0, 0), (0, 0, 0), 0.6, None, "non-finite quaternion", id="nan-quaternion"),
    pytest.param(RATES, (0.5, 0, 0, 0), (0, 0, 0), 0.6, None, "non-unit quaternion", id="non-unit-quaternion"),
    pytest.param(RATES, _LEVEL, (0, 0, 0), 1.7, None, "thrust outside [0, 1]", id="thrust-high"),
    pytest.param(ATTITUDE, (NAN,) * 4, (0.1, -0.2, 0.3), 0.5, None, ("rates", (0.1, -0.2, 0.3), 0.5),
                 id="body-rates-quaternion-unread"),
    pytest.param(ATTITUDE | YAW, _LEVEL, (0.1, -0.2, NAN), 0.5, None, ("rates", (0.1, -0.2, NAN), 0.5),
                 id="yaw-rate-ignored"),
    pytest.param(ATTITUDE, _LEVEL, (0.1, -0.2, NAN), 0.5, None, "non-finite body rate", id="yaw-rate-nan-used"),
    pytest.param(ATTITUDE | ROLL, _LEVEL, (NAN, 0.2, 0.0), 0.5, None, "attitude and a roll or pitch rate ignored",
                 id="roll-rate-ignored"),
    pytest.param(ATTITUDE | PITCH, _LEVEL, (0.1, NAN, 0.0), 0.5, None, "attitude and a roll or pitch rate ignored",
                 id="pitch-rate-ignored"),
    pytest.param(ATTITUDE | RATES, _LEVEL, (0, 0, 0), 0.5, None, "attitude and a roll or pitch rate ignored",
                 id="nothing-to-fly"),
    pytest.param(ATTITUDE | THROTTLE, _LEVEL, (0.1, 0.0, 0.0), NAN, None, ("rates", (0.1, 0.0, 0.0), 0.0),
                 id="rates-throttle-ignored"),
    pytest.param(ATTITUDE | BODY, _LEVEL, (0.1, 0.0, 0.0), 0.5, (0.0, 0.0, -0.9), ("rates", (0.1, 0.0, 0.0), 0.5),
                 id="rates-thrust-body-unread"),
]


def _stack() -> FlightStack:
    airframe = load_airframe("default_quad")
    params = ParamTable()
    params.set("MPC_THR_HOVER", round(airframe.hover_thrust_norm, 4))
    return FlightStack(airframe, params)


@pytest.mark.parametrize(("mask", "q", "rates", "thrust", "thrust_body", "expected"), MASK_CASES)
def test_type_mask_bits_are_read_as_px4_reads_them(mask, q, rates, thrust, thrust_body, expected) -> None:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=px4.COMPANION_COMPID)
    msg = received(attitude_target_frame(mav, 5, mask, q, rates, thrust, thrust_body))
    reason = attitude_target_problem(msg)
    if isinstance(expected, str):
        assert reason == expected
        return
    assert reason == ""
    stack = _stack()
    assert stack.attitude_target(msg, 0, 0)
    sp = stack.pending[-1]
    kind, want_rates, want_thrust = expected
    assert sp.kind == kind
    assert sp.thrust_norm == pytest.approx(want_thrust, abs=1e-6)
    if kind == "rates":
        np.testing.assert_allclose(sp.rates_frd_radps, want_rates, atol=1e-6)  # NaN where ignored
    else:
        np.testing.assert_allclose(sp.q_frd_ned, q, atol=1e-6)


def _offboard_stack(first: mavlink.MAVLink_message) -> tuple[FlightStack, int]:
    """A flight stack armed in Offboard, streaming ``first`` (the stream has to run before the switch)."""
    stack = _stack()
    t_us = 0
    for _ in range(3):
        assert stack.attitude_target(first, t_us, 0)
        t_us += 20_000
    ok = PreflightStatus(sensors_healthy=True, q_frd_ned=np.array([1.0, 0.0, 0.0, 0.0]), battery_ok=True)
    assert stack.command(ARM, (1, 0, 0, 0, 0, 0, 0), t_us, ok)[0] == mavlink.MAV_RESULT_ACCEPTED
    custom = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    offboard = (custom, float(px4.MainMode.OFFBOARD), 0.0, 0.0, 0.0, 0.0, 0.0)
    assert stack.command(mavlink.MAV_CMD_DO_SET_MODE, offboard, t_us, ok)[0] == mavlink.MAV_RESULT_ACCEPTED
    return stack, t_us


def _tick(stack: FlightStack, t_us: int, omega_frd_radps: Sequence[float]) -> None:
    """One 100 Hz tick at hover height, level, turning at ``omega_frd_radps``."""
    state = VehicleState(np.array([0.0, 0.0, -2.0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]),
                         np.array(omega_frd_radps, dtype=float), np.zeros(4))
    stack.update(t_us, state, on_ground=False)
    assert stack.internals.source == "offboard"


def test_an_ignored_yaw_rate_holds_the_vehicles_yaw_rate_the_others_are_flown() -> None:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=px4.COMPANION_COMPID)
    # The yaw rate field says 1.0 but its ignore bit is set: PX4's rate controller holds the measured yaw rate.
    ignored = received(attitude_target_frame(mav, 1, ATTITUDE | YAW, rates=(0.2, -0.1, 1.0), thrust=0.6))
    stack, t_us = _offboard_stack(ignored)
    _tick(stack, t_us, (0.05, -0.04, 0.3))
    np.testing.assert_allclose(stack.internals.rate_sp_frd_radps, [0.2, -0.1, 0.3], atol=1e-9)
    assert stack.internals.thrust_sp_norm == pytest.approx(0.6, abs=1e-6)
    # The same setpoint with the yaw rate flown.
    flown = received(attitude_target_frame(mav, 2, ATTITUDE, rates=(0.2, -0.1, 1.0), thrust=0.6))
    assert stack.attitude_target(flown, t_us + 5_000, 0)
    _tick(stack, t_us + 10_000, (0.05, -0.04, 0.3))
    np.testing.assert_allclose(stack.internals.rate_sp_frd_radps, [0.2, -0.1, 1.0], atol=1e-6)


def test_thrust_body_and_throttle_ignore_reach_the_attitude_loop() -> None:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=px4.COMPANION_COMPID)
    level = received(attitude_target_frame(mav, 1, RATES, thrust=0.6))
    stack, t_us = _offboard_stack(level)
    _tick(stack, t_us, (0.0, 0.0, 0.0))
    assert stack.internals.thrust_sp_norm == pytest.approx(0.6, abs=1e-6)
    body = received(attitude_target_frame(mav, 2, RATES | BODY, thrust=NAN, thrust_body=(0.2, -0.1, -0.45)))
    assert stack.attitude_target(body, t_us + 5_000, 0)
    _tick(stack, t_us + 10_000, (0.0, 0.0, 0.0))
    assert stack.internals.thrust_sp_norm == pytest.approx(0.45, abs=1e-6)  # -thrust_body[2]; x, y unused
    # Throttle ignored: PX4 publishes a fresh setpoint whose thrust it never filled in, zero; it does not hold 0.45.
    no_throttle = received(attitude_target_frame(mav, 3, RATES | THROTTLE, thrust=NAN))
    assert stack.attitude_target(no_throttle, t_us + 15_000, 0)
    _tick(stack, t_us + 20_000, (0.0, 0.0, 0.0))
    assert stack.internals.thrust_sp_norm == 0.0


def test_type_mask_over_udp_thrust_body_climb_then_yaw_ignored_rates(tmp_path) -> None:
    """A real plant flown by a client that uses THRUST_BODY_SET (thrust field NaN) and then body rates with the yaw
    rate ignored (sent as NaN): both are flown, none refused, Offboard holds."""
    up = {"z": 0.0}

    def thrust_body(mav: mavlink.MAVLink) -> bytes:
        return attitude_target_frame(mav, 0, RATES | BODY, level_q(), thrust=NAN, thrust_body=(0.0, 0.0, up["z"]))

    with running_plant(tmp_path, log=False) as plant:
        client = MavClient(plant.client_port)
        try:
            client.wait_heartbeat()
            hover = client.param("MPC_THR_HOVER")
            client.start_stream(send=lambda: _send(client, thrust_body(client.conn.mav)))
            time.sleep(0.8)
            assert client.arm() == mavlink.MAV_RESULT_ACCEPTED
            assert client.set_mode(px4.OFFBOARD_MODE) == mavlink.MAV_RESULT_ACCEPTED
            up["z"] = -min(hover + 0.15, 0.95)
            time.sleep(1.5)
            lp = client.local_position()
            assert lp is not None and -lp.z > 0.3 and lp.vz < -0.2, "climbing on -thrust_body[2]"
            client.stop_stream()
            client.start_stream(send=lambda: _send(client, attitude_target_frame(
                client.conn.mav, 0, ATTITUDE | YAW, rates=(0.0, 0.0, NAN), thrust=hover)))
            time.sleep(1.6)  # past COM_OF_LOSS_T: a refused stream would have ended Offboard
            state = client.heartbeat_mode()
            assert state is not None and state == (True, px4.OFFBOARD_MODE)
        finally:
            client.close()  # the stream with it
    stats = json.loads(plant.stats_path.read_text())["links"]["offboard"]
    assert stats["setpoints_rejected"] == {}
    assert stats["setpoints_accepted"] > 100


# ------------------------------------------------------------------------------------------------ run log
ACCEPTED_SETPOINTS = {  # stamp -> (mask, q, rates, thrust, thrust_body)
    101: (RATES, _LEVEL, (0, 0, 0), 0.0, None),
    102: (RATES, _LEVEL, (NAN, NAN, NAN), 0.0, None),
    103: (RATES | THROTTLE, _LEVEL, (0, 0, 0), NAN, None),
    104: (RATES | BODY, _LEVEL, (0, 0, 0), NAN, (0.0, 0.0, -0.0)),
    105: (ATTITUDE | YAW, (NAN,) * 4, (0.0, 0.0, NAN), 0.0, None),
}
REJECTED_SETPOINTS = {  # stamp -> reason; sent below
    201: "foreign target",
    202: "non-finite quaternion",
    203: "non-unit quaternion",
    204: "thrust outside [0, 1]",
    205: "attitude and a roll or pitch rate ignored",
    206: "source not allowed",
    207: "thrust_body z outside [-1, 0]",
}
OTHER_COMPONENT = 55  # not on the plant's allow-list


def test_every_setpoint_and_command_received_is_in_the_run_log(tmp_path) -> None:
    with running_plant(tmp_path, "--allow-source", f"1:{px4.COMPANION_COMPID}") as plant:
        client = MavClient(plant.client_port)
        try:
            client.wait_heartbeat()
            mav = client.conn.mav
            for stamp, (mask, q, rates, thrust, tb) in ACCEPTED_SETPOINTS.items():
                _send(client, attitude_target_frame(mav, stamp, mask, q, rates, thrust, tb))
            _send(client, attitude_target_frame(mav, 201, RATES, target=(7, 1)))
            _send(client, attitude_target_frame(mav, 202, RATES, q=(NAN, 0, 0, 0)))
            _send(client, attitude_target_frame(mav, 203, RATES, q=(0.5, 0, 0, 0)))
            _send(client, attitude_target_frame(mav, 204, RATES, thrust=1.7))
            _send(client, attitude_target_frame(mav, 205, ATTITUDE | ROLL, rates=(NAN, 0.1, 0.0)))
            with _as_source(client, OTHER_COMPONENT):
                _send(client, attitude_target_frame(mav, 206, RATES))
            _send(client, attitude_target_frame(mav, 207, RATES | BODY, thrust_body=(0.0, 0.0, 0.5)))
            # Commands: answered ones (the vehicle's, the endpoint's own, a retry, a COMMAND_INT) and two that are
            # not answered (for another system; from a source not allowed).
            interval = (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ALTITUDE, 250_000.0)
            assert client.command(31999, 11.0) == mavlink.MAV_RESULT_UNSUPPORTED
            assert client.command(*interval) == mavlink.MAV_RESULT_ACCEPTED
            assert client.command(*interval, confirmation=1) == mavlink.MAV_RESULT_ACCEPTED
            assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                  mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mavlink.MAV_RESULT_ACCEPTED
            assert client.command(ARM, 0.0) == mavlink.MAV_RESULT_ACCEPTED  # a disarm while disarmed
            with client._lock:
                client.conn.mav.command_int_send(1, 1, 0, 31996, 0, 0, 13.0, 0, 0, 0, 0, 0, 0.0)
                client.conn.mav.command_long_send(5, 1, 31998, 0, 12.0, 0, 0, 0, 0, 0, 0)
            ack = client.recv("COMMAND_ACK", 3.0, lambda m: m.command == 31996)
            assert ack is not None and ack.result == mavlink.MAV_RESULT_UNSUPPORTED
            with _as_source(client, OTHER_COMPONENT), client._lock:
                client.conn.mav.command_long_send(1, 1, 31997, 0, 14.0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.5)
        finally:
            client.close()

    log = plant.log_path
    accepted = {m.data["stamp_ms"]: m.data for m in read_messages(log, {"/plant/setpoint"})}
    assert set(accepted) == set(ACCEPTED_SETPOINTS)
    for stamp, (mask, _q, _rates, _thrust, _tb) in ACCEPTED_SETPOINTS.items():
        assert accepted[stamp]["type_mask"] == mask and accepted[stamp]["source"] == [1, px4.COMPANION_COMPID]
    assert accepted[102]["body_rates_frd_radps"] == [None, None, None], "ignored NaN fields logged as sent (null)"
    assert accepted[104]["thrust_body_norm_frd"] == [0.0, 0.0, -0.0]
    rejected = {m.data["stamp_ms"]: m.data for m in read_messages(log, {"/plant/setpoint_rejected"})}
    assert {stamp: r["reason"] for stamp, r in rejected.items()} == REJECTED_SETPOINTS
    assert rejected[201]["target"] == [7, 1] and rejected[206]["source"] == [1, OTHER_COMPONENT]
    assert rejected[207]["thrust_body_norm_frd"] == [0.0, 0.0, 0.5] and rejected[204]["link"] == "offboard"
    assert not [m for m in read_messages(log, {"/plant/mavlink_rx/SET_ATTITUDE_TARGET"})], "each setpoint once"

    answered = [m.data for m in read_messages(log, {"/plant/commands"})]
    by_command = [(c["command"], c["kind"], c["result"], c["confirmation"], c["retry"]) for c in answered]
    assert by_command == [
        (31999, "COMMAND_LONG", mavlink.MAV_RESULT_UNSUPPORTED, 0, False),
        (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, "COMMAND_LONG", mavlink.MAV_RESULT_ACCEPTED, 0, False),
        # its retry runs again (an interval setting, harmless to repeat), so it is logged as executed, not cached
        (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, "COMMAND_LONG", mavlink.MAV_RESULT_ACCEPTED, 1, False),
        (mavlink.MAV_CMD_REQUEST_MESSAGE, "COMMAND_LONG", mavlink.MAV_RESULT_ACCEPTED, 0, False),
        (ARM, "COMMAND_LONG", mavlink.MAV_RESULT_ACCEPTED, 0, False),
        (31996, "COMMAND_INT", mavlink.MAV_RESULT_UNSUPPORTED, 0, False),
    ]
    assert answered[0]["params"][0] == 11.0 and answered[1]["params"][:2] == [mavlink.MAVLINK_MSG_ID_ALTITUDE, 250e3]
    assert all(c["source"] == [1, px4.COMPANION_COMPID] and c["link"] == "offboard" for c in answered)
    # Every COMMAND_LONG received, answered or not, is in the raw traffic with its sender and target.
    raw = [(m.data["command"], m.data["target_system"], m.data["confirmation"])
           for m in read_messages(log, {"/plant/mavlink_rx/COMMAND_LONG"})]
    assert raw == [(31999, 1, 0), (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 1, 0),
                   (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 1, 1), (mavlink.MAV_CMD_REQUEST_MESSAGE, 1, 0), (ARM, 1, 0),
                   (31998, 5, 0), (31997, 1, 0)]
    assert [m.data["command"] for m in read_messages(log, {"/plant/mavlink_rx/COMMAND_INT"})] == [31996]
    # Each message valid against its channel's schema (NaN as null included), read by @mcap/core.
    (report,) = independent_reader(log)
    assert report["complete"] and report["errors"] == [], report


# ------------------------------------------------------------------------------------------------ retries
def _armed(client: MavClient) -> bool:
    state = client.heartbeat_mode()
    assert state is not None
    return state[0]


def _arm(client: MavClient, timeout_s: float = 10.0) -> None:
    """Arm (fresh commands, confirmation 0) once the pre-arm checks pass."""
    deadline = time.monotonic() + timeout_s
    while client.arm() != mavlink.MAV_RESULT_ACCEPTED:
        assert time.monotonic() < deadline, "never armed"
        time.sleep(0.3)


@contextlib.contextmanager
def _armed_client(tmp_path, log: bool = True) -> Iterator[tuple]:
    """A real plant and a pymavlink client that has armed it."""
    with running_plant(tmp_path, log=log) as plant:
        client = MavClient(plant.client_port)
        try:
            client.wait_heartbeat()
            _arm(client)
            yield plant, client
        finally:
            client.close()


def test_a_late_retry_is_answered_again_not_executed_again(tmp_path) -> None:
    """MAVSDK retries an unacknowledged command with the confirmation incremented. Here the arm's retries arrive
    after the arm was acknowledged and the client disarmed: executing one would arm the vehicle again."""
    with _armed_client(tmp_path) as (plant, client):
        assert client.command(ARM, 0.0) == mavlink.MAV_RESULT_ACCEPTED  # disarm (on the ground)
        assert not _armed(client)
        assert client.command(ARM, 1.0, confirmation=1) == mavlink.MAV_RESULT_ACCEPTED  # the arm's answer
        assert client.command(ARM, 1.0, confirmation=2) == mavlink.MAV_RESULT_ACCEPTED
        t_end = time.monotonic() + 1.2
        while time.monotonic() < t_end:
            assert not _armed(client), "a retry armed the vehicle a second time"
    arms = [m.data for m in read_messages(plant.log_path, {"/plant/commands"}) if m.data["command"] == ARM]
    assert [(c["params"][0], c["confirmation"], c["retry"]) for c in arms][-4:] == [
        (1.0, 0, False), (0.0, 0, False), (1.0, 1, True), (1.0, 2, True)]
    events = [m.data["message"] for m in read_messages(plant.log_path, {"/plant/events"})]
    assert sum(e.startswith("Armed") for e in events) == 1, events  # executed once


def test_a_different_command_is_executed_whatever_its_confirmation(tmp_path) -> None:
    """A disarm whose first attempt was lost arrives as its retry (confirmation 1) just after an arm: it is not a
    retry of the arm, and it must disarm."""
    with _armed_client(tmp_path, log=False) as (_plant, client):
        assert _armed(client)
        assert client.command(ARM, 0.0, confirmation=1) == mavlink.MAV_RESULT_ACCEPTED
        t_end = time.monotonic() + 1.2
        while time.monotonic() < t_end:
            assert not _armed(client), "the disarm was answered from the arm's cache and not executed"

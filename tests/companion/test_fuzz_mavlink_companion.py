"""Fuzzing the companion's receive path: garbage, cut, flipped and absurd-valued frames over a real socket into
a real MavlinkLink, and on into the MeasurementDecoder the EKF is fed from. Nothing raises, every callback
runs clean, no NaN or infinity comes out as a measurement, and the link keeps hearing the next good frame.
"""

from __future__ import annotations

import asyncio
import math
import socket
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.link.connection import MavlinkLink
from companion.link.measurements import (
    AttitudeMeasurement,
    ImuMeasurement,
    MeasurementDecoder,
    PositionMeasurement,
    VelocityMeasurement,
)
from tests.fuzz_support import ABSURD_FLOATS, framed_payloads, fuzz_settings, mutated

STATE_IDS = [
    mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav2.MAVLINK_MSG_ID_ATTITUDE, mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    mav2.MAVLINK_MSG_ID_HIGHRES_IMU, mav2.MAVLINK_MSG_ID_HEARTBEAT, mav2.MAVLINK_MSG_ID_SYSTEM_TIME,
    mav2.MAVLINK_MSG_ID_COMMAND_ACK, mav2.MAVLINK_MSG_ID_PARAM_VALUE, mav2.MAVLINK_MSG_ID_STATUSTEXT,
    mav2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mav2.MAVLINK_MSG_ID_SYS_STATUS, mav2.MAVLINK_MSG_ID_TIMESYNC,
    mav2.MAVLINK_MSG_ID_HOME_POSITION, mav2.MAVLINK_MSG_ID_BATTERY_STATUS,
]
SENTINEL_SYS = 250
SENTINEL_NAME = b"fuzzsent"
BURST = 12  # 12 x 30 bytes > 280, the longest (signed) MAVLink 2 frame


def _autopilot_traffic() -> list[bytes]:
    enc = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [
        enc.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4, 1, 0, 3),
        enc.local_position_ned_encode(1000, 0.1, -0.2, -1.0, 0.01, 0.0, -0.02),
        enc.attitude_encode(1000, 0.01, -0.02, 1.5, 0.0, 0.0, 0.1),
        enc.attitude_quaternion_encode(1000, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0, 0, 0, 0]),
        enc.highres_imu_encode(1_000_000, 0.0, 0.0, -9.8, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0),
        enc.system_time_encode(1_700_000_000_000_000, 1000),
        enc.command_ack_encode(400, 0, 0, 0, 1, 191),
        enc.param_value_encode(b"MPC_THR_HOVER", 0.6, mav2.MAV_PARAM_TYPE_REAL32, 900, 3),
    ]
    return [m.pack(enc) for m in msgs]


SEEDS = _autopilot_traffic()
seed_traffic = st.lists(st.sampled_from(SEEDS), min_size=1, max_size=3).map(b"".join)
datagrams = st.one_of(
    st.binary(max_size=300),
    framed_payloads(STATE_IDS),
    framed_payloads(),
    seed_traffic.flatmap(mutated),
)


class _Harness:
    """A MavlinkLink on a loopback socket, fed by a plain UDP socket; the decoder runs on every message."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.link = MavlinkLink("udpin:127.0.0.1:0", heartbeat_timeout_s=1e6)
        self.loop.run_until_complete(self.link.open())
        self.addr = self.link.local_address
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.decoder = MeasurementDecoder()
        self.measurements: list[object] = []
        self.sentinels: list[int] = []
        self.sentinel_count = 0
        self.most_lost = 0
        self.enc = mav2.MAVLink(None, srcSystem=SENTINEL_SYS, srcComponent=1)
        self.link.subscribe("*", lambda m: self.measurements.extend(self.decoder.decode(m)))
        self.link.subscribe("NAMED_VALUE_INT", self._on_named)

    def _on_named(self, msg: object) -> None:
        if msg.get_srcSystem() == SENTINEL_SYS and msg.name == SENTINEL_NAME.decode():  # type: ignore[attr-defined]
            self.sentinels.append(msg.value)  # type: ignore[attr-defined]

    def send(self, data: bytes) -> None:
        self.tx.sendto(data, self.addr)

    async def _wait(self, first: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not any(v >= first for v in self.sentinels) and time.monotonic() < deadline:
            await asyncio.sleep(0.001)
        await asyncio.sleep(0.002)  # the rest of the burst

    def resync(self, bursts: int = 5) -> int | None:
        """Bursts of BURST good frames (more bytes than the longest frame) until one gets through: how many
        good frames were lost first (pymavlink keeps a cut frame across datagrams and drops what it then
        reads as that frame, so garbage can swallow good frames after it), or None if none got through."""
        self.sentinels.clear()
        first = self.sentinel_count
        for _ in range(bursts):
            start = self.sentinel_count
            self.sentinel_count += BURST
            for i in range(BURST):
                self.send(self.enc.named_value_int_encode(0, SENTINEL_NAME, start + i).pack(self.enc))
            self.loop.run_until_complete(self._wait(start, 1.0))
            got = [v - first for v in self.sentinels if v >= first]
            if got:
                return min(got)
        return None

    def close(self) -> None:
        self.tx.close()
        self.loop.run_until_complete(self.link.close())
        self.loop.close()


@pytest.fixture(scope="module")
def harness():
    h = _Harness()
    yield h
    print(f"\ncompanion link: at most {h.most_lost} good frames lost after a fuzzed datagram")
    h.close()


def _finite_measurement(m: object) -> bool:
    if isinstance(m, PositionMeasurement):
        values = [m.pos_enu_m]
    elif isinstance(m, VelocityMeasurement):
        values = [m.vel_enu_mps]
    elif isinstance(m, AttitudeMeasurement):
        values = [m.att_rad, m.q_flu_enu, m.rates_flu_radps]
    elif isinstance(m, ImuMeasurement):
        values = [m.acc_flu_mps2, m.gyro_flu_radps]
    else:
        return False
    return math.isfinite(m.t_s) and all(np.all(np.isfinite(v)) for v in values)


@fuzz_settings(400)
@given(packets=st.lists(datagrams, min_size=1, max_size=4))
def test_link_and_decoder_survive_any_datagram(packets, harness):
    assert harness.resync() is not None  # in step before the example: its outcome depends on it alone
    harness.measurements.clear()
    for data in packets:
        harness.send(data)
    lost = harness.resync()
    assert lost is not None, "the link stopped hearing good frames"
    harness.most_lost = max(harness.most_lost, lost)
    stats = harness.link.stats
    assert stats.callback_errors == 0 and stats.rx_errors == 0, stats
    assert all(_finite_measurement(m) for m in harness.measurements), harness.measurements


# ------------------------------------------------------------------------- absurd values, decoder only
_ENC = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
_U32 = st.integers(0, 2**32 - 1)
_U64 = st.integers(0, 2**64 - 1)
f = ABSURD_FLOATS
state_messages = st.one_of(
    st.builds(_ENC.local_position_ned_encode, _U32, f, f, f, f, f, f),
    st.builds(_ENC.attitude_encode, _U32, f, f, f, f, f, f),
    st.builds(lambda t, q, r: _ENC.attitude_quaternion_encode(t, *q, *r, [0.0] * 4), _U32,
              st.lists(f, min_size=4, max_size=4), st.lists(f, min_size=3, max_size=3)),
    st.builds(lambda t, v: _ENC.highres_imu_encode(t, *v, 0, 0, 0, 0, 0, 0, 0, 0), _U64,
              st.lists(f, min_size=6, max_size=6)),
)


@fuzz_settings(1500)
@given(msgs=st.lists(state_messages, min_size=1, max_size=5))
def test_decoder_never_passes_a_non_finite_measurement(msgs):
    decoder = MeasurementDecoder()
    parser = mav2.MAVLink(None)
    for msg in msgs:
        (wire,) = parser.parse_buffer(msg.pack(_ENC))
        out = decoder.decode(wire)
        assert all(_finite_measurement(m) for m in out), (wire, out)
        if out and isinstance(out[0], AttitudeMeasurement):
            assert abs(np.linalg.norm(out[0].q_flu_enu) - 1.0) < 1e-6
    s = decoder.stats
    assert s.accepted + s.duplicates + s.out_of_order + s.non_finite + s.invalid + s.ignored == len(msgs)

"""The plant's fast paths keep their contracts: sensor noise independent of the draw block, MAVLink framing
byte-identical to pymavlink's (and pymavlink's own when signing), telemetry angles following the attitude."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightcore.frames import euler_zyx_from_wxyz, wxyz_from_euler_zyx
from plant.dynamics.multirotor import VehicleState
from plant.link import telemetry
from plant.link.streams import GCS_RATES_HZ, ONBOARD_RATES_HZ
from plant.sensors import sensors as sensors_mod
from plant.sensors.sensors import SensorsConfig, SensorSuite

G_FRD = np.array([0.0, 0.0, -9.80665])


def _sensor_run(cfg: SensorsConfig, seed: int = 3, blocks: int = 150) -> dict[str, np.ndarray]:
    suite = SensorSuite(cfg, seed=seed)
    for k in range(blocks + 1):
        t = 0.01 * k
        q = wxyz_from_euler_zyx(0.1 * math.sin(t), 0.05, 0.3 * t)
        state = VehicleState(np.array([math.sin(t), 0.0, -2.0]), np.array([math.cos(t), 0.0, 0.1]), q,
                             np.array([0.1, -0.2, 0.3]), np.zeros(4))  # fmt: skip
        suite.update(t, state, G_FRD)
    out = {}
    for name in suite.names:
        for sample in suite.since(name, -1.0, 0.01 * blocks):
            for key, value in sample.values.items():
                out.setdefault(f"{name}.{key}", []).append(np.concatenate([[sample.seq], value]))
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("block", [1, 7, 100])
def test_noise_and_dropout_do_not_depend_on_the_draw_block(monkeypatch, block: int) -> None:
    """A seed gives the same samples (values and which are dropped) whatever the random-number block length."""
    cfg = SensorsConfig.model_validate({"imu": {"dropout_prob": 0.3}, "mocap": {"dropout_prob": 0.2},
                                        "baro": {"enabled": True}})  # fmt: skip
    reference = _sensor_run(cfg)
    monkeypatch.setattr(sensors_mod, "_DRAW_BLOCK", block)
    again = _sensor_run(cfg)
    assert reference.keys() == again.keys()
    for key in reference:
        np.testing.assert_array_equal(reference[key], again[key], err_msg=key)


def _snapshot() -> telemetry.TelemetrySnapshot:
    q = np.array([0.9, 0.1, -0.2, 0.3])
    return telemetry.TelemetrySnapshot(
        time_us=123_456_789, armed=True, custom_mode=(4 << 16) | (3 << 24), q_frd_ned=q / np.linalg.norm(q),
        omega_frd_radps=np.array([0.1, 0.2, -0.3]), att_time_us=123_450_000, pos_ned_m=np.array([1.0, -2.0, -2.5]),
        vel_ned_mps=np.array([0.3, -0.2, 0.1]), thrust_sp_norm=0.61, unix_epoch_us=1_700_000_000_000_000,
    )  # fmt: skip


def _pymavlink_bytes(msg: mavlink.MAVLink_message, mav: mavlink.MAVLink) -> bytes:
    """The same message framed by pymavlink's own MAVLink_message._pack."""
    plain = copy.copy(msg)
    plain.__class__ = type(msg).__mro__[1]  # the pymavlink class the fast one derives from
    return plain.pack(mav)


STREAMED = sorted(set(ONBOARD_RATES_HZ) | set(GCS_RATES_HZ) | {
    mavlink.MAVLINK_MSG_ID_VFR_HUD, mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET,
})  # fmt: skip


@pytest.mark.parametrize(("seq", "src"), [(0, (1, 1)), (77, (1, 1)), (255, (42, 200))])
def test_fast_framing_is_byte_identical_to_pymavlink(seq: int, src: tuple[int, int]) -> None:
    snap = _snapshot()
    mav = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    mav.seq = seq
    messages = [telemetry.heartbeat(mav, snap)] + [telemetry.build(mav, i, snap) for i in STREAMED]
    messages.append(telemetry.build(mav, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                                    telemetry.TelemetrySnapshot(landed_state=0)))  # all-zero payload  # fmt: skip
    receiver = mavlink.MAVLink(None)
    for msg in messages:
        wire = msg.pack(mav)
        assert wire == _pymavlink_bytes(msg, mav), msg.get_type()
        (parsed,) = receiver.parse_buffer(wire)
        assert parsed.get_type() == msg.get_type()
        assert (parsed.get_seq(), parsed.get_srcSystem(), parsed.get_srcComponent()) == (seq, *src)


def test_signed_links_use_pymavlink_framing() -> None:
    key = bytes(range(32))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.link_id = key, True, 1
    mav.signing.timestamp = 1_000
    receiver = mavlink.MAVLink(None)
    receiver.signing.secret_key, receiver.signing.timestamp = key, 0
    for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_SYS_STATUS):
        wire = telemetry.build(mav, msg_id, _snapshot()).pack(mav)
        assert wire[2] & mavlink.MAVLINK_IFLAG_SIGNED
        (parsed,) = receiver.parse_buffer(wire)
        assert parsed.get_msgId() == msg_id and parsed._signed


def test_attitude_angles_follow_the_attitude() -> None:
    """Euler angles are cached per attitude: a new (or in-place changed) quaternion gives new angles."""
    snap, mav = _snapshot(), mavlink.MAVLink(None)
    for q in (wxyz_from_euler_zyx(0.1, -0.2, 2.5), wxyz_from_euler_zyx(-0.3, 0.4, -1.0)):
        snap.q_frd_ned[:] = q  # in place
        att = telemetry.build(mav, mavlink.MAVLINK_MSG_ID_ATTITUDE, snap)
        np.testing.assert_allclose([att.roll, att.pitch, att.yaw], euler_zyx_from_wxyz(q), atol=1e-12)
        gpi = telemetry.build(mav, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, snap)
        assert gpi.hdg == round(math.degrees(euler_zyx_from_wxyz(q)[2]) % 360.0 * 100.0) % 36000
    snap.q_frd_ned = wxyz_from_euler_zyx(0.0, 0.0, 0.7)  # a new array
    att = telemetry.build(mav, mavlink.MAVLINK_MSG_ID_ATTITUDE, snap)
    assert att.yaw == pytest.approx(0.7, abs=1e-6)

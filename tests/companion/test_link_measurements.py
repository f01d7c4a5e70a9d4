"""MAVLink (NED / FRD) -> companion (ENU / FLU) measurements, setpoints back, and the stateful decoder.

Expected values are derived here from the axes themselves (hand-written rotation matrices), not from
flightcore.frames, which the code under test uses.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.link.measurements import (
    AttitudeMeasurement,
    ImuMeasurement,
    MeasurementDecoder,
    NonFiniteFieldError,
    PositionMeasurement,
    VelocityMeasurement,
    attitude_target_from_enu,
    from_attitude,
    from_attitude_quaternion,
    from_highres_imu,
    from_local_position_ned,
)
from tests.link_peer import linked, run, wait_until

DEG = math.pi / 180.0
_ENC = mav2.MAVLink(None, srcSystem=1, srcComponent=1)


def wire(msg, src=(1, 1)):
    """Through real MAVLink 2 bytes (float32 rounding, header ids), as the link would hand it over."""
    enc = mav2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    return mav2.MAVLink(None).parse_char(msg.pack(enc))


def rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def quat_matrix(q):
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# World NED -> ENU swaps north/east and flips down; body FRD -> FLU flips right and down.
NED_TO_ENU = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]])
FRD_TO_FLU = np.diag([1, -1, -1])


def attitude_msg(roll, pitch, yaw, rates=(0.0, 0.0, 0.0), t_ms=1000):
    return wire(mav2.MAVLink_attitude_message(t_ms, roll, pitch, yaw, *rates))


def test_pitch_nose_down_facing_north() -> None:
    # 10 deg nose-down (NED pitch -10 deg) facing north: in ENU / FLU pitch is +10 deg, yaw +90 deg.
    m = from_attitude(attitude_msg(0.0, -10 * DEG, 0.0))
    np.testing.assert_allclose(m.att_rad, [0.0, 10 * DEG, 90 * DEG], atol=1e-6)
    nose_enu = quat_matrix(m.q_flu_enu) @ [1, 0, 0]
    np.testing.assert_allclose(nose_enu, [0.0, math.cos(10 * DEG), -math.sin(10 * DEG)], atol=1e-6)


@pytest.mark.parametrize(
    ("yaw_ned_deg", "yaw_enu_deg"), [(0, 90), (90, 0), (180, -90), (-90, 180), (45, 45), (30, 60)]
)
def test_yaw_ned_to_enu(yaw_ned_deg: float, yaw_enu_deg: float) -> None:
    yaw = from_attitude(attitude_msg(0.0, 0.0, yaw_ned_deg * DEG)).att_rad[2]
    assert math.remainder(yaw - yaw_enu_deg * DEG, 2 * math.pi) == pytest.approx(0.0, abs=1e-6)


def test_roll_right_wing_down_keeps_sign_and_rates_flip() -> None:
    m = from_attitude(attitude_msg(20 * DEG, 0.0, 0.0, rates=(0.1, 0.2, 0.3)))
    assert m.att_rad[0] == pytest.approx(20 * DEG, abs=1e-6)
    left_wing_enu = quat_matrix(m.q_flu_enu) @ [0, 1, 0]
    assert left_wing_enu[2] > 0.3  # right wing down = left wing up
    np.testing.assert_allclose(m.rates_flu_radps, [0.1, -0.2, -0.3], atol=1e-6)


@settings(max_examples=150, deadline=None)
@given(
    st.floats(-math.pi + 1e-3, math.pi - 1e-3),
    st.floats(-1.4, 1.4),
    st.floats(-math.pi + 1e-3, math.pi - 1e-3),
)
def test_attitude_conversion_matches_axes(roll: float, pitch: float, yaw: float) -> None:
    r_ned_frd = rz(yaw) @ ry(pitch) @ rx(roll)
    r_enu_flu_expected = NED_TO_ENU @ r_ned_frd @ FRD_TO_FLU
    msg = attitude_msg(roll, pitch, yaw)
    m = from_attitude(msg)
    np.testing.assert_allclose(quat_matrix(m.q_flu_enu), r_enu_flu_expected, atol=2e-6)
    # closed form: roll stays, pitch flips, yaw_enu = 90 deg - yaw_ned (angles as float32 on the wire)
    assert m.att_rad[0] == pytest.approx(msg.roll, abs=2e-6)
    assert m.att_rad[1] == pytest.approx(-msg.pitch, abs=2e-6)
    assert math.remainder(m.att_rad[2] - (math.pi / 2 - msg.yaw), 2 * math.pi) == pytest.approx(0, abs=2e-6)
    # ATTITUDE_QUATERNION of the same attitude gives the same measurement
    x, y, z, w = _quat_from_matrix(r_ned_frd)
    mq = from_attitude_quaternion(wire(mav2.MAVLink_attitude_quaternion_message(1000, w, x, y, z, 0, 0, 0)))
    np.testing.assert_allclose(quat_matrix(mq.q_flu_enu), r_enu_flu_expected, atol=2e-6)


def _quat_from_matrix(r):
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(r).as_quat()


@settings(max_examples=100, deadline=None)
@given(st.floats(-0.8, 0.8), st.floats(-0.8, 0.8), st.floats(-3.1, 3.1), st.floats(0.0, 1.0))
def test_setpoint_round_trip(roll: float, pitch: float, yaw: float, thrust: float) -> None:
    q_frd_ned, thrust_out = attitude_target_from_enu([roll, pitch, yaw], thrust)
    r_enu_flu = rz(yaw) @ ry(pitch) @ rx(roll)
    np.testing.assert_allclose(quat_matrix(q_frd_ned), NED_TO_ENU @ r_enu_flu @ FRD_TO_FLU, atol=1e-9)
    assert thrust_out == thrust
    back = from_attitude_quaternion(wire(mav2.MAVLink_attitude_quaternion_message(5, *q_frd_ned, 0, 0, 0)))
    np.testing.assert_allclose(back.att_rad[:2], [roll, pitch], atol=1e-5)
    assert math.remainder(back.att_rad[2] - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-5)


def test_setpoint_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="att_cmd_rad"):
        attitude_target_from_enu([0.0, float("nan"), 0.0], 0.5)
    with pytest.raises(ValueError, match="att_cmd_rad"):
        attitude_target_from_enu([0.0, 0.0], 0.5)
    for thrust in (float("nan"), float("inf"), -0.01, 1.01):
        with pytest.raises(ValueError, match="thrust_norm"):
            attitude_target_from_enu([0.0, 0.0, 0.0], thrust)


def test_local_position_and_velocity_to_enu() -> None:
    # 1 m north, 2 m east, 3 m up; moving 0.5 m/s east and 0.2 m/s down
    pos, vel = from_local_position_ned(
        wire(mav2.MAVLink_local_position_ned_message(2500, 1.0, 2.0, -3.0, 0.0, 0.5, 0.2))
    )
    assert isinstance(pos, PositionMeasurement) and isinstance(vel, VelocityMeasurement)
    assert pos.t_s == vel.t_s == pytest.approx(2.5)
    np.testing.assert_allclose(pos.pos_enu_m, [2.0, 1.0, 3.0])
    np.testing.assert_allclose(vel.vel_enu_mps, [0.5, 0.0, -0.2], atol=1e-7)


def _imu(t_us, acc, gyro):
    return wire(mav2.MAVLink_highres_imu_message(t_us, *acc, *gyro, 0, 0, 0, 0, 0, 0, 0, 0x3F))


def test_highres_imu_to_flu() -> None:
    # at rest, level: the accelerometer's specific force points up (FRD z = -g)
    m = from_highres_imu(_imu(1_234_567, (0.0, 0.0, -9.81), (0.1, 0.2, 0.3)))
    assert isinstance(m, ImuMeasurement)
    assert m.t_s == pytest.approx(1.234567)
    np.testing.assert_allclose(m.acc_flu_mps2, [0.0, 0.0, 9.81], atol=1e-6)
    np.testing.assert_allclose(m.gyro_flu_radps, [0.1, -0.2, -0.3], atol=1e-7)


def test_non_finite_field_named() -> None:
    with pytest.raises(NonFiniteFieldError, match=r"LOCAL_POSITION_NED\.y"):
        from_local_position_ned(wire(mav2.MAVLink_local_position_ned_message(1, 0, float("nan"), 0, 0, 0, 0)))
    with pytest.raises(NonFiniteFieldError, match=r"HIGHRES_IMU\.zgyro"):
        from_highres_imu(_imu(1, (0, 0, 0), (0, 0, float("inf"))))


def test_decoder_drops_duplicates_reordered_and_bad() -> None:
    dec = MeasurementDecoder()
    lpn = mav2.MAVLink_local_position_ned_message
    assert len(dec.decode(wire(lpn(1000, 1, 2, 3, 0, 0, 0)))) == 2
    assert dec.decode(wire(lpn(1000, 1, 2, 3, 0, 0, 0))) == []  # duplicate
    assert len(dec.decode(wire(lpn(1100, 1, 2, 3, 0, 0, 0)))) == 2
    assert dec.decode(wire(lpn(1050, 1, 2, 3, 0, 0, 0))) == []  # late
    assert dec.decode(wire(lpn(1200, float("nan"), 2, 3, 0, 0, 0))) == []
    assert len(dec.decode(wire(lpn(1200, 1, 2, 3, 0, 0, 0)))) == 2  # the bad one did not advance the stamp
    bad_q = wire(mav2.MAVLink_attitude_quaternion_message(1000, 0.5, 0, 0, 0, 0, 0, 0))
    assert dec.decode(bad_q) == []
    assert dec.decode(wire(mav2.MAVLink_system_time_message(0, 5))) == []
    # other streams and other sources are independent
    assert len(dec.decode(attitude_msg(0, 0, 0, t_ms=1000))) == 1
    assert len(dec.decode(wire(lpn(1000, 1, 2, 3, 0, 0, 0), src=(2, 1)))) == 2
    s = dec.stats
    assert (s.accepted, s.duplicates, s.out_of_order, s.non_finite, s.invalid, s.ignored) == (
        5,
        1,
        1,
        1,
        1,
        1,
    )


def test_decoder_time_reset() -> None:
    resets = []
    dec = MeasurementDecoder(on_time_reset=lambda old, new: resets.append((old, new)))
    lpn = mav2.MAVLink_local_position_ned_message
    dec.decode(wire(lpn(50_000, 0, 0, 0, 0, 0, 0)))
    dec.decode(attitude_msg(0, 0, 0, t_ms=49_990))
    out = dec.decode(wire(lpn(200, 0, 0, 0, 0, 0, 0)))  # the autopilot rebooted
    assert len(out) == 2 and out[0].t_s == pytest.approx(0.2)
    assert resets == [(50.0, 0.2)] and dec.stats.time_resets == 1
    assert len(dec.decode(attitude_msg(0, 0, 0, t_ms=210))) == 1  # every stream starts afresh
    with pytest.raises(ValueError, match="time_reset_s"):
        MeasurementDecoder(time_reset_s=0.0)


def test_setpoint_and_state_round_trip_over_udp() -> None:
    """ENU command -> SET_ATTITUDE_TARGET at the autopilot (checked in NED axes) -> the autopilot reports that
    attitude back -> ENU measurement equal to the command."""
    att_cmd_rad = np.array([5 * DEG, 10 * DEG, 90 * DEG])  # 10 deg nose down, facing north, rolled right

    async def main() -> None:
        async with linked() as (link, peer):
            dec = MeasurementDecoder()
            got = []
            link.subscribe("*", lambda msg: got.extend(dec.decode(msg)))
            q_frd_ned, thrust = attitude_target_from_enu(att_cmd_rad, 0.55)
            link.send_attitude_target(4321, q_frd_ned, thrust)
            await wait_until(lambda: peer.attitude_targets, what="setpoint")
            sp = peer.attitude_targets[0]
            r_ned_frd = quat_matrix(np.array(sp.q, dtype=float))
            nose_ned = r_ned_frd @ [1, 0, 0]
            assert nose_ned[0] == pytest.approx(math.cos(10 * DEG), abs=1e-5)  # north
            assert nose_ned[2] == pytest.approx(math.sin(10 * DEG), abs=1e-5)  # down
            assert (r_ned_frd @ [0, 1, 0])[2] > 0.05  # right wing down
            assert sp.thrust == pytest.approx(0.55, abs=1e-7)
            peer.send(lambda m: m.attitude_quaternion_send(4321, *sp.q, 0.0, 0.0, 0.0))
            peer.send(lambda m: m.local_position_ned_send(4321, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))
            await wait_until(lambda: len(got) >= 3, what="measurements")
            att = next(g for g in got if isinstance(g, AttitudeMeasurement))
            np.testing.assert_allclose(att.att_rad, att_cmd_rad, atol=1e-5)
            pos = next(g for g in got if isinstance(g, PositionMeasurement))
            np.testing.assert_allclose(pos.pos_enu_m, [2.0, 1.0, 3.0])
            assert att.t_s == pos.t_s == pytest.approx(4.321)

    run(main())

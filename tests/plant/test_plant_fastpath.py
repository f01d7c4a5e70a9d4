"""The plant's fast paths keep their contracts: sensor noise independent of the draw block, MAVLink framing
byte-identical to pymavlink's (and pymavlink's own when signing), telemetry angles following the attitude."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightcore.frames import euler_zyx_from_wxyz, wxyz_from_euler_zyx
from plant.autopilot.commander import VehicleSnapshot
from plant.autopilot.land_detector import LandDetector
from plant.autopilot.params import ParamTable
from plant.dynamics.multirotor import VehicleState
from plant.link import telemetry
from plant.link.streams import GCS_RATES_HZ, ONBOARD_RATES_HZ, StreamTable
from plant.sensors import sensors as sensors_mod
from plant.sensors.sensors import SensorsConfig, SensorSuite

G_FRD = np.array([0.0, 0.0, -9.80665])


def _sensor_run(cfg: SensorsConfig, seed: int = 3, blocks: int = 150) -> dict[str, np.ndarray]:
    suite = SensorSuite(cfg, seed=seed)
    for k in range(blocks + 1):
        t = 0.01 * k
        q = wxyz_from_euler_zyx(0.1 * math.sin(t), 0.05, 0.3 * t)
        state = VehicleState(np.array([math.sin(t), 0.0, -2.0]), np.array([math.cos(t), 0.0, 0.1]), q,
                             np.array([0.1, -0.2, 0.3]), np.zeros(4))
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
                                        "baro": {"enabled": True}})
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
    )


def _pymavlink_bytes(msg: mavlink.MAVLink_message, mav: mavlink.MAVLink) -> bytes:
    """The same message framed by pymavlink's own MAVLink_message._pack."""
    plain = copy.copy(msg)
    plain.__class__ = type(msg).__mro__[1]  # the pymavlink class the fast one derives from
    return plain.pack(mav)


STREAMED = sorted(set(ONBOARD_RATES_HZ) | set(GCS_RATES_HZ) | {
    mavlink.MAVLINK_MSG_ID_VFR_HUD, mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET,
})


@pytest.mark.parametrize(("seq", "src"), [(0, (1, 1)), (77, (1, 1)), (255, (42, 200))])
def test_fast_framing_is_byte_identical_to_pymavlink(seq: int, src: tuple[int, int]) -> None:
    snap = _snapshot()
    mav = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    mav.seq = seq
    messages = [telemetry.heartbeat(mav, snap)] + [telemetry.build(mav, i, snap) for i in STREAMED]
    messages.append(telemetry.build(mav, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                                    telemetry.TelemetrySnapshot(landed_state=0)))  # all-zero payload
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


def _reference_due(rates_hz: dict[int, float], next_due_us: dict[int, int], now_us: int) -> list[int]:
    """StreamTable.due written out without its shortcut: every stream looked at every time."""
    out = []
    for msg_id, rate in rates_hz.items():
        nxt = next_due_us.get(msg_id, now_us)
        if now_us >= nxt:
            out.append(msg_id)
            period = round(1e6 / rate)
            nxt = nxt + period if nxt + period > now_us else now_us + period
            next_due_us[msg_id] = nxt
    return out


def test_stream_schedule_shortcut_matches_a_full_scan() -> None:
    """The 'nothing due before the earliest stream' shortcut gives the same schedule as looking at every stream,
    through rate changes, a stopped stream, a cleared schedule and a stream added straight into the table."""
    table = StreamTable(dict(ONBOARD_RATES_HZ))
    ref_rates, ref_next = dict(ONBOARD_RATES_HZ), {}
    rng = np.random.default_rng(5)
    now = 0
    for step in range(3000):
        now += int(rng.integers(500, 12_000))
        if step == 500:
            table.set_rate(mavlink.MAVLINK_MSG_ID_ATTITUDE, 7.0, now)
            ref_rates[mavlink.MAVLINK_MSG_ID_ATTITUDE], ref_next[mavlink.MAVLINK_MSG_ID_ATTITUDE] = 7.0, now
        if step == 900:
            table.set_rate(mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 0.0, now)
            del ref_rates[mavlink.MAVLINK_MSG_ID_HIGHRES_IMU], ref_next[mavlink.MAVLINK_MSG_ID_HIGHRES_IMU]
        if step == 1400:  # what the lockstep sim does when the clock starts
            table.next_due_us.clear()
            ref_next.clear()
        if step == 2000:  # the public dict edited directly
            table.rates_hz[mavlink.MAVLINK_MSG_ID_VFR_HUD] = 40.0
            ref_rates[mavlink.MAVLINK_MSG_ID_VFR_HUD] = 40.0
        assert table.due(now) == _reference_due(ref_rates, ref_next, now), step
        assert table.next_due_us == ref_next


def test_vehicle_snapshot_fast_constructor_checks_like_the_constructor() -> None:
    pos, vel = np.array([1.0, -2.0, -3.0]), np.array([0.1, 0.2, -0.3])
    fast = VehicleSnapshot.of_state(pos, vel, mavlink.MAV_LANDED_STATE_IN_AIR, 0.4)
    slow = VehicleSnapshot(pos_ned_m=pos, vel_ned_mps=vel, landed_state=mavlink.MAV_LANDED_STATE_IN_AIR, yaw_rad=0.4)
    for name in ("pos_ned_m", "vel_ned_mps", "landed_state", "yaw_rad", "battery_remaining_frac"):
        assert np.array_equal(getattr(fast, name), getattr(slow, name)), name
    for bad in (dict(pos=np.array([0.0, math.nan, 0.0])), dict(vel=np.array([math.inf, 0.0, 0.0])),
                dict(yaw=math.nan), dict(state=99), dict(pos=np.zeros(2)), dict(vel=[0, 0, 0, 0])):
        args = (bad.get("pos", pos), bad.get("vel", vel), bad.get("state", 1), bad.get("yaw", 0.0))
        with pytest.raises(ValueError, match="VehicleSnapshot"):
            VehicleSnapshot.of_state(*args)
    lists = VehicleSnapshot.of_state([1.0, 2.0, 3.0], (0, 0, 0), 1, 0.0)  # not arrays: the constructor's path
    assert lists.pos_ned_m.tolist() == [1.0, 2.0, 3.0]


def test_land_detector_reads_a_parameter_change_at_once() -> None:
    """Parameters are cached per change: a PARAM_SET between two ticks is used by the second one."""
    params = ParamTable()
    ld = LandDetector(params)
    ld.update(0.0, np.zeros(3), 0.0, armed=False)
    vel, thrust, t = np.array([0.0, 0.0, 0.2]), 0.3, 0.0  # slow descent (below LNDMC_Z_VEL_MAX 0.25 m/s)
    for _ in range(50):
        t += 0.01
        ld.update(t, vel, thrust, armed=True)
    assert not ld.ground_contact.state  # 0.3 is above the low-thrust bar 0.12 + 0.3 * (0.5 - 0.12)
    params.set("LNDMC_LOW_T_THR", 0.9)  # the bar moves to 0.462: contact starts at the next tick
    t += 0.01
    ld.update(t, vel, thrust, armed=True)
    assert ld.ground_contact._since_s == pytest.approx(t)
    params.set("LNDMC_Z_VEL_MAX", 0.1)  # 0.2 m/s down is now movement: contact drops at once
    t += 0.01
    ld.update(t, vel, thrust, armed=True)
    assert not ld.ground_contact.state and ld.ground_contact._since_s is None


def test_sensor_samples_build_their_arrays_once_and_replace_like_a_named_tuple() -> None:
    suite = SensorSuite(SensorsConfig(), seed=2)
    state = VehicleState(np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.zeros(4))
    for k in range(5):
        suite.update(0.01 * k, state, G_FRD)
    sample = suite.latest("imu", 0.04)
    assert sample.values is sample.values and set(sample.values) == {"gyro_frd_radps", "accel_frd_mps2"}
    assert all(type(v) is np.ndarray and v.shape == (3,) for v in sample.values.values())
    moved = sample._replace(values={**sample.values, "gyro_frd_radps": np.ones(3)})
    t_sample, t_available, values, seq = moved
    assert (t_sample, t_available, seq) == (sample.t_sample_s, sample.t_available_s, sample.seq)
    assert values["gyro_frd_radps"].tolist() == [1.0, 1.0, 1.0] and values["accel_frd_mps2"] is not None
    with pytest.raises(ValueError, match="no field"):
        sample._replace(value={})


@pytest.mark.parametrize(("seq", "src"), [(0, (1, 1)), (77, (1, 1)), (255, (42, 200))])
def test_frames_without_message_objects_are_pymavlink_bytes(seq: int, src: tuple[int, int]) -> None:
    """The per-block path (telemetry.frame: struct packing, no message object) sends what pymavlink would."""
    snap = _snapshot()
    as_lists = copy.copy(snap)  # the sim's snapshot holds its sensors' float lists, not arrays
    for name in ("q_frd_ned", "omega_frd_radps", "pos_ned_m", "vel_ned_mps", "acc_frd_mps2", "gyro_frd_radps"):
        setattr(as_lists, name, getattr(snap, name).tolist())
    zeros = telemetry.TelemetrySnapshot(landed_state=0)
    mav = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    mav.seq = seq
    receiver = mavlink.MAVLink(None)
    for msg_id, s in [(i, snap) for i in STREAMED] + [(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, zeros)]:
        wire = telemetry.frame(mav, msg_id, s)
        assert wire == _pymavlink_bytes(telemetry.build(mav, msg_id, s), mav), msg_id
        if s is snap:
            assert telemetry.frame(mav, msg_id, as_lists) == wire, msg_id
        (parsed,) = receiver.parse_buffer(wire)
        assert (parsed.get_msgId(), parsed.get_seq()) == (msg_id, seq)
    assert telemetry.frame(mav, mavlink.MAVLINK_MSG_ID_HEARTBEAT, snap) is None  # not a stream: None, as build


def test_signed_links_frame_through_pymavlink() -> None:
    key = bytes(range(32))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.link_id = key, True, 1
    mav.signing.timestamp = 1_000
    assert not telemetry.fast_framing(mav)
    receiver = mavlink.MAVLink(None)
    receiver.signing.secret_key, receiver.signing.timestamp = key, 0
    wire = telemetry.frame(mav, mavlink.MAVLINK_MSG_ID_ATTITUDE, _snapshot())
    assert wire[2] & mavlink.MAVLINK_IFLAG_SIGNED
    (parsed,) = receiver.parse_buffer(wire)
    assert parsed.get_msgId() == mavlink.MAVLINK_MSG_ID_ATTITUDE and parsed._signed


def test_streams_go_out_on_the_socket_in_order_with_sequence_numbers() -> None:
    """The direct socket path of UdpLink: real datagrams to a real receiver, one frame each, seq moving on;
    nothing after close."""
    import asyncio
    import socket

    from plant.link.udp_link import UdpLink

    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(2.0)
    snap = _snapshot()

    class _Endpoint:
        sysid, compid = 1, 1

    async def run() -> tuple[list[bytes], int]:
        link = UdpLink("t", _Endpoint(), ("127.0.0.1", 0), receiver.getsockname(), ONBOARD_RATES_HZ)  # type: ignore[arg-type]
        await link.open()
        ids = [mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
               mavlink.MAVLINK_MSG_ID_SYS_STATUS]
        link.publish(ids * 3, snap, frozenset({mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED}), 0)
        got = [receiver.recv(512) for _ in range(6)]
        link.close()
        link.publish(ids, snap, frozenset(), 0)  # closed: nothing goes out, nothing raises
        return got, link.stats.tx_messages

    got, sent = asyncio.run(run())
    parser = mavlink.MAVLink(None)
    msgs = [parser.parse_buffer(d) for d in got]
    assert all(len(m) == 1 for m in msgs)
    assert [m[0].get_msgId() for m in msgs] == [mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_SYS_STATUS] * 3
    assert [m[0].get_seq() for m in msgs] == list(range(6)) and sent == 6
    receiver.settimeout(0.2)
    with pytest.raises(TimeoutError):
        receiver.recv(512)
    receiver.close()


def test_lazy_samples_do_not_depend_on_when_they_are_read() -> None:
    """A sample is computed when first read, with the truth, noise and bias of its own time: reading each one at
    once or all of them at the end (after a bias change) gives the same numbers."""
    cfg = SensorsConfig.model_validate({"imu": {"dropout_prob": 0.2}, "baro": {"enabled": True}})
    eager, lazy = SensorSuite(cfg, seed=4), SensorSuite(cfg, seed=4)
    seen: dict[tuple[str, int], list[list[float]]] = {}
    for k in range(60):
        t = 0.01 * k
        q = wxyz_from_euler_zyx(0.2 * math.sin(3 * t), -0.1, t)
        state = VehicleState(np.array([t, -t, -1.0 - t]), np.array([1.0, -1.0, -1.0]), q,
                             np.array([0.3, 0.1, -0.2]), np.zeros(4))
        for suite in (eager, lazy):
            suite.update(t, state, G_FRD)
            if k == 30:
                suite.set_bias("mocap", [0.5, 0.0, 0.0])
                suite.set_bias("imu", [0.0, 0.1, 0.0], "gyro")
        for name in eager.names:
            for sample in eager.since(name, t - 0.0100001, t + 1.0):  # every sample as soon as it is taken
                seen.setdefault((name, sample.seq), [v.tolist() for v in sample.values.values()])
    later = {(name, s.seq): [v.tolist() for v in s.values.values()] for name in lazy.names
             for s in lazy.since(name, -1.0, 2.0)}
    assert later.keys() <= seen.keys() and len(later) > 150
    assert all(later[key] == seen[key] for key in later)
    before, after = later[("mocap", 20)][0], later[("mocap", 40)][0]
    assert abs(before[0] - 0.2) < 0.02 and abs(after[0] - 0.4 - 0.5) < 0.02  # the bias of each sample's time


def test_latest_values_are_the_latest_samples_values_also_through_the_fault_filter() -> None:
    from plant.faults.sensors import FaultySensors

    cfg = SensorsConfig()
    plain, filtered = SensorSuite(cfg, seed=6), FaultySensors(SensorSuite(cfg, seed=6), cfg, 6)
    state = VehicleState(np.array([1.0, 2.0, -3.0]), np.array([0.5, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]),
                         np.zeros(3), np.zeros(4))
    for k in range(40):
        t = 0.01 * k
        plain.update(t, state, G_FRD)
        filtered.update(t, state, G_FRD)
        if k == 20:
            filtered.start_dropout("mocap", t)
        for name in plain.names:
            fast = plain.latest_values(name, t)
            sample = plain.latest(name, t)  # made after its values: the same numbers
            assert (fast is None) == (sample is None)
            if fast is not None:
                assert fast == (sample.t_sample_s, sample.raw)
                assert [v.tolist() for v in sample.values.values()] == list(fast[1])
            got, want = filtered.latest_values(name, t), filtered.latest(name, t)
            assert got == (None if want is None else (want.t_sample_s, want.raw))
    assert filtered.latest_values("mocap", 0.39)[0] < 0.2  # held from before the dropout
    assert plain.latest_values("baro", 1.0) is None
    with pytest.raises(ValueError, match="unknown sensor"):
        plain.latest_values("gps", 1.0)


_READ_FIELDS = {  # the snapshot fields behind each telemetry.READS_* bit, and another value for each
    telemetry.READS_ATTITUDE: {"q_frd_ned": [0.6, 0.0, 0.8, 0.0], "omega_frd_radps": [0.5, -0.4, 0.3],
                               "att_time_us": 99_000},
    telemetry.READS_POSITION: {"pos_ned_m": [7.0, 8.0, -9.0], "pos_time_us": 98_000},
    telemetry.READS_VELOCITY: {"vel_ned_mps": [-1.0, 2.0, 0.5]},
    telemetry.READS_IMU: {"gyro_frd_radps": [0.3, 0.2, 0.1], "acc_frd_mps2": [1.0, -1.0, -9.0], "imu_time_us": 97_000},
}


@pytest.mark.parametrize("msg_id", STREAMED)
def test_sensor_reads_name_every_sensor_field_a_message_reads(msg_id: int) -> None:
    """The sim refreshes only the sensor fields the due messages read (telemetry.SENSOR_READS): changing any
    other sensor field of the snapshot leaves the message's bytes alone."""
    reads = telemetry.SENSOR_READS.get(msg_id, telemetry.READS_ALL)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    reference = telemetry.frame(mav, msg_id, _snapshot())
    for bit, fields in _READ_FIELDS.items():
        for name, value in fields.items():
            snap = _snapshot()
            setattr(snap, name, value)
            if not reads & bit:
                assert telemetry.frame(mav, msg_id, snap) == reference, f"{msg_id} reads {name}: not in SENSOR_READS"
    assert set(telemetry.SENSOR_READS) >= set(STREAMED) - {mavlink.MAVLINK_MSG_ID_HEARTBEAT}


def test_land_detector_airborne_shortcut_gives_the_full_evaluation() -> None:
    """In flight with the contact model saying airborne the detector skips its evaluation: over random flights
    (touchdowns, bounces, slow descents, disarms) the states and stages are those of the full evaluation."""
    rng = np.random.default_rng(11)
    for _ in range(20):
        fast, full = LandDetector(ParamTable()), LandDetector(ParamTable())
        full.airborne_shortcut = False
        t = 0.0
        for _ in range(600):
            t += 0.01
            vel = rng.choice([0.0, 0.1, 0.6], size=3) * rng.choice([-1.0, 1.0], size=3)
            thrust = float(rng.choice([0.0, 0.1, 0.3, 0.5, 0.8]))
            armed = bool(rng.random() > 0.02)
            hint = [True, False, False, False, None][int(rng.integers(0, 5))]
            a = fast.update(t, vel, thrust, armed, hint)
            b = full.update(t, vel, thrust, armed, hint)
            assert a == b
            for sa, sb in ((fast.ground_contact, full.ground_contact), (fast.maybe_landed, full.maybe_landed),
                           (fast.landed, full.landed)):
                assert (sa.state, sa._since_s) == (sb.state, sb._since_s)
            assert fast._t_takeoff_s == full._t_takeoff_s

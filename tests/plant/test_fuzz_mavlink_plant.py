"""Fuzzing the plant's MAVLink receive path: whatever arrives in a datagram, the endpoint never raises, never
lets a handler fail, answers only with well-formed frames, and no NaN or infinity reaches the attitude loop.

The endpoint is the real one inside a real PlantSim; datagrams enter where the socket hands them over
(``UdpLink.on_datagram``) and replies leave through a transport that keeps the bytes instead of sending them.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct

import numpy as np
import pytest
from hypothesis import event, given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4, signing
from plant.config import plant_config_from_mapping
from plant.link.streams import ONBOARD_RATES_HZ
from plant.link.udp_link import UdpLink
from plant.sim import PlantSim, SimOptions
from tests.fuzz_support import ABSURD_FLOATS, framed_payloads, fuzz_settings, mutated

PEER = ("127.0.0.1", 40000)
PARAM_NAMES = ("MPC_THR_HOVER", "MC_ROLL_P", "MC_ROLLRATE_P", "SIM_LKS_PER_US", "SIM_LKS_DELAY_US", "COM_OF_LOSS_T",
               "MIS_TAKEOFF_ALT", "MPC_TILTMAX_AIR")
CFG = plant_config_from_mapping({})
CONTROL_IDS = [
    mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
    mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT, mavlink.MAVLINK_MSG_ID_PARAM_SET,
    mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ, mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
    mavlink.MAVLINK_MSG_ID_SET_MODE, mavlink.MAVLINK_MSG_ID_TIMESYNC, mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST,
    mavlink.MAVLINK_MSG_ID_MISSION_CLEAR_ALL, mavlink.MAVLINK_MSG_ID_HEARTBEAT,
]
COMMANDS = [
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_NAV_TAKEOFF,
    mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION,
    mavlink.MAV_CMD_GET_HOME_POSITION,
]


class _Wire:
    """The datagram transport's place: keeps what the endpoint sends."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def sendto(self, data: bytes, addr: object = None) -> None:
        self.sent.append(bytes(data))

    def close(self) -> None:
        pass


class _Errors(logging.Handler):
    """ERROR records of the plant's loggers: the endpoint logs a failing handler instead of raising."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@pytest.fixture(scope="module")
def errors():
    handler = _Errors()
    logger = logging.getLogger("plant")
    logger.addHandler(handler)
    yield handler
    logger.removeHandler(handler)


@pytest.fixture(scope="module")
def loop():
    loop = asyncio.new_event_loop()
    yield loop
    loop.close()


@pytest.fixture(scope="module")
def shared_sim():
    return PlantSim(CFG, SimOptions(offboard_local_port=0, gcs_port=0))


def _peer_mav(key: bytes | None = None) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=px4.COMPANION_COMPID)
    if key is not None:
        signing.enable_signing(mav, key)
    return mav


def _seed_frames() -> list[bytes]:
    """Realistic traffic a companion or ground station sends, as mutation seeds."""
    mav = _peer_mav()
    msgs = [
        mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4),
        mav.set_attitude_target_encode(1234, 1, 1, 0b111, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.6),
        mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
        mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0),
        mav.command_long_encode(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, 10000, 0, 0, 0, 0, 0),
        mav.command_int_encode(1, 1, 0, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, 490.0),
        mav.param_set_encode(1, 1, b"MPC_THR_HOVER", 0.6, mavlink.MAV_PARAM_TYPE_REAL32),
        mav.param_request_read_encode(1, 1, b"SIM_LKS_PER_US", -1),
        mav.param_request_list_encode(1, 1),
        mav.timesync_encode(0, 123456789),
        mav.set_position_target_local_ned_encode(10, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0),
        mav.mission_request_list_encode(1, 1, 0),
    ]
    return [m.pack(mav) for m in msgs]


SEEDS = _seed_frames()
seed_traffic = st.lists(st.sampled_from(SEEDS), min_size=1, max_size=3).map(b"".join)
datagrams = st.one_of(
    st.binary(max_size=300),
    framed_payloads(),
    framed_payloads(CONTROL_IDS),
    seed_traffic.flatmap(mutated),
    st.lists(st.one_of(framed_payloads(CONTROL_IDS), seed_traffic), min_size=2, max_size=4).map(b"".join),
)


def _feed(loop: asyncio.AbstractEventLoop, link: UdpLink, packets: list[bytes]) -> None:
    """Datagrams in as the socket delivers them, inside a running loop (command handling reads its clock)."""

    async def feed() -> None:
        for data in packets:
            link.on_datagram(data, PEER)

    loop.run_until_complete(feed())


def _replies_well_formed(sent: list[bytes]) -> None:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    for frame in sent:
        msgs = parser.parse_buffer(frame) or []
        assert [m.get_type() for m in msgs if m.get_type() == "BAD_DATA"] == [], frame.hex()
        assert len(msgs) == 1


@fuzz_settings(2500)
@given(packets=st.lists(datagrams, min_size=1, max_size=4))
def test_any_datagram_is_counted_never_raises(packets, shared_sim, loop, errors):
    link = UdpLink("fuzz", shared_sim.endpoint, ("127.0.0.1", 0), PEER, ONBOARD_RATES_HZ)
    wire = _Wire()
    link.transport = wire  # type: ignore[assignment]
    errors.records.clear()
    _feed(loop, link, packets)
    s = link.stats
    assert not errors.records, [r.getMessage() for r in errors.records]
    assert s.rx_datagrams == len(packets)
    assert s.rx_messages == sum(s.rx_by_type.values())
    _replies_well_formed(wire.sent)


# ------------------------------------------------------------------------------ absurd control messages
def _unit(c: list[float]) -> list[float]:
    norm = math.sqrt(sum(x * x for x in c))
    return [x / norm for x in c] if norm > 1e-3 else [1.0, 0.0, 0.0, 0.0]


@st.composite
def control_message(draw: st.DrawFn, mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
    f = ABSURD_FLOATS
    kind = draw(st.sampled_from(["attitude", "attitude", "position", "command", "command_int", "param", "mode"]))
    if kind == "attitude":
        q = draw(st.one_of(st.lists(f, min_size=4, max_size=4), st.lists(st.floats(-1, 1), min_size=4, max_size=4)
                           .map(_unit)))
        return mav.set_attitude_target_encode(draw(st.integers(0, 2**32 - 1)), 1, 1, draw(st.integers(0, 255)),
                                              q, draw(f), draw(f), draw(f), draw(f))
    if kind == "position":
        frame = draw(st.sampled_from([mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, 0, 8, 255]))
        values = [draw(f) for _ in range(11)]
        return mav.set_position_target_local_ned_encode(draw(st.integers(0, 2**32 - 1)), 1, 1, frame,
                                                        draw(st.integers(0, 0xFFFF)), *values)
    if kind in ("command", "command_int"):
        cmd = draw(st.one_of(st.sampled_from(COMMANDS), st.integers(0, 0xFFFF)))
        params = [draw(f) for _ in range(7)]
        if kind == "command":
            return mav.command_long_encode(1, 1, cmd, draw(st.integers(0, 255)), *params)
        x, y = draw(st.integers(-(2**31), 2**31 - 1)), draw(st.integers(-(2**31), 2**31 - 1))
        return mav.command_int_encode(1, 1, draw(st.integers(0, 255)), cmd, 0, 0, *params[:4], x, y, params[6])
    if kind == "param":
        names = [n.encode() for n in PARAM_NAMES]
        name = draw(st.one_of(st.sampled_from(names), st.binary(max_size=16)))
        value = draw(st.one_of(f, st.integers(-(2**31), 2**31 - 1).map(
            lambda i: struct.unpack("<f", struct.pack("<i", i))[0])))
        return mav.param_set_encode(1, 1, name[:16], value, draw(st.integers(0, 12)))
    return mav.set_mode_encode(1, draw(st.integers(0, 255)), draw(st.integers(0, 2**32 - 1)))


def _arm_offboard_prefix(mav: mavlink.MAVLink) -> list[mavlink.MAVLink_message]:
    level = [1.0, 0.0, 0.0, 0.0]
    return [
        mav.set_attitude_target_encode(0, 1, 1, 0b111, level, 0, 0, 0, 0.6),
        mav.set_attitude_target_encode(0, 1, 1, 0b111, level, 0, 0, 0, 0.6),
        mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
        mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                px4.MainMode.OFFBOARD, 0, 0, 0, 0, 0),
    ]


def _finite(*arrays: object) -> bool:
    return all(np.all(np.isfinite(np.asarray(a, dtype=float))) for a in arrays)


def _fly(prefix: list[bytes], per_tick: list[bytes]) -> tuple[PlantSim, list[dict[str, object]]]:
    """The world loop for real (physics, autopilot, streams): ``prefix`` arrives before the first autopilot
    tick, then one of ``per_tick`` before each of the next ticks; what the attitude loop held after each."""
    sim = PlantSim(CFG, SimOptions(duration_s=0.01 * (len(per_tick) + 2), speed_factor=math.inf,
                                   offboard_local_port=0, gcs_port=0, offboard_port=9))
    link = sim.endpoint.links[0]
    arrivals = [prefix, *[[frame] for frame in per_tick]]
    ticks: list[dict[str, object]] = []
    update = sim.stack.update

    def update_with_arrivals(*args: object) -> np.ndarray:
        for frame in arrivals.pop(0) if arrivals else []:
            link.on_datagram(frame, PEER)
        out = update(*args)
        i = sim.stack.internals
        ticks.append({"source": i.source, "q_sp": i.q_sp_frd_ned.copy(), "thrust_sp": i.thrust_sp_norm,
                      "rate_sp": i.rate_sp_frd_radps.copy(), "torque": i.torque_norm_frd.copy(),
                      "motor": np.array(out, dtype=float)})
        return out

    sim.stack.update = update_with_arrivals  # type: ignore[method-assign]
    asyncio.run(sim.run())
    return sim, ticks


def test_the_prefix_puts_the_vehicle_in_offboard():
    """So that the fuzzed setpoints after it do reach the attitude loop."""
    mav = _peer_mav()
    tilt = mav.set_attitude_target_encode(0, 1, 1, 0b111, [0.9962, 0.0872, 0.0, 0.0], 0, 0, 0, 0.7)
    sim, ticks = _fly([m.pack(mav) for m in _arm_offboard_prefix(mav)], [tilt.pack(mav)])
    assert sim.stack.commander.armed and [t["source"] for t in ticks[:2]] == ["offboard", "offboard"]
    np.testing.assert_allclose(ticks[1]["q_sp"], [0.9962, 0.0872, 0.0, 0.0], atol=1e-3)


@fuzz_settings(75)  # each example flies the plant for a while: 150 took 37 s of the suite
@given(data=st.data(), armed=st.booleans())
def test_absurd_setpoints_and_commands_never_reach_the_attitude_loop(data, armed, errors):
    mav = _peer_mav()
    msgs = data.draw(st.lists(control_message(mav), min_size=1, max_size=6))
    errors.records.clear()
    prefix = [m.pack(mav) for m in _arm_offboard_prefix(mav)] if armed else []
    sim, ticks = _fly(prefix, [m.pack(mav) for m in msgs])
    assert not errors.records, [r.getMessage() for r in errors.records]
    assert len(ticks) >= len(msgs) + 1, "a fuzzed message arrived after the last tick"
    event(f"last tick: {ticks[-1]['source']}")
    for tick in ticks:
        assert _finite(tick["q_sp"], tick["thrust_sp"], tick["rate_sp"], tick["torque"], tick["motor"]), tick
        assert abs(np.linalg.norm(tick["q_sp"]) - 1.0) < 1e-6, tick
        assert -1e-6 <= tick["thrust_sp"] <= 1.0 + 1e-6, tick  # the endpoint's float32 tolerance
        assert np.all((tick["motor"] >= 0.0) & (tick["motor"] <= 1.0)), tick
    state = sim.vehicle.state
    assert _finite(state.pos_ned_m, state.vel_ned_mps, state.q_frd_ned, state.omega_frd_radps,
                   state.rotor_speed_radps), state
    assert all(math.isfinite(sim.params.get(name)) for name in sim.params.names())


# ---------------------------------------------------------------------------------------------- signing
KEY = bytes(range(1, 33))


def _signed_link(sim: PlantSim) -> UdpLink:
    link = UdpLink("signed", sim.endpoint, ("127.0.0.1", 0), PEER, ONBOARD_RATES_HZ, signing_key=KEY)
    link.transport = _Wire()  # type: ignore[assignment]
    return link


@fuzz_settings(1500)
@given(index=st.integers(0, len(SEEDS) - 1), position=st.integers(0, 10_000), change=st.integers(1, 255))
def test_any_changed_byte_of_a_signed_frame_is_refused(index, position, change, shared_sim, loop):
    link = _signed_link(shared_sim)
    mav = _peer_mav(KEY)
    msg = mavlink.MAVLink(None).parse_buffer(SEEDS[index])[0]
    genuine = msg.pack(mav)
    altered = bytearray(genuine)
    altered[position % len(altered)] ^= change

    _feed(loop, link, [bytes(altered)])
    s = link.stats
    assert s.rx_messages == 0, f"altered frame accepted: byte {position % len(altered)} ^ {change}"
    assert s.rx_bad + s.rx_unknown + s.rx_unsigned + s.rx_bad_signature + s.rx_replayed >= 1, "refused, uncounted"
    # ... while the untouched frame of the same stream still gets through (nothing was poisoned).
    _feed(loop, link, [msg.pack(mav)])
    assert link.stats.rx_messages == 1


@st.composite
def forged_signed(draw: st.DrawFn) -> bytes:
    """A well-framed message flagged as signed, with a signature block made up (link id, time, signature)."""
    msg = mavlink.MAVLink(None).parse_buffer(draw(st.sampled_from(SEEDS)))[0]
    mav = _peer_mav(draw(st.binary(min_size=32, max_size=32)))  # a key that is not ours
    frame = bytearray(msg.pack(mav))
    if draw(st.booleans()):  # or the right header with a random block
        frame[-13:] = draw(st.binary(min_size=13, max_size=13))
    return bytes(frame)


@fuzz_settings(800)
@given(packets=st.lists(st.one_of(st.binary(max_size=300), framed_payloads(CONTROL_IDS), forged_signed(),
                                  seed_traffic.flatmap(mutated)), min_size=1, max_size=4))
def test_signing_on_nothing_unsigned_or_forged_gets_through(packets, shared_sim, loop):
    link = _signed_link(shared_sim)
    _feed(loop, link, packets)
    assert link.stats.rx_messages == 0

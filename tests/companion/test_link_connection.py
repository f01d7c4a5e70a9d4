"""MavlinkLink over real sockets against a real pymavlink autopilot peer (tests/link_peer.py)."""

from __future__ import annotations

import asyncio
import os
import random
import struct
import tty
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.link.connection import (
    IGNORE_BODY_RATES,
    CommandTimeoutError,
    LinkError,
    LinkEventKind,
    MavlinkLink,
)
from tests.link_peer import ARDUPILOT, PX4, AutopilotPeer, linked, run, v2_connection, wait_until

ARM = mav2.MAV_CMD_COMPONENT_ARM_DISARM
ARM_PARAMS = [1, 0, 0, 0, 0, 0, 0]


def test_locks_onto_autopilot_not_gcs_and_speaks_mavlink2() -> None:
    async def main() -> None:
        async with MavlinkLink("udpin:127.0.0.1:0") as link:
            _, port = link.local_address
            url = f"udpout:127.0.0.1:{port}"
            gcs = AutopilotPeer(
                url, sysid=255, compid=190, autopilot=mav2.MAV_AUTOPILOT_INVALID, mav_type=mav2.MAV_TYPE_GCS
            )
            other = AutopilotPeer(
                url,
                sysid=1,
                compid=192,
                autopilot=mav2.MAV_AUTOPILOT_INVALID,
                mav_type=mav2.MAV_TYPE_ONBOARD_CONTROLLER,
            )
            with gcs, other:
                await wait_until(lambda: link.stats.rx_by_type["HEARTBEAT"] >= 6, what="foreign heartbeats")
                assert link.autopilot is None
                with pytest.raises(TimeoutError, match="no autopilot HEARTBEAT"):
                    await link.wait_heartbeat(0.2)
                with AutopilotPeer(url, autopilot=PX4, custom_mode=123) as ap:
                    info = await link.wait_heartbeat(3.0)
                    assert (info.system_id, info.component_id, info.autopilot) == (1, 1, PX4)
                    assert info.type == mav2.MAV_TYPE_QUADROTOR and info.custom_mode == 123
                    assert link.last_heartbeat_age_s < 1.0
                    # the companion's own heartbeat reaches the autopilot, as MAVLink 2, with our ids
                    await wait_until(
                        lambda: any(m.get_type() == "HEARTBEAT" for m in ap.received), what="our heartbeat"
                    )
                    hb = next(m for m in ap.received if m.get_type() == "HEARTBEAT")
                    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 191)
                    assert hb.type == mav2.MAV_TYPE_ONBOARD_CONTROLLER
                    assert hb.autopilot == mav2.MAV_AUTOPILOT_INVALID
                    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 magic
                    assert link.stats.tx_messages >= 1

    run(main())


def test_command_retried_with_confirmation_until_acked() -> None:
    async def main() -> None:
        async with linked(drop_commands=2) as (link, peer):
            result = await link.command_long(ARM, ARM_PARAMS, timeout_s=0.3, retries=3)
            assert result == mav2.MAV_RESULT_ACCEPTED
            assert [c.confirmation for c in peer.commands] == [0, 1, 2]
            assert all(c.target_system == 1 and c.target_component == 1 for c in peer.commands)
            await wait_until(lambda: link.autopilot.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED, what="armed")

    run(main())


def test_command_gives_up_after_retries() -> None:
    async def main() -> None:
        async with linked(drop_commands=99) as (link, peer):
            with pytest.raises(CommandTimeoutError, match="400"):
                await link.command_long(ARM, ARM_PARAMS, timeout_s=0.1, retries=2)
            assert [c.confirmation for c in peer.commands] == [0, 1, 2]

    run(main())


def test_command_in_progress_then_final_result_without_resend() -> None:
    async def main() -> None:
        async with linked(in_progress_s=0.8) as (link, peer):  # the result comes well after timeout_s
            assert await link.command_long(ARM, ARM_PARAMS, timeout_s=0.4) == mav2.MAV_RESULT_ACCEPTED
            assert len(peer.commands) == 1

    run(main())


def test_bad_command_params_rejected_before_sending() -> None:
    async def main() -> None:
        async with linked() as (link, peer):
            with pytest.raises(ValueError, match="7 params"):
                await link.command_long(ARM, [1, 0])
            with pytest.raises(ValueError, match="rate_hz"):
                await link.set_message_interval(32, float("nan"))
            assert await link.set_message_interval(mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0) == 0
            assert peer.message_intervals == {mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1e6 / 50.0}
            assert not any(c.command == ARM for c in peer.commands)

    run(main())


def test_param_set_px4_packs_integers_bytewise() -> None:
    params = {
        "SIM_LKS_PER_US": (0.0, mav2.MAV_PARAM_TYPE_INT32),
        "MPC_THR_HOVER": (0.5, mav2.MAV_PARAM_TYPE_REAL32),
    }

    async def main() -> None:
        async with linked(params=params) as (link, peer):
            echoed = await link.param_set("SIM_LKS_PER_US", 25000, mav2.MAV_PARAM_TYPE_INT32)
            assert echoed == 25000.0
            assert peer.params["SIM_LKS_PER_US"] == (25000.0, mav2.MAV_PARAM_TYPE_INT32)
            wire = peer.param_sets_wire[-1][1]
            assert wire == struct.unpack("<f", struct.pack("<i", 25000))[0] and wire != 25000.0
            assert await link.param_get("SIM_LKS_PER_US") == 25000.0
            hover = await link.param_set("MPC_THR_HOVER", 0.42, mav2.MAV_PARAM_TYPE_REAL32)
            assert hover == pytest.approx(0.42, abs=1e-7)  # float32 on the wire
            with pytest.raises(CommandTimeoutError, match="NO_SUCH"):
                await link.param_get("NO_SUCH", timeout_s=0.05, retries=1)
            with pytest.raises(ValueError, match="not an integer"):
                await link.param_set("SIM_LKS_PER_US", 1.5, mav2.MAV_PARAM_TYPE_INT32)
            with pytest.raises(ValueError, match="finite"):
                await link.param_set("MPC_THR_HOVER", float("nan"), mav2.MAV_PARAM_TYPE_REAL32)
            with pytest.raises(ValueError, match=r"1\.\.16"):
                await link.param_get("A_NAME_LONGER_THAN_16")

    run(main())


def test_param_set_ardupilot_casts() -> None:
    params = {"GUID_OPTIONS": (0.0, mav2.MAV_PARAM_TYPE_INT32)}

    async def main() -> None:
        async with linked(params=params, autopilot=ARDUPILOT) as (link, peer):
            assert await link.param_set("GUID_OPTIONS", 8, mav2.MAV_PARAM_TYPE_INT32) == 8.0
            assert peer.param_sets_wire[-1] == ("GUID_OPTIONS", 8.0)

    run(main())


def test_attitude_target_on_the_wire() -> None:
    q = np.array([np.cos(0.2), 0.0, np.sin(0.2), 0.0])

    async def main() -> None:
        async with linked() as (link, peer):
            link.send_attitude_target(12345, q, 0.61)
            await wait_until(lambda: peer.attitude_targets, what="SET_ATTITUDE_TARGET")
            sp = peer.attitude_targets[0]
            assert sp.time_boot_ms == 12345 and sp.type_mask == IGNORE_BODY_RATES == 7
            assert (sp.target_system, sp.target_component) == (1, 1)
            np.testing.assert_allclose(sp.q, q, atol=1e-7)
            assert sp.thrust == pytest.approx(0.61, abs=1e-7)

    run(main())


def test_non_finite_or_out_of_range_setpoints_never_sent() -> None:
    good_q = np.array([1.0, 0.0, 0.0, 0.0])

    async def main() -> None:
        async with linked() as (link, peer):
            bad = [
                (np.array([np.nan, 0.0, 0.0, 0.0]), 0.5, "q_frd_ned"),
                (np.array([1.0, 0.0, np.inf, 0.0]), 0.5, "q_frd_ned"),
                (np.array([0.7, 0.0, 0.0, 0.0]), 0.5, "unit"),
                (np.array([1.0, 0.0, 0.0]), 0.5, "q_frd_ned"),
                (good_q, float("nan"), "thrust_norm"),
                (good_q, 1.2, "thrust_norm"),
                (good_q, -0.1, "thrust_norm"),
            ]
            for q, thrust, field in bad:
                with pytest.raises(ValueError, match=field):
                    link.send_attitude_target(1, q, thrust)
            with pytest.raises(ValueError, match="time_boot_ms"):
                link.send_attitude_target(-1, good_q, 0.5)
            link.send_attitude_target(99, good_q, 0.5)  # a sentinel: once it arrives, nothing else did
            await wait_until(lambda: peer.attitude_targets, what="sentinel setpoint")
            await asyncio.sleep(0.05)
            assert [sp.time_boot_ms for sp in peer.attitude_targets] == [99]

    run(main())


def _frame_v2(msg_id: int, payload: bytes, seq: int = 0) -> bytes:
    header = struct.pack("<BBBBBBB", 0xFD, len(payload), 0, 0, seq, 1, 1) + msg_id.to_bytes(3, "little")
    return header + payload + b"\x00\x00"


def test_garbled_bad_crc_and_unknown_counted_without_crashing() -> None:
    async def main() -> None:
        async with linked() as (link, peer):
            boom = link.subscribe("SYSTEM_TIME", lambda msg: 1 / 0)
            rng = random.Random(7)
            garbage = bytes(b for b in (rng.randrange(256) for _ in range(300)) if b not in (0xFD, 0xFE))
            peer.send_raw(garbage)
            good = peer.conn.mav.system_time_encode(0, 1000).pack(peer.conn.mav)
            bad_crc = bytearray(good)
            bad_crc[-1] ^= 0xFF
            peer.send_raw(bytes(bad_crc))
            peer.send_raw(_frame_v2(0xABCDE, b"\x01\x02\x03"))  # an id no dialect knows
            before = link.stats.callback_errors
            peer.send(lambda m: m.system_time_send(0, 2000))
            msg = await link.recv_match("SYSTEM_TIME", lambda m: m.time_boot_ms == 2000, timeout_s=2.0)
            assert msg is not None  # the reader survived, and a raising subscriber did not stop dispatch
            assert link.stats.rx_bad >= 2
            assert link.stats.rx_bad_reasons["invalid"] >= 1  # "invalid MAVLink CRC ..."
            assert link.stats.rx_unknown == 1
            assert link.stats.rx_by_type["SYSTEM_TIME"] == 1  # only the good one
            assert link.stats.callback_errors == before + 1
            boom()
            assert link.is_open and link.last_heartbeat_age_s < 1.0

    run(main())


def test_link_loss_and_regain_are_events() -> None:
    async def main() -> None:
        async with linked(link_kwargs={"heartbeat_timeout_s": 0.5}) as (link, peer):
            seen = []
            link.on_event(seen.append)
            peer.heartbeats_enabled = False
            await wait_until(lambda: link.link_lost, what="link lost")
            assert link.last_heartbeat_age_s > 0.5
            peer.heartbeats_enabled = True
            await wait_until(lambda: not link.link_lost, what="link regained")
            kinds = [e.kind for e in seen]
            assert kinds == [LinkEventKind.LINK_LOST, LinkEventKind.LINK_REGAINED]
            assert list(link.events)[-2:] == seen

    run(main())


def _system_time(peer: AutopilotPeer, time_boot_ms: int) -> None:
    peer.send(lambda m: m.system_time_send(0, time_boot_ms))


def test_time_reset_when_boot_clock_steps_back() -> None:
    async def main() -> None:
        async with linked() as (link, peer):
            for t_ms in (10_000, 10_100, 9_900):  # 9_900: a reordered packet, not a restart
                _system_time(peer, t_ms)
                await link.recv_match("SYSTEM_TIME", lambda m, t=t_ms: m.time_boot_ms == t, timeout_s=2.0)
            assert not any(e.kind == LinkEventKind.TIME_RESET for e in link.events)
            _system_time(peer, 50)  # the plant restarted
            await wait_until(
                lambda: any(e.kind == LinkEventKind.TIME_RESET for e in link.events), what="time reset"
            )
            assert "10100" in next(e for e in link.events if e.kind == LinkEventKind.TIME_RESET).detail

    run(main())


def test_time_reset_after_heartbeat_gap_even_if_small() -> None:
    async def main() -> None:
        async with linked() as (link, peer):
            _system_time(peer, 10_000)
            await link.recv_match("SYSTEM_TIME", timeout_s=2.0)
            peer.heartbeats_enabled = False
            await asyncio.sleep(1.7)  # longer than the reboot gap: the autopilot went away
            peer.heartbeats_enabled = True
            await link.recv_match("HEARTBEAT", timeout_s=2.0)
            _system_time(peer, 9_700)  # only 0.3 s back, but after a gap: a new boot
            await wait_until(
                lambda: any(e.kind == LinkEventKind.TIME_RESET for e in link.events), what="time reset"
            )

    run(main())


def test_udpout_link() -> None:
    async def main() -> None:
        with AutopilotPeer("udpin:127.0.0.1:0") as peer:
            host, port = peer.address()
            async with MavlinkLink(f"udpout:{host}:{port}") as link:
                # the autopilot learns our address from our heartbeat, then answers
                info = await link.wait_heartbeat(3.0)
                assert info.autopilot == PX4
                assert await link.command_long(ARM, ARM_PARAMS, timeout_s=0.3) == mav2.MAV_RESULT_ACCEPTED

    run(main())


def test_tcp_link_and_reconnect() -> None:
    async def main() -> None:
        with AutopilotPeer("tcpin:127.0.0.1:0") as peer:
            host, port = peer.address()
            async with MavlinkLink(f"tcp:{host}:{port}") as link:
                assert (await link.wait_heartbeat(3.0)).autopilot == PX4
                assert await link.command_long(ARM, ARM_PARAMS, timeout_s=0.3) == mav2.MAV_RESULT_ACCEPTED
                with peer._lock:  # the autopilot drops the TCP connection; tcpin listens again
                    peer.conn.port.close()
                    peer.conn.port = None
                    peer.conn.fd = peer.conn.listen.fileno()
                await wait_until(lambda: link.stats.rx_errors >= 1, what="EOF noticed")
                n = len(peer.commands)
                await wait_until(lambda: peer.conn.port is not None, timeout_s=4.0, what="reconnect")
                assert await link.command_long(ARM, ARM_PARAMS, timeout_s=0.3) == mav2.MAV_RESULT_ACCEPTED
                assert len(peer.commands) > n

    run(main())


class _PtyConn:
    """The autopilot end of a pseudo-terminal, with the mavutil connection interface the peer uses."""

    def __init__(self, master_fd: int) -> None:
        self.fd = master_fd
        self.mav = mav2.MAVLink(self, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True

    def write(self, data: bytes) -> None:
        os.write(self.fd, bytes(data))

    def recv_msg(self) -> Any:
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            data = b""
        return self.mav.parse_char(data)

    def close(self) -> None:
        os.close(self.fd)


def test_serial_link_over_pty() -> None:
    master_fd, slave_fd = os.openpty()
    tty.setraw(slave_fd)
    os.set_blocking(master_fd, False)
    slave = os.ttyname(slave_fd)

    async def main() -> None:
        peer = AutopilotPeer("udpin:127.0.0.1:0")
        peer.conn.close()
        peer.conn = _PtyConn(master_fd)
        with peer:
            async with MavlinkLink(f"{slave},921600") as link:
                assert (await link.wait_heartbeat(3.0)).autopilot == PX4
                assert await link.command_long(ARM, ARM_PARAMS, timeout_s=0.3) == mav2.MAV_RESULT_ACCEPTED

    try:
        run(main())
    finally:
        os.close(slave_fd)


def test_signed_link() -> None:
    key = bytes(range(32))

    async def main() -> None:
        async with MavlinkLink("udpin:127.0.0.1:0", signing_key=key) as link:
            _, port = link.local_address
            with AutopilotPeer(f"udpout:127.0.0.1:{port}", signing_key=key) as peer:
                await link.wait_heartbeat(3.0)
                assert await link.command_long(ARM, ARM_PARAMS, timeout_s=0.3) == mav2.MAV_RESULT_ACCEPTED
                assert peer.commands[0].get_signed()
        async with MavlinkLink("udpin:127.0.0.1:0", signing_key=key) as link:
            _, port = link.local_address
            with AutopilotPeer(f"udpout:127.0.0.1:{port}"):  # unsigned: not ours to obey
                with pytest.raises(TimeoutError):
                    await link.wait_heartbeat(0.3)
                assert link.stats.rx_bad > 0 and link.stats.rx_bad_reasons["Invalid"] > 0

    run(main())


def test_bad_configuration_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="source_component"):
        MavlinkLink("udpin:127.0.0.1:0", source_component=0)
    with pytest.raises(ValueError, match="signing_key"):
        MavlinkLink("udpin:127.0.0.1:0", signing_key=b"short")

    async def main() -> None:
        with pytest.raises(LinkError, match=r"udpin:127\.0\.0\.1-no-port"):
            await MavlinkLink("udpin:127.0.0.1-no-port").open()
        with pytest.raises(LinkError, match="ttyNO_SUCH"):
            await MavlinkLink("/dev/ttyNO_SUCH,921600").open()
        link = MavlinkLink("udpin:127.0.0.1:0")
        with pytest.raises(LinkError, match="not open"):
            link.send_heartbeat()
        async with link:
            with pytest.raises(LinkError, match="wait_heartbeat"):
                link.send_attitude_target(0, np.array([1.0, 0, 0, 0]), 0.5)
            pending = asyncio.ensure_future(link.recv_match("HEARTBEAT", timeout_s=5.0))
            await asyncio.sleep(0.01)
        with pytest.raises(LinkError, match="closed"):
            await pending

    run(main())


def test_peer_helper_speaks_v2() -> None:
    # the peer is test equipment: make sure it is not silently MAVLink 1
    conn = v2_connection("udpin:127.0.0.1:0", 1, 1)
    try:
        assert conn.mav.heartbeat_encode(2, 12, 0, 0, 0).pack(conn.mav)[0] == 0xFD
    finally:
        conn.close()


def test_heartbeats_on_the_callers_clock_once_it_beats() -> None:
    """Lockstep beats inside the tick (sim time): the wall-clock task then sends none, so a seeded link fault
    sees the same datagrams whatever the machine's speed."""

    async def main() -> None:
        async with linked({"heartbeat_period_s": 0.1}) as (link, ap):

            def beats() -> int:
                return sum(m.get_type() == "HEARTBEAT" for m in ap.received)

            await wait_until(lambda: beats() >= 2, what="wall-clock heartbeats")
            link.beat_at(100.0)  # the caller's clock takes over: one beat now
            await asyncio.sleep(0.15)
            taken_over = beats()
            await asyncio.sleep(0.5)  # five wall periods: nothing from the task
            assert beats() == taken_over
            for t_s in (100.05, 100.09):  # within the period of the caller's clock: none
                link.beat_at(t_s)
            link.beat_at(100.1)  # one period on: one
            await wait_until(lambda: beats() == taken_over + 1, what="the caller's beat")
            await asyncio.sleep(0.2)
            assert beats() == taken_over + 1

    run(main())

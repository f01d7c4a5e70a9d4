"""A small autopilot-like pymavlink peer for the link tests: real sockets, its own thread.

It sends HEARTBEATs, answers COMMAND_LONG with COMMAND_ACK (optionally dropping the first N, or answering
IN_PROGRESS first), PARAM_SET / PARAM_REQUEST_READ with PARAM_VALUE, and records SET_ATTITUDE_TARGET.
It encodes parameters the way the autopilot it pretends to be does (PX4 bytewise, ArduPilot C cast),
written here independently of the code under test.
"""

from __future__ import annotations

import asyncio
import contextlib
import select
import struct
import threading
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

PX4 = mav2.MAV_AUTOPILOT_PX4
ARDUPILOT = mav2.MAV_AUTOPILOT_ARDUPILOTMEGA


def v2_connection(url: str, sysid: int, compid: int, signing_key: bytes | None = None) -> Any:
    conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid)
    conn.mav = mav2.MAVLink(conn, srcSystem=sysid, srcComponent=compid)
    conn.mav.robust_parsing = True
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    conn.first_byte = False
    if signing_key is not None:
        conn.setup_signing(signing_key, sign_outgoing=True)
    return conn


class AutopilotPeer:
    def __init__(
        self,
        url: str,
        *,
        autopilot: int = PX4,
        mav_type: int = mav2.MAV_TYPE_QUADROTOR,
        sysid: int = 1,
        compid: int = 1,
        heartbeat_hz: float = 20.0,
        drop_commands: int = 0,
        in_progress_s: float = 0.0,
        params: dict[str, tuple[float, int]] | None = None,
        read_only_params: frozenset[str] = frozenset(),
        signing_key: bytes | None = None,
        custom_mode: int = 0,
    ) -> None:
        self.conn = v2_connection(url, sysid, compid, signing_key)
        self.autopilot = autopilot
        self.mav_type = mav_type
        self.sysid, self.compid = sysid, compid
        self.heartbeat_period_s = 1.0 / heartbeat_hz
        self.heartbeats_enabled = True
        self.drop_commands = drop_commands
        self.in_progress_s = in_progress_s  # > 0: ack IN_PROGRESS, then the result this much later
        self.params = dict(params or {})
        self.read_only_params = read_only_params
        self.base_mode = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        self.custom_mode = custom_mode
        self.commands: list[Any] = []
        self.attitude_targets: list[Any] = []
        self.param_sets_wire: list[tuple[str, float]] = []
        self.received: list[Any] = []
        self.message_intervals: dict[int, float] = {}
        self.boot_offset_ms = 0
        self._t0 = time.monotonic()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    # --- lifecycle
    def __enter__(self) -> AutopilotPeer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()

    def address(self) -> tuple[str, int]:
        sock = getattr(self.conn, "listen", None) or self.conn.port
        return sock.getsockname()[:2]

    # --- clock
    def time_boot_ms(self) -> int:
        return self.boot_offset_ms + int((time.monotonic() - self._t0) * 1000.0)

    def reboot(self, boot_offset_ms: int = 0) -> None:
        """A restarted autopilot: its boot clock starts again from ``boot_offset_ms``."""
        self._t0 = time.monotonic()
        self.boot_offset_ms = boot_offset_ms

    # --- sending, from any thread
    def send(self, fn: Callable[[Any], None]) -> None:
        with self._lock:
            fn(self.conn.mav)

    def send_raw(self, data: bytes) -> None:
        with self._lock:
            self.conn.write(data)

    def send_heartbeat(self) -> None:
        self.send(
            lambda m: m.heartbeat_send(
                self.mav_type, self.autopilot, self.base_mode, self.custom_mode, mav2.MAV_STATE_STANDBY
            )
        )

    # --- autopilot behaviour
    def _encode(self, value: float, ptype: int) -> float:
        if self.autopilot == PX4 and ptype == mav2.MAV_PARAM_TYPE_INT32:
            return struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return float(value)

    def _decode(self, wire: float, ptype: int) -> float:
        if self.autopilot == PX4 and ptype == mav2.MAV_PARAM_TYPE_INT32:
            return float(struct.unpack("<i", struct.pack("<f", wire))[0])
        return float(wire)

    def _send_param(self, name: str) -> None:
        value, ptype = self.params[name]
        index = sorted(self.params).index(name)
        self.send(
            lambda m: m.param_value_send(
                name.encode(), self._encode(value, ptype), ptype, len(self.params), index
            )
        )

    def _ack(self, msg: Any, result: int, progress: int = 0) -> None:
        self.send(
            lambda m: m.command_ack_send(
                msg.command, result, progress, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _on_command(self, msg: Any) -> None:
        self.commands.append(msg)
        if len(self.commands) <= self.drop_commands:
            return
        if msg.command == mav2.MAV_CMD_DO_SET_MODE:
            if self.autopilot == PX4:
                self.custom_mode = (int(msg.param2) << 16) | (int(msg.param3) << 24)
            else:
                self.custom_mode = int(msg.param2)
        elif msg.command == mav2.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 == 1.0:
                self.base_mode |= mav2.MAV_MODE_FLAG_SAFETY_ARMED
            else:
                self.base_mode &= ~mav2.MAV_MODE_FLAG_SAFETY_ARMED
        elif msg.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.message_intervals[int(msg.param1)] = msg.param2
        if self.in_progress_s > 0.0:
            self._ack(msg, mav2.MAV_RESULT_IN_PROGRESS, 50)
            time.sleep(self.in_progress_s)
        self._ack(msg, mav2.MAV_RESULT_ACCEPTED)

    def _handle(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        self.received.append(msg)
        to_me = getattr(msg, "target_system", self.sysid) == self.sysid
        if mtype == "COMMAND_LONG" and to_me:
            self._on_command(msg)
        elif mtype == "PARAM_SET" and to_me:
            self.param_sets_wire.append((msg.param_id, msg.param_value))
            if msg.param_id not in self.read_only_params:
                self.params[msg.param_id] = (self._decode(msg.param_value, msg.param_type), msg.param_type)
            if msg.param_id in self.params:
                self._send_param(msg.param_id)
        elif mtype == "PARAM_REQUEST_READ" and to_me:
            if msg.param_id in self.params:
                self._send_param(msg.param_id)
        elif mtype == "SET_ATTITUDE_TARGET" and to_me:
            self.attitude_targets.append(msg)

    def _run(self) -> None:
        next_hb = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if self.heartbeats_enabled and now >= next_hb:
                self.send_heartbeat()
                next_hb = now + self.heartbeat_period_s
            fd = self.conn.fd
            ready = select.select([fd], [], [], 0.005)[0] if fd is not None else [True]
            if not ready:
                continue
            while True:
                with self._lock:
                    msg = self.conn.recv_msg()
                if msg is None:
                    break
                self._handle(msg)


async def wait_until(predicate: Callable[[], bool], timeout_s: float = 3.0, what: str = "condition") -> None:
    """Poll ``predicate`` on the event loop (so the link keeps reading) until true; fail after timeout."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


def run(coro: Any, timeout_s: float = 15.0) -> Any:
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


@contextlib.asynccontextmanager
async def linked(
    link_kwargs: dict[str, Any] | None = None, **peer_kwargs: Any
) -> AsyncIterator[tuple[Any, AutopilotPeer]]:
    """A companion link on an ephemeral UDP port and an autopilot peer sending to it, heartbeat heard."""
    from companion.link.connection import MavlinkLink

    async with MavlinkLink("udpin:127.0.0.1:0", **(link_kwargs or {})) as link:
        _, port = link.local_address
        with AutopilotPeer(f"udpout:127.0.0.1:{port}", **peer_kwargs) as peer:
            await link.wait_heartbeat(3.0)
            yield link, peer

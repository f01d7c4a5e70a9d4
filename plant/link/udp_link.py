"""One MAVLink link of the plant's endpoint: a UDP socket with its peer, streams and counters. The TCP link
(ArduPilot SITL's 5760) is one of these over a stream socket (plant.link.tcp_server)."""

from __future__ import annotations

import asyncio
import logging
import socket
import struct
from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink

from flightcore import signing
from plant.link import telemetry
from plant.link.streams import StreamTable

if TYPE_CHECKING:
    from plant.link.mavlink_endpoint import MavlinkEndpoint

log = logging.getLogger(__name__)


@dataclass
class LinkStats:
    rx_datagrams: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    rx_unknown: int = 0
    rx_foreign_target: int = 0
    rx_foreign_source: int = 0  # control messages from a source not on the allow-list
    rx_unsigned: int = 0  # signing on: frames without a signature
    rx_bad_signature: int = 0  # signing on: signature does not verify (wrong key, altered frame)
    rx_replayed: int = 0  # signing on: timestamp not newer than the last one of its stream
    tx_messages: int = 0
    setpoints_accepted: int = 0
    setpoints_rejected: Counter = field(default_factory=Counter)
    rx_by_type: Counter = field(default_factory=Counter)


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: UdpLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.link.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable while nobody listens
        log.debug("udp %s: %s", self.link.name, exc)


class UdpLink:
    """One MAVLink instance: its own parser, sequence numbers, stream table and remote address."""

    stream = False  # datagrams: a frame never spans two (plant.link.tcp_server's link is a stream)

    def __init__(
        self,
        name: str,
        endpoint: MavlinkEndpoint,
        bind: tuple[str, int],
        remote: tuple[str, int],
        rates_hz: dict[int, float],
        *,
        signing_key: bytes | None = None,
        link_id: int = 0,
    ) -> None:
        self.name = name
        self.endpoint = endpoint
        self.bind = bind
        self.remote = remote
        self.mav = signing.guarded(mavlink.MAVLink)(None, srcSystem=endpoint.sysid, srcComponent=endpoint.compid)
        self.mav.robust_parsing = True
        self.streams = StreamTable(dict(rates_hz))
        self.transport: asyncio.DatagramTransport | None = None
        self.stats = LinkStats()
        self.shim: Any = None  # plant.faults.link.LinkShim when link faults are configured
        self._sock: socket.socket | None = None  # the transport's own socket (open), for the direct send path
        self._sock_transport: asyncio.DatagramTransport | None = None
        if signing_key is not None:
            signing.enable_signing(self.mav, signing_key, link_id=link_id, on_reject=self._signature_rejected)

    def _signature_rejected(self, reason: str) -> None:
        if reason == signing.UNSIGNED:
            self.stats.rx_unsigned += 1
        elif reason == signing.REPLAYED:
            self.stats.rx_replayed += 1
        else:
            self.stats.rx_bad_signature += 1

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(lambda: _UdpProtocol(self), local_addr=self.bind)
        wrapped = self.transport.get_extra_info("socket")
        if wrapped is not None:  # a second handle on the transport's socket (same socket, own Python object)
            self._sock = socket.fromfd(wrapped.fileno(), wrapped.family, wrapped.type)
            self._sock.setblocking(False)
            self._sock_transport = self.transport

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        if self._sock is not None:
            self._sock.close()
        self._sock = self._sock_transport = None

    def _sendto(self, data: bytes, addr: tuple[str, int]) -> None:
        """``transport.sendto`` without its per-call overhead: straight to the (non-blocking) socket while the
        transport has nothing queued; a full socket buffer falls back to the transport, which queues."""
        transport = self.transport
        if self._sock is not None and transport is self._sock_transport and not transport.get_write_buffer_size():
            try:
                self._sock.sendto(data, addr)
                return
            except (BlockingIOError, InterruptedError):
                pass
            except OSError as exc:  # e.g. ICMP port unreachable from an earlier datagram: as the transport does
                log.debug("udp %s: %s", self.name, exc)
                return
        transport.sendto(data, addr)

    def send(self, msg: mavlink.MAVLink_message, *, fault_exempt: bool = False) -> None:
        """Frame and send ``msg``; link faults (plant.faults) act on it unless ``fault_exempt``."""
        if self.transport is None:
            return
        try:
            frame = msg.pack(self.mav)
        except (ValueError, TypeError, struct.error) as exc:  # a bad field must not stop the vehicle
            log.warning("%s: could not send %s: %s", self.name, msg.get_type(), exc)
            return
        self.send_frame(frame, fault_exempt=fault_exempt, what=msg.get_type())

    def send_frame(self, frame: bytes, *, fault_exempt: bool = False, what: str | int = "a frame") -> None:
        """Send a frame packed with this link's ``mav`` at its current sequence number (which this moves on)."""
        if self.transport is None:
            return
        self.mav.seq = (self.mav.seq + 1) % 256  # packing stamps the sequence; moving it on is the sender's job
        self.stats.tx_messages += 1
        shim = self.shim
        try:
            if shim is None or fault_exempt or not shim.dirs["out"].faults:
                self._sendto(frame, self.remote)
            else:
                for data, addr in shim.outbound(frame, self.remote, self.endpoint.vehicle.now_us()):
                    self._sendto(data, addr)
        except OSError as exc:
            log.warning("%s: could not send %s: %s", self.name, what, exc)

    def publish(self, msg_ids: list[int], snap: telemetry.TelemetrySnapshot, suppressed: frozenset[int],
                unhealthy: int) -> None:
        """The streamed messages ``msg_ids`` built from ``snap`` and sent, in order; ``suppressed`` ones are
        skipped (a sensor dropout), ``unhealthy`` health bits cleared in SYS_STATUS."""
        mav, remote, stats, shim = self.mav, self.remote, self.stats, self.shim
        transport, sock = self.transport, self._sock
        framers = telemetry.framers() if telemetry.fast_framing(mav) else {}
        # The usual case straight to the socket, without send_frame's per-frame checks: they are made once here
        # (socket usable, transport idle, no outbound link fault); anything else goes through send_frame.
        direct = (sock is not None and transport is not None and transport is self._sock_transport
                  and not transport.get_write_buffer_size() and (shim is None or not shim.dirs["out"].faults))
        for msg_id in msg_ids:
            if suppressed and msg_id in suppressed:  # a sensor dropout: its messages stop
                continue
            if unhealthy and msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
                msg = telemetry.build(mav, msg_id, snap)
                msg.onboard_control_sensors_health &= ~unhealthy
                self.send(msg)
                continue
            try:
                framer = framers.get(msg_id)
                frame = framer(mav, snap) if framer is not None else telemetry.frame(mav, msg_id, snap)
            except (ValueError, TypeError, struct.error) as exc:  # a bad field must not stop the vehicle
                log.warning("%s: could not send message %d: %s", self.name, msg_id, exc)
                continue
            if frame is None:
                continue
            if direct:
                try:
                    sock.sendto(frame, remote)  # type: ignore[union-attr]
                except OSError:  # full buffer, ICMP error: send_frame's handling, and for the rest of this call
                    direct = False
                else:
                    mav.seq = (mav.seq + 1) % 256  # as send_frame: the sender moves the sequence on
                    stats.tx_messages += 1
                    continue
            self.send_frame(frame, what=msg_id)

    def on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        self.stats.rx_datagrams += 1
        shim = self.shim
        if shim is not None and shim.dirs["in"].faults:
            delivered = shim.inbound(data, addr, self.endpoint.vehicle.now_us())
            if not delivered:  # dropped or held: the lockstep instants its setpoints answer are released anyway
                self.endpoint.setpoints_withheld(data)
            for copy, copy_addr in delivered:
                self.receive(copy, copy_addr)
            return
        self.receive(data, addr)

    def release_due(self, now_us: int) -> None:
        """Datagrams a link fault held back whose plant time has come: delivered in, or sent out."""
        for direction, data, addr in self.shim.due(now_us):
            if direction == "in":
                self.receive(data, addr)
            elif self.transport is not None:
                try:
                    self._sendto(data, addr)
                except OSError as exc:
                    log.debug("%s: could not send a held datagram: %s", self.name, exc)

    def receive(self, data: bytes, addr: tuple[str, int]) -> None:
        """Parse one datagram and hand its messages to the endpoint."""
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises on some malformed input even when robust
            self.stats.rx_bad += 1
            log.debug("%s: unparsable datagram: %s", self.name, exc)
            msgs = []
        if self.mav.buf_len() and not self.stream:
            # A frame never spans datagrams: what is left is a cut frame, which must not swallow the next one.
            self.stats.rx_bad += 1
            self.mav.buf, self.mav.buf_index = bytearray(), 0
            self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                if getattr(msg, "reason", "") != signing.SIGNATURE_REJECTED:  # those are counted by reason
                    self.stats.rx_bad += 1
                continue
            if kind.startswith("UNKNOWN"):
                self.stats.rx_unknown += 1
                continue
            if self.endpoint.source_allowed((msg.get_srcSystem(), msg.get_srcComponent())):
                self.remote = addr  # answer whoever talks to us, as PX4 does (with an allow-list: only them)
            self.stats.rx_messages += 1
            self.stats.rx_by_type[kind] += 1
            try:
                self.endpoint.handle(self, msg)
            except Exception:  # a handler bug must not take the link down; it is logged loudly
                log.exception("%s: error handling %s", self.name, kind)

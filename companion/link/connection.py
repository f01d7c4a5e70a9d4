"""The companion's MAVLink 2 connection: an asyncio face on a pymavlink ``mavutil`` connection.

The connection strings are pymavlink's, those of :data:`URL_FORMS` (``udpin:0.0.0.0:14540``,
``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, ``/dev/ttyACM0,921600``; MAVSDK's
``udp://:14540`` and kin are translated), checked by :func:`check_url` before anything opens: pymavlink takes any
other word for a serial device or a log file to replay. Reading never blocks the event loop: the connection's
file descriptor is watched with ``loop.add_reader`` and drained with pymavlink's non-blocking ``recv_msg`` (a
2 ms poll if there is no fd).
Every decoded message goes to subscribers on the loop thread; garbled bytes, wrong CRCs and unknown ids are
counted in :class:`LinkStats` and never reach (or crash) anyone.

The link watches the autopilot it locked onto for two things the app must react to: heartbeat loss
(``LINK_LOST`` / ``LINK_REGAINED``) and a restarted autopilot (``TIME_RESET``: its ``time_boot_ms`` stepped
back by more than a second, or stepped back at all across a heartbeat gap).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import re
import socket
import struct
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from flightcore import signing
from flightcore.px4 import COMPANION_COMPID

log = logging.getLogger(__name__)

DEFAULT_URL = "udpin:127.0.0.1:14540"  # loopback unless told otherwise (a vehicle link: udpin:0.0.0.0:14540)
ALL_MESSAGES = "*"

# SET_ATTITUDE_TARGET: body roll, pitch and yaw rates ignored (attitude + thrust only).
IGNORE_BODY_RATES = (
    mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)
# SET_POSITION_TARGET_LOCAL_NED: velocity and yaw only (position, acceleration and yaw rate ignored), as PX4's
# offboard velocity control and ArduCopter's GUIDED velocity targets take them.
VELOCITY_YAW_ONLY = (
    mavlink2.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_Z_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
_TIME_BACKSTEP_S = 1.0  # time_boot_ms going back by more than this is a new boot, not a reordered packet
_REBOOT_GAP_S = 1.5  # heartbeat silence after which any step back in time_boot_ms means a new boot
_MAX_MSGS_PER_WAKEUP = 256  # then yield to the loop, so a flood cannot starve the controller
_POLL_S = 0.002  # connections without a file descriptor
_TCP_RECONNECT_S = 1.0
_MAX_EMPTY_WAKEUPS = 200  # consecutive readable-but-empty wakeups that mean the stream hit EOF
_Q_UNIT_TOL = 1e-3
_NOT_AUTOPILOT_TYPES = frozenset(
    {
        mavlink2.MAV_TYPE_GCS,
        mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
        mavlink2.MAV_TYPE_GIMBAL,
        mavlink2.MAV_TYPE_ADSB,
        mavlink2.MAV_TYPE_CAMERA,
        mavlink2.MAV_TYPE_ANTENNA_TRACKER,
    }
)
# MAV_PARAM_TYPE -> struct format of the value when an autopilot (PX4) packs integers bytewise in the float.
_BYTEWISE_FORMATS = {
    mavlink2.MAV_PARAM_TYPE_UINT8: "<B",
    mavlink2.MAV_PARAM_TYPE_INT8: "<b",
    mavlink2.MAV_PARAM_TYPE_UINT16: "<H",
    mavlink2.MAV_PARAM_TYPE_INT16: "<h",
    mavlink2.MAV_PARAM_TYPE_UINT32: "<I",
    mavlink2.MAV_PARAM_TYPE_INT32: "<i",
}


class LinkError(RuntimeError):
    """The link cannot do what was asked (not open, no autopilot yet, bad connection string)."""


URL_FORMS = ("udpin:HOST:PORT (listen), udpout:HOST:PORT (send to), tcp:HOST:PORT (connect), "
             "tcpin:HOST:PORT (accept), a serial device DEVICE[,BAUD] (/dev/ttyACM0,921600), or MAVSDK's "
             "udpin://HOST:PORT, udp://[HOST]:PORT, udpout://, tcpout://, tcpin://, "
             "serial://DEVICE[:BAUD]")
_NET_PREFIXES = {"udpin": 0, "udpout": 1, "tcp": 1, "tcpin": 0}  # -> the lowest port (0: the OS picks one)
# Other spellings of the same connections: pymavlink's "udp:" listens; MAVSDK's URLs (udp:// with an empty host
# listens on every interface, as `mavsdk_server` and PX4's docs write it)
_SCHEME_ALIASES = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpout": "tcp",
                   "tcpin": "tcpin"}
_HOST = re.compile(r"[A-Za-z0-9._-]+")
_SERIAL = re.compile(r"(?P<device>/[^,]+|COM[0-9]+)(?:,(?P<baud>[0-9]+))?")
_MAVSDK_SERIAL = re.compile(r"serial://(?P<device>/[^:]+|COM[0-9]+)(?::(?P<baud>[0-9]+))?")


def _canonical(url: str) -> str:
    """pymavlink's spelling of a MAVSDK-style or aliased URL (``udp://:14540`` -> ``udpin:0.0.0.0:14540``);
    anything else as it is."""
    serial = _MAVSDK_SERIAL.fullmatch(url)
    if serial is not None:
        return serial["device"] + (f",{serial['baud']}" if serial["baud"] else "")
    scheme, sep, rest = url.partition("://")
    if not sep:
        scheme, sep, rest = url.partition(":")
        if scheme != "udp":
            return url
    if scheme not in _SCHEME_ALIASES:
        return url
    canonical = _SCHEME_ALIASES[scheme]
    host, colon, port = rest.rpartition(":")
    if colon and host == "" and canonical in ("udpin", "tcpin"):
        host = "0.0.0.0"  # MAVSDK's udp://:14540: every interface
    return f"{canonical}:{host}{colon}{port}"


def check_url(url: str) -> str:
    """pymavlink's connection string for ``url`` (one of :data:`URL_FORMS`; MAVSDK's spellings translated);
    ValueError saying what is wrong and the forms otherwise. Syntax only: whether anyone answers is known once
    the link is open."""
    if not isinstance(url, str) or not url.strip():
        raise ValueError(f"expected a MAVLink connection string: {URL_FORMS}")
    canonical = _canonical(url)
    scheme, sep, rest = canonical.partition(":")
    if sep and scheme in _NET_PREFIXES:
        host, sep, port_text = rest.rpartition(":")
        if not sep or not _HOST.fullmatch(host) or not port_text.isdigit():
            raise ValueError(f"{url!r}: expected {scheme}:HOST:PORT, e.g. {scheme}:127.0.0.1:14540")
        lowest = _NET_PREFIXES[scheme]
        if not lowest <= int(port_text) <= 65535:
            raise ValueError(f"{url!r}: the port must be {lowest}..65535")
        return canonical
    serial = _SERIAL.fullmatch(canonical)
    if serial is not None:
        if serial["baud"] is not None and int(serial["baud"]) <= 0:
            raise ValueError(f"{url!r}: the baud rate must be > 0")
        return canonical
    raise ValueError(f"{url!r} is not a MAVLink connection string; accepted: {URL_FORMS}")


class CommandTimeoutError(TimeoutError):
    """No COMMAND_ACK (or PARAM_VALUE) came back after every retry."""


class LinkEventKind(StrEnum):
    LINK_LOST = "link_lost"
    LINK_REGAINED = "link_regained"
    TIME_RESET = "time_reset"


@dataclass(frozen=True, slots=True)
class LinkEvent:
    kind: LinkEventKind
    t_mono_s: float  # time.monotonic() on the companion when detected
    detail: str


@dataclass(slots=True)
class LinkStats:
    """Counters since open. ``rx_messages`` counts every framed message (``rx_unknown`` of them had an id our
    dialect does not know); ``rx_bad`` counts rejected chunks (bad CRC, bad prefix, bad length, bad
    signature); ``rx_errors`` exceptions from the transport itself."""

    rx_messages: int = 0
    rx_bad: int = 0
    rx_unknown: int = 0
    rx_errors: int = 0
    tx_messages: int = 0
    callback_errors: int = 0
    rx_by_type: Counter[str] = field(default_factory=Counter)
    rx_bad_reasons: Counter[str] = field(default_factory=Counter)


@dataclass(frozen=True, slots=True)
class AutopilotInfo:
    """What the autopilot's last HEARTBEAT said; field names follow HEARTBEAT so profiles take either."""

    system_id: int
    component_id: int
    autopilot: int  # MAV_AUTOPILOT
    type: int  # MAV_TYPE
    base_mode: int
    custom_mode: int
    system_status: int
    mavlink_version: int

    @classmethod
    def from_heartbeat(cls, msg: Any) -> AutopilotInfo:
        return cls(
            system_id=msg.get_srcSystem(),
            component_id=msg.get_srcComponent(),
            autopilot=msg.autopilot,
            type=msg.type,
            base_mode=msg.base_mode,
            custom_mode=msg.custom_mode,
            system_status=msg.system_status,
            mavlink_version=msg.mavlink_version,
        )


def is_autopilot_heartbeat(msg: Any) -> bool:
    """A HEARTBEAT from a flight controller, not from a GCS, another companion, a gimbal or a camera."""
    return (
        msg.get_type() == "HEARTBEAT"
        and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID
        and msg.type not in _NOT_AUTOPILOT_TYPES
        and msg.get_srcComponent() != mavlink2.MAV_COMP_ID_GIMBAL
    )


def encode_param_value(value: float, param_type: int, *, bytewise: bool) -> float:
    """The float that goes in PARAM_SET.param_value: PX4 packs integer types bytewise, ArduPilot casts."""
    if not math.isfinite(value):
        raise ValueError(f"param value must be finite, got {value!r}")
    if param_type in (mavlink2.MAV_PARAM_TYPE_REAL32, mavlink2.MAV_PARAM_TYPE_REAL64):
        return float(value)
    fmt = _BYTEWISE_FORMATS.get(param_type)
    if fmt is None:
        raise ValueError(f"param_type {param_type} is not settable over PARAM_SET")
    if value != int(value):
        raise ValueError(f"param value {value!r} is not an integer but param_type {param_type} is")
    if not bytewise:
        return float(value)
    try:
        raw = struct.pack(fmt, int(value))
    except struct.error as exc:
        raise ValueError(f"param value {value!r} out of range for param_type {param_type}") from exc
    return struct.unpack("<f", raw.ljust(4, b"\0"))[0]


def decode_param_value(wire_value: float, param_type: int, *, bytewise: bool) -> float:
    """Inverse of :func:`encode_param_value` for PARAM_VALUE.param_value."""
    fmt = _BYTEWISE_FORMATS.get(param_type)
    if fmt is None or not bytewise:
        return float(wire_value)
    raw = struct.pack("<f", wire_value)
    return float(struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0])


def _param_id_bytes(name: str) -> bytes:
    try:
        raw = name.encode("ascii")
    except UnicodeEncodeError as exc:
        raise ValueError(f"param name {name!r} must be ASCII") from exc
    if not 0 < len(raw) <= 16:
        raise ValueError(f"param name {name!r} must be 1..16 characters")
    return raw


class _Inbox:
    """Messages a callback collected, awaited with a timeout; fails with LinkError when the link closes."""

    def __init__(self, pending: set[asyncio.Future[Any]]) -> None:
        self._items: deque[Any] = deque()
        self._waiter: asyncio.Future[None] | None = None
        self._pending = pending

    def put(self, msg: Any) -> None:
        self._items.append(msg)
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def get(self, timeout_s: float) -> Any | None:
        if not self._items:
            self._waiter = asyncio.get_running_loop().create_future()
            self._pending.add(self._waiter)
            try:
                await asyncio.wait_for(self._waiter, timeout_s)
            except TimeoutError:
                return None
            finally:
                self._pending.discard(self._waiter)
                self._waiter = None
        return self._items.popleft()


class MavlinkLink:
    """One MAVLink 2 connection to one autopilot.

    ``async with MavlinkLink("udpin:0.0.0.0:14540") as link: info = await link.wait_heartbeat(10.0)``.
    The link locks onto the first autopilot HEARTBEAT it hears (or only ``target_system`` if given) and
    addresses commands, parameters and setpoints to it.
    """

    def __init__(
        self,
        url: str = DEFAULT_URL,
        source_system: int = 1,
        source_component: int = COMPANION_COMPID,
        *,
        signing_key: bytes | None = None,
        target_system: int | None = None,
        heartbeat_timeout_s: float = 3.0,
        heartbeat_period_s: float = 1.0,
    ) -> None:
        if not isinstance(url, str) or not url:
            raise ValueError(f"url must be a pymavlink connection string, got {url!r}")
        for name, value in (("source_system", source_system), ("source_component", source_component)):
            if not (isinstance(value, int) and 1 <= value <= 255):
                raise ValueError(f"{name} must be an integer 1..255, got {value!r}")
        if signing_key is not None and (not isinstance(signing_key, bytes) or len(signing_key) != 32):
            raise ValueError("signing_key must be 32 bytes (MAVLink 2 signing secret)")
        if not (math.isfinite(heartbeat_timeout_s) and heartbeat_timeout_s > 0.0):
            raise ValueError(f"heartbeat_timeout_s must be > 0, got {heartbeat_timeout_s!r}")
        if not (math.isfinite(heartbeat_period_s) and heartbeat_period_s > 0.0):
            raise ValueError(f"heartbeat_period_s must be > 0, got {heartbeat_period_s!r}")
        self.url = url
        self.source_system = source_system
        self.source_component = source_component
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.heartbeat_period_s = float(heartbeat_period_s)
        self._signing_key = signing_key
        self._want_system = target_system
        self.stats = LinkStats()
        self.events: deque[LinkEvent] = deque(maxlen=1000)
        self._conn: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._reader_fd: int | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._subscribers: dict[str, list[Callable[[Any], None]]] = {}
        self._event_callbacks: list[Callable[[LinkEvent], None]] = []
        self._pending: set[asyncio.Future[Any]] = set()
        self._command_locks: dict[int, asyncio.Lock] = {}
        self._param_lock: asyncio.Lock | None = None
        self._drain_scheduled = False
        self._polling = False
        self._empty_wakeups = 0
        self._info: AutopilotInfo | None = None
        self._last_hb_mono: float | None = None
        self._beat_next_s: float | None = None  # set once the caller beats on its own clock (beat_at)
        self._link_lost = False
        self._last_boot_ms: dict[str, int] = {}
        self._check_after_gap: set[str] = set()

    # ------------------------------------------------------------------ lifecycle
    async def open(self) -> None:
        """Open the connection (TCP connects may block, so in a worker thread) and start reading."""
        if self._conn is not None:
            raise LinkError(f"link {self.url!r} is already open")
        try:
            connect_to = check_url(self.url)
        except ValueError as exc:
            raise LinkError(f"cannot open MAVLink connection: {exc}") from None
        self._loop = asyncio.get_running_loop()
        try:
            conn = await asyncio.to_thread(
                mavutil.mavlink_connection,
                connect_to,
                source_system=self.source_system,
                source_component=self.source_component,
            )
        except Exception as exc:
            raise LinkError(f"cannot open MAVLink connection {self.url!r}: {exc}") from exc
        if not isinstance(conn, mavutil.mavfile) or isinstance(conn, mavutil.mavlogfile):
            with contextlib.suppress(Exception):
                conn.close()
            raise LinkError(f"{self.url!r} is a log file, not a live MAVLink link")
        # Speak MAVLink 2 from the first byte, whatever pymavlink's process-wide dialect is, and never let
        # pymavlink swap this parser for another on the first received byte.
        # With signing, a guarded parser: pymavlink alone stores a stream's timestamp before checking the
        # signature, so one forged frame with a huge timestamp would make every genuine frame look replayed.
        parser = signing.guarded(mavlink2.MAVLink) if self._signing_key is not None else mavlink2.MAVLink
        conn.mav = parser(conn, srcSystem=self.source_system, srcComponent=self.source_component)
        conn.mav.robust_parsing = True
        conn.robust_parsing = True
        conn.WIRE_PROTOCOL_VERSION = "2.0"
        conn.first_byte = False
        conn.mav.set_send_callback(self._on_sent)
        if self._signing_key is not None:
            signing.enable_signing(conn.mav, self._signing_key,
                                   on_reject=lambda reason: self.stats.rx_bad_reasons.update([reason]))
        self._conn = conn
        self._param_lock = asyncio.Lock()
        self._info, self._last_hb_mono, self._link_lost = None, None, False  # rediscover after a reopen
        self._last_boot_ms.clear()
        self._check_after_gap.clear()
        self._polling = False
        self._empty_wakeups = 0
        self._watch_fd()
        if self._reader_fd is None:
            self._start_polling()
        self._tasks.append(asyncio.create_task(self._heartbeat_task(), name="mavlink-heartbeat"))

    async def close(self) -> None:
        conn, self._conn = self._conn, None
        if conn is None:
            return
        self._unwatch_fd()
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks.clear()
        for fut in list(self._pending):
            if not fut.done():
                fut.set_exception(LinkError(f"link {self.url!r} closed"))
        self._pending.clear()
        with contextlib.suppress(Exception):
            conn.close()

    async def __aenter__(self) -> MavlinkLink:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @property
    def is_open(self) -> bool:
        return self._conn is not None

    @property
    def local_address(self) -> tuple[str, int] | None:
        """(host, port) our socket is bound to, for UDP/TCP links (tests bind port 0 and read it here)."""
        sock = getattr(self._conn, "port", None)
        try:
            return sock.getsockname()[:2]  # type: ignore[union-attr]
        except Exception:
            return None

    # ------------------------------------------------------------------ reading
    def _watch_fd(self) -> None:
        fd = getattr(self._conn, "fd", None)
        if fd == self._reader_fd:
            return
        self._unwatch_fd()
        if fd is not None and self._loop is not None:
            self._loop.add_reader(fd, self._drain)
            self._reader_fd = fd

    def _unwatch_fd(self) -> None:
        if self._reader_fd is not None and self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._reader_fd)
        self._reader_fd = None

    async def _poll_reader(self) -> None:
        while self._conn is not None and self._polling:
            self._drain()
            await asyncio.sleep(_POLL_S)

    def _drain(self) -> None:
        self._drain_scheduled = False
        conn = self._conn
        if conn is None:
            return
        if self._stream_closed(conn):
            return
        got = 0
        for _ in range(_MAX_MSGS_PER_WAKEUP):
            try:
                msg = conn.recv_msg()
            except Exception as exc:  # a transport or parser fault must not kill the reader
                self.stats.rx_errors += 1
                log.warning("MAVLink receive error on %s: %s", self.url, exc)
                break
            if msg is None:
                break
            got += 1
            self._handle(msg)
            if self._conn is None:
                return
        else:
            # pymavlink may still hold whole frames in its buffer with nothing left on the socket.
            if not self._drain_scheduled and self._loop is not None:
                self._drain_scheduled = True
                self._loop.call_soon(self._drain)
        if self._polling:
            if got and getattr(conn, "fd", None) is not None and self._loop is not None:
                self._polling = False  # data flows again (UDP peer back): event-driven once more
                self._empty_wakeups = 0
                self._watch_fd()
            return
        self._empty_wakeups = 0 if got else self._empty_wakeups + 1
        if self._empty_wakeups >= _MAX_EMPTY_WAKEUPS:
            # Readable yet nothing to read, again and again: a stream at EOF (TCP peer gone). Poll instead of
            # spinning the loop; the heartbeat monitor reports the loss.
            log.warning("MAVLink link %s: descriptor readable but empty, polling from now on", self.url)
            self._unwatch_fd()
            self._start_polling()
            return
        self._watch_fd()  # tcpin / reconnecting links change fd

    def _stream_closed(self, conn: Any) -> bool:
        """TCP peer hung up: pymavlink would report EOF on every read, so handle it here instead. A client
        link reconnects in the background; a ``tcpin`` link goes back to listening."""
        if not isinstance(conn, mavutil.mavtcp | mavutil.mavtcpin) or getattr(conn, "port", None) is None:
            return False
        try:
            if conn.port.recv(1, socket.MSG_PEEK) != b"":
                return False
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            pass
        log.warning("MAVLink link %s: TCP peer closed the connection", self.url)
        self.stats.rx_errors += 1
        self._unwatch_fd()
        with contextlib.suppress(OSError):
            conn.port.close()
        conn.mav.buf = bytearray()
        conn.mav.buf_index = 0
        if isinstance(conn, mavutil.mavtcpin):
            conn.port = None
            conn.fd = conn.listen.fileno()
            self._watch_fd()
        else:
            conn.fd = None
            self._tasks.append(asyncio.create_task(self._reconnect_tcp(conn), name="mavlink-reconnect"))
        return True

    async def _reconnect_tcp(self, conn: Any) -> None:
        conn.retries = 0  # one connect() per call: the wait between tries is ours, not a blocking sleep
        while self._conn is conn:
            try:
                await asyncio.to_thread(conn.do_connect)
            except OSError:
                await asyncio.sleep(_TCP_RECONNECT_S)
                continue
            conn.fd = conn.port.fileno()
            log.info("MAVLink link %s: TCP reconnected", self.url)
            self._watch_fd()
            return

    def _start_polling(self) -> None:
        self._polling = True
        self._tasks.append(asyncio.create_task(self._poll_reader(), name="mavlink-poll"))

    def _handle(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.stats.rx_bad += 1
            self.stats.rx_bad_reasons[str(getattr(msg, "reason", "?")).split(" ")[0]] += 1
            return
        self.stats.rx_messages += 1
        self.stats.rx_by_type[mtype] += 1
        if mtype.startswith("UNKNOWN_"):
            self.stats.rx_unknown += 1
            return
        try:
            self._track(msg, mtype)
        except Exception as exc:  # a malformed field must not kill the reader either
            self.stats.rx_errors += 1
            log.warning("cannot track %s: %s", mtype, exc)
        self._dispatch(mtype, msg)

    def _dispatch(self, mtype: str, msg: Any) -> None:
        for key in (mtype, ALL_MESSAGES):
            for callback in tuple(self._subscribers.get(key, ())):
                try:
                    callback(msg)
                except Exception:
                    self.stats.callback_errors += 1
                    log.exception("subscriber of %s raised", key)

    def subscribe(self, msg_type: str, callback: Callable[[Any], None]) -> Callable[[], None]:
        """Call ``callback(msg)`` on the loop thread for each ``msg_type`` message (``"*"``: all)."""
        callbacks = self._subscribers.setdefault(msg_type, [])
        callbacks.append(callback)

        def unsubscribe() -> None:
            with contextlib.suppress(ValueError):
                callbacks.remove(callback)

        return unsubscribe

    async def recv_match(
        self,
        msg_type: str | Iterable[str],
        condition: Callable[[Any], bool] | None = None,
        timeout_s: float = 1.0,
    ) -> Any | None:
        """The next message of that type (for which ``condition`` holds), or None after ``timeout_s``."""
        self._require_open()
        types = [msg_type] if isinstance(msg_type, str) else list(msg_type)
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()

        def on_msg(msg: Any) -> None:
            if not fut.done() and (condition is None or condition(msg)):
                fut.set_result(msg)

        unsubs = [self.subscribe(t, on_msg) for t in types]
        self._pending.add(fut)
        try:
            return await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            return None
        finally:
            self._pending.discard(fut)
            for unsub in unsubs:
                unsub()

    # ------------------------------------------------------------------ autopilot tracking
    def _from_target(self, msg: Any) -> bool:
        info = self._info
        return (
            info is not None
            and msg.get_srcSystem() == info.system_id
            and msg.get_srcComponent() == info.component_id
        )

    def _track(self, msg: Any, mtype: str) -> None:
        now = time.monotonic()
        if (
            mtype == "HEARTBEAT"
            and self._info is None
            and is_autopilot_heartbeat(msg)
            and (self._want_system is None or msg.get_srcSystem() == self._want_system)
        ):
            self._info = AutopilotInfo.from_heartbeat(msg)
            self._last_hb_mono = now
            log.info("locked onto autopilot %s on %s", self._info, self.url)
            return
        if not self._from_target(msg):
            return
        if mtype == "HEARTBEAT":
            gap_s = now - self._last_hb_mono if self._last_hb_mono is not None else 0.0
            if self._link_lost:
                self._link_lost = False
                self._emit(LinkEventKind.LINK_REGAINED, f"heartbeat back after {gap_s:.1f} s")
            if gap_s > _REBOOT_GAP_S:
                self._check_after_gap = set(self._last_boot_ms)
            self._last_hb_mono = now
            self._info = AutopilotInfo.from_heartbeat(msg)
            return
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is None:
            return
        last_ms = self._last_boot_ms.get(mtype)
        after_gap = mtype in self._check_after_gap
        self._check_after_gap.discard(mtype)
        if last_ms is not None and (
            boot_ms < last_ms - _TIME_BACKSTEP_S * 1000.0 or (after_gap and boot_ms < last_ms)
        ):
            self._last_boot_ms.clear()
            self._check_after_gap.clear()
            self._emit(
                LinkEventKind.TIME_RESET,
                f"{mtype}.time_boot_ms went from {last_ms} to {boot_ms}: the autopilot restarted",
            )
            last_ms = None
        # high-water mark: a reordered packet must not lower the reference
        self._last_boot_ms[mtype] = boot_ms if last_ms is None else max(last_ms, boot_ms)

    def _emit(self, kind: LinkEventKind, detail: str) -> None:
        event = LinkEvent(kind, time.monotonic(), detail)
        self.events.append(event)
        log.warning("link %s: %s (%s)", self.url, kind.value, detail)
        for callback in tuple(self._event_callbacks):
            try:
                callback(event)
            except Exception:
                self.stats.callback_errors += 1
                log.exception("link event callback raised")

    def on_event(self, callback: Callable[[LinkEvent], None]) -> Callable[[], None]:
        """Call ``callback(event)`` on the loop thread for every :class:`LinkEvent`."""
        self._event_callbacks.append(callback)

        def unsubscribe() -> None:
            with contextlib.suppress(ValueError):
                self._event_callbacks.remove(callback)

        return unsubscribe

    @property
    def autopilot(self) -> AutopilotInfo | None:
        """The locked-on autopilot as of its last HEARTBEAT (None before the first)."""
        return self._info

    @property
    def last_heartbeat_age_s(self) -> float:
        return math.inf if self._last_hb_mono is None else time.monotonic() - self._last_hb_mono

    @property
    def link_lost(self) -> bool:
        return self._link_lost

    async def wait_heartbeat(self, timeout_s: float = 10.0) -> AutopilotInfo:
        """The autopilot's next HEARTBEAT (GCS, companions, gimbals ignored); locks the link onto it."""
        self._require_open()
        if self._info is not None and self.last_heartbeat_age_s < self.heartbeat_period_s:
            return self._info

        def wanted(msg: Any) -> bool:
            if self._info is not None:
                return self._from_target(msg)
            return is_autopilot_heartbeat(msg) and (
                self._want_system is None or msg.get_srcSystem() == self._want_system
            )

        msg = await self.recv_match("HEARTBEAT", wanted, timeout_s)
        if msg is None or self._info is None:
            raise TimeoutError(f"no autopilot HEARTBEAT on {self.url!r} within {timeout_s} s")
        return self._info

    def _require_open(self) -> Any:
        if self._conn is None:
            raise LinkError(f"link {self.url!r} is not open")
        return self._conn

    def _require_target(self) -> AutopilotInfo:
        self._require_open()
        if self._info is None:
            raise LinkError(f"no autopilot heard on {self.url!r} yet: await wait_heartbeat() first")
        return self._info

    # ------------------------------------------------------------------ sending
    def _on_sent(self, _msg: Any) -> None:
        self.stats.tx_messages += 1

    async def _heartbeat_task(self) -> None:
        next_hb = 0.0
        while self._conn is not None:
            now = time.monotonic()
            if self._beat_next_s is None and now >= next_hb:
                with contextlib.suppress(Exception):
                    self.send_heartbeat()
                next_hb = now + self.heartbeat_period_s
            if (
                self._info is not None
                and not self._link_lost
                and self.last_heartbeat_age_s > self.heartbeat_timeout_s
            ):
                self._link_lost = True
                self._emit(LinkEventKind.LINK_LOST, f"no heartbeat for {self.last_heartbeat_age_s:.1f} s")
            await asyncio.sleep(min(0.05, self.heartbeat_timeout_s / 10.0, self.heartbeat_period_s))

    def beat_at(self, now_s: float) -> None:
        """Heartbeats on the caller's clock from now on (lockstep: sim time, sent inside a tick), so that what
        reaches the autopilot, and which datagram a seeded link fault drops, does not depend on the wall clock."""
        if self._beat_next_s is None or now_s >= self._beat_next_s:
            with contextlib.suppress(Exception):
                self.send_heartbeat()
            self._beat_next_s = now_s + self.heartbeat_period_s

    def send_heartbeat(self) -> None:
        """We are an onboard controller, not an autopilot: PX4 / ArduPilot route and show us as such."""
        self._require_open().mav.heartbeat_send(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink2.MAV_AUTOPILOT_INVALID,
            0,
            0,
            mavlink2.MAV_STATE_ACTIVE,
        )

    def send_attitude_target(
        self,
        time_boot_ms: int,
        q_frd_ned: np.ndarray,
        thrust_norm: float,
        type_mask: int = IGNORE_BODY_RATES,
    ) -> None:
        """SET_ATTITUDE_TARGET: body FRD -> local NED quaternion [w, x, y, z] and normalised thrust in [0, 1].

        Refuses (ValueError) anything that is not a finite unit quaternion and a finite thrust in range:
        a NaN must never reach the autopilot.
        """
        info = self._require_target()
        q = np.asarray(q_frd_ned, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q_frd_ned must be 4 finite numbers [w, x, y, z], got {q_frd_ned!r}")
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > _Q_UNIT_TOL:
            raise ValueError(f"q_frd_ned must be a unit quaternion, |q| = {norm:.6f}")
        thrust = float(thrust_norm)
        if not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
            raise ValueError(f"thrust_norm must be finite and in [0, 1], got {thrust_norm!r}")
        stamp = int(time_boot_ms)
        if not 0 <= stamp < 2**32:
            raise ValueError(f"time_boot_ms must fit uint32, got {time_boot_ms!r}")
        q = q / norm
        self._require_open().mav.set_attitude_target_send(
            stamp,
            info.system_id,
            info.component_id,
            int(type_mask),
            [float(c) for c in q],
            0.0,
            0.0,
            0.0,
            thrust,
        )

    def send_velocity_target(self, time_boot_ms: int, vel_ned_mps: np.ndarray, yaw_ned_rad: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED with velocity (m/s, NED) and yaw (rad, NED) only.

        Refuses (ValueError) a velocity that is not 3 finite numbers or a yaw that is not finite."""
        info = self._require_target()
        vel = np.asarray(vel_ned_mps, dtype=float)
        if vel.shape != (3,) or not np.all(np.isfinite(vel)):
            raise ValueError(f"vel_ned_mps must be 3 finite numbers, got {vel_ned_mps!r}")
        yaw = float(yaw_ned_rad)
        if not math.isfinite(yaw):
            raise ValueError(f"yaw_ned_rad must be finite, got {yaw_ned_rad!r}")
        stamp = int(time_boot_ms)
        if not 0 <= stamp < 2**32:
            raise ValueError(f"time_boot_ms must fit uint32, got {time_boot_ms!r}")
        self._require_open().mav.set_position_target_local_ned_send(
            stamp, info.system_id, info.component_id, mavlink2.MAV_FRAME_LOCAL_NED, VELOCITY_YAW_ONLY,
            0.0, 0.0, 0.0, float(vel[0]), float(vel[1]), float(vel[2]), 0.0, 0.0, 0.0, yaw, 0.0,
        )

    async def command_long(
        self,
        command: int,
        params: Sequence[float],
        *,
        timeout_s: float = 1.0,
        retries: int = 3,
        in_progress_timeout_s: float = 10.0,
    ) -> int:
        """COMMAND_LONG to the autopilot; the MAV_RESULT of its COMMAND_ACK.

        As MAVSDK: resend after each ``timeout_s`` with ``confirmation`` incremented, up to ``retries``
        times; after an IN_PROGRESS ack stop resending and wait (up to ``in_progress_timeout_s`` per update)
        for the final result. Raises :class:`CommandTimeoutError` if nothing ever comes back.
        """
        info = self._require_target()
        values = [float(p) for p in params]
        if len(values) != 7:
            raise ValueError(f"command_long needs 7 params, got {len(values)}")
        lock = self._command_locks.setdefault(int(command), asyncio.Lock())
        async with lock:
            acks = self._inbox()

            def on_ack(msg: Any) -> None:
                if (
                    msg.command == command
                    and self._from_target(msg)
                    and getattr(msg, "target_system", 0) in (0, self.source_system)
                    and getattr(msg, "target_component", 0) in (0, self.source_component)
                ):
                    acks.put(msg)

            unsub = self.subscribe("COMMAND_ACK", on_ack)
            try:
                for confirmation in range(max(0, retries) + 1):
                    self._require_open().mav.command_long_send(
                        info.system_id, info.component_id, int(command), min(confirmation, 255), *values
                    )
                    ack = await acks.get(timeout_s)
                    if ack is None:
                        log.info("no ack for command %d (try %d)", command, confirmation + 1)
                        continue
                    while ack is not None and ack.result == mavlink2.MAV_RESULT_IN_PROGRESS:
                        ack = await acks.get(in_progress_timeout_s)
                    if ack is None:
                        raise CommandTimeoutError(
                            f"command {command} was IN_PROGRESS, then silent for {in_progress_timeout_s} s"
                        )
                    return int(ack.result)
            finally:
                unsub()
        raise CommandTimeoutError(f"no COMMAND_ACK for command {command} after {retries + 1} tries")

    def _inbox(self) -> _Inbox:
        return _Inbox(self._pending)

    async def set_message_interval(self, msg_id: int, rate_hz: float, **kwargs: Any) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL; ``rate_hz`` 0 stops the stream."""
        if not (math.isfinite(rate_hz) and rate_hz >= 0.0):
            raise ValueError(f"rate_hz must be finite and >= 0, got {rate_hz!r}")
        interval_us = -1.0 if rate_hz == 0.0 else 1e6 / rate_hz
        return await self.command_long(
            mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, [float(msg_id), interval_us, 0, 0, 0, 0, 0], **kwargs
        )

    def _bytewise(self, bytewise: bool | None) -> bool:
        if bytewise is not None:
            return bytewise
        info = self._require_target()
        return info.autopilot == mavlink2.MAV_AUTOPILOT_PX4

    async def _param_exchange(
        self, name: str, send: Callable[[], None], timeout_s: float, retries: int
    ) -> Any:
        values = self._inbox()

        def on_value(msg: Any) -> None:
            if msg.param_id == name and self._from_target(msg):
                values.put(msg)

        assert self._param_lock is not None
        async with self._param_lock:
            unsub = self.subscribe("PARAM_VALUE", on_value)
            try:
                for _ in range(max(0, retries) + 1):
                    send()
                    msg = await values.get(timeout_s)
                    if msg is not None:
                        return msg
            finally:
                unsub()
        raise CommandTimeoutError(f"no PARAM_VALUE for {name!r} after {retries + 1} tries")

    async def param_set(
        self,
        name: str,
        value: float,
        param_type: int,
        *,
        bytewise: bool | None = None,
        timeout_s: float = 1.0,
        retries: int = 3,
    ) -> float:
        """PARAM_SET and the value the autopilot echoes back (which may differ if it clamped or refused).

        ``bytewise`` (None: from HEARTBEAT.autopilot, True for PX4) packs integer types in the float's bytes.
        """
        info = self._require_target()
        raw_id = _param_id_bytes(name)
        wise = self._bytewise(bytewise)
        wire = encode_param_value(float(value), int(param_type), bytewise=wise)
        mav = self._require_open().mav
        msg = await self._param_exchange(
            name,
            lambda: mav.param_set_send(info.system_id, info.component_id, raw_id, wire, int(param_type)),
            timeout_s,
            retries,
        )
        return decode_param_value(msg.param_value, msg.param_type, bytewise=wise)

    async def param_get(
        self, name: str, *, bytewise: bool | None = None, timeout_s: float = 1.0, retries: int = 3
    ) -> float:
        info = self._require_target()
        raw_id = _param_id_bytes(name)
        wise = self._bytewise(bytewise)
        mav = self._require_open().mav
        msg = await self._param_exchange(
            name,
            lambda: mav.param_request_read_send(info.system_id, info.component_id, raw_id, -1),
            timeout_s,
            retries,
        )
        return decode_param_value(msg.param_value, msg.param_type, bytewise=wise)

    def send_message(self, msg: Any) -> None:
        """Any other pymavlink message object, for what this class has no helper for."""
        self._require_open().mav.send(msg)

    @property
    def mav(self) -> Any:
        """pymavlink's MAVLink object (encoders / constants) of the open connection."""
        return self._require_open().mav

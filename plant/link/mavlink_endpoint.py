"""The plant's MAVLink 2 endpoint, laid out like a PX4 SITL instance.

PX4 SITL sends from local UDP ports to 14540 (offboard API) and 14550 (ground station) on loopback and answers
whoever last wrote to it; we do the same. Protocol-level services (streams, message requests, parameters,
mission list, timesync, acknowledgements and their retries) live here; what a command *means* is the flight
stack's business, reached through :class:`VehicleServices`.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
from collections.abc import Callable, Iterable
from typing import Any, ClassVar, Protocol

from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4
from plant.faults.link import lockstep_stamps_ms
from plant.link import telemetry
from plant.link.streams import GCS_RATES_HZ, ONBOARD_RATES_HZ
from plant.link.tcp_server import TcpServerLink
from plant.link.udp_link import UdpLink

log = logging.getLogger(__name__)

# A retry (the same command with the same parameters from the same source, confirmation > 0) within this window
# gets the first answer again, not a second execution.
ACK_CACHE_S = 2.0
_ACK_CACHE_PRUNE = 256  # above this many remembered answers, the expired ones are forgotten
# Requests whose answer is a message (and the interval settings, harmless to repeat) run again on a retry: the
# client retries because the answer did not arrive, and an ACK without the message it asked for helps nobody.
_RUN_AGAIN_ON_RETRY = frozenset({
    mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION,
})
_FINITE_PARAMS = {  # how many leading parameters a command needs finite
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: 2,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: 1,
    mavlink.MAV_CMD_REQUEST_MESSAGE: 1,
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: 1,
    mavlink.MAV_CMD_DO_SET_MODE: 2,
}
UNIT_QUAT_TOL = 1e-2
STATUSTEXT_LEN = 50  # bytes of text per STATUSTEXT; longer texts go in chunks (id, chunk_seq)
# SET_ATTITUDE_TARGET type_mask bits (docs/architecture.md, "SET_ATTITUDE_TARGET"). THRUST_BODY_SET and the
# thrust_body extension field are gone from pymavlink's common dialect; PX4 (v1.12 on) still reads them.
ROLL_RATE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE  # 1
PITCH_RATE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE  # 2
YAW_RATE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE  # 4
THRUST_BODY_SET = 32
THROTTLE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE  # 64
ATTITUDE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE  # 128
_SET_ATTITUDE_TARGET_BASE_LEN = 39  # payload bytes before the thrust_body extension (float[3])
_MESSAGE_ID_COMMANDS = {  # commands whose param1 is a message id: its largest value (MESSAGE_INTERVAL has 16 bits)
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: 2**24 - 1,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: 2**16 - 1,
    mavlink.MAV_CMD_REQUEST_MESSAGE: 2**24 - 1,
}
# What changes the vehicle: with an allow-list only its sources are obeyed (reads, timesync stay open to all).
CONTROL_MESSAGES = frozenset({
    "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_SET",
    "MISSION_CLEAR_ALL",
})


class VehicleServices(Protocol):
    """What the endpoint needs from the flight stack."""

    snapshot: telemetry.TelemetrySnapshot

    def now_us(self) -> int: ...

    def command(self, command: int, params: tuple[float, ...], source: tuple[int, int]) -> tuple[int, str]: ...

    def attitude_target(self, msg: Any, source: tuple[int, int]) -> None: ...

    def position_target(self, msg: Any, source: tuple[int, int]) -> None: ...


class ParamStore(Protocol):
    def names(self) -> list[str]: ...

    def get(self, name: str) -> float: ...

    def set(self, name: str, value: float) -> float: ...

    def param_type(self, name: str) -> int: ...




class MavlinkEndpoint:
    def __init__(
        self,
        vehicle: VehicleServices,
        params: ParamStore,
        *,
        host: str = "127.0.0.1",
        remote_host: str | None = None,
        offboard_port: int = px4.OFFBOARD_PORT,
        gcs_port: int = px4.GCS_PORT,
        offboard_local_port: int = 14580,
        gcs_local_port: int = 18570,
        sysid: int = px4.AUTOPILOT_SYSID,
        compid: int = px4.AUTOPILOT_COMPID,
        on_message: Callable[[str, Any], None] | None = None,
        signing_key: bytes | None = None,
        allowed_sources: Iterable[tuple[int, int]] | None = None,
        personality: Any = None,
        tcp_port: int | None = None,
    ) -> None:
        """``signing_key``: sign every message and accept only signed ones (one link id per link).
        ``allowed_sources``: (system, component) pairs whose commands and setpoints are obeyed; None or empty
        obeys anyone, as PX4 does. ``personality``: another autopilot's wire conventions (plant.link.ardupilot;
        None: PX4's). ``tcp_port``: one TCP server link on that port instead of the UDP links (ArduPilot SITL)."""
        self.vehicle = vehicle
        self.params = params
        self.sysid = sysid
        self.compid = compid
        self.on_message = on_message
        self.allowed_sources = frozenset(allowed_sources or ())
        self._warned_sources: set[tuple[int, int]] = set()
        remote = remote_host or (host if host not in ("0.0.0.0", "") else "127.0.0.1")
        self.personality = personality
        self.param_bytewise = personality is None or personality.param_bytewise
        self.withheld_msg_ids: frozenset[int] = frozenset()  # not available now (ArduPilot: no position yet)
        self.not_ready_bits = 0  # SYS_STATUS health bits the autopilot clears while it is not ready
        self.heartbeat_listener: Callable[[tuple[int, int]], None] | None = None  # every HEARTBEAT's source
        if tcp_port is not None:
            rates = dict(personality.rates_hz) if personality is not None else ONBOARD_RATES_HZ
            tcp = TcpServerLink("offboard", self, (host, tcp_port), rates, signing_key=signing_key)
            self.links: list[UdpLink] = [tcp]
            gcs_port = 0
        else:
            self.links = [
                UdpLink("offboard", self, (host, offboard_local_port), (remote, offboard_port), ONBOARD_RATES_HZ,
                        signing_key=signing_key, link_id=0),
            ]
        if gcs_port > 0:
            self.links.append(UdpLink("gcs", self, (host, gcs_local_port), (remote, gcs_port), GCS_RATES_HZ,
                                      signing_key=signing_key, link_id=1))
        # (source system, source component, command, parameters' bytes) -> (loop time, result, text)
        self._ack_cache: dict[tuple[int, int, int, bytes], tuple[float, int, str]] = {}
        self._statustext_id = 0  # the last chunked STATUSTEXT's id (1..65535)
        self._next_heartbeat_wall = 0.0
        self._param_tx: list[tuple[UdpLink, int]] = []
        self._after_ack: list[mavlink.MAVLink_message] = []
        # Set by plant.faults while a sensor drops out: streams that stop, SYS_STATUS health bits cleared.
        self.suppressed_msg_ids: frozenset[int] = frozenset()
        self.unhealthy_sensor_bits = 0

    async def open(self) -> None:
        for link in self.links:
            await link.open()

    def close(self) -> None:
        for link in self.links:
            link.close()

    # ---- outgoing -------------------------------------------------------------------------------------
    def send_all(self, build: Callable[[mavlink.MAVLink], mavlink.MAVLink_message]) -> None:
        for link in self.links:
            link.send(build(link.mav))

    def heartbeat(self) -> None:
        snap = self.vehicle.snapshot
        build = telemetry.heartbeat if self.personality is None else self.personality.heartbeat
        self.send_all(lambda mav: build(mav, snap))

    def publish_due(self, now_us: int, prepare: Callable[[list[int]], None] | None = None) -> None:
        """Streams due at ``now_us`` on every link (HEARTBEAT is paced on the wall clock by the caller).

        ``prepare(msg_ids)``, if given, is called before a link's due messages are built from the snapshot: the
        owner brings the snapshot up to date for those messages only (``telemetry.SENSOR_READS``)."""
        snap = self.vehicle.snapshot
        suppressed, unhealthy = self.suppressed_msg_ids, self.unhealthy_sensor_bits
        if self.withheld_msg_ids:
            suppressed = suppressed | self.withheld_msg_ids
        unhealthy |= self.not_ready_bits
        for link in self.links:
            if link.shim is not None:
                link.release_due(now_us)
            due = link.streams.due(now_us)
            if due:
                if prepare is not None:
                    prepare(due)
                link.publish(due, snap, suppressed, unhealthy)
        if self._param_tx:
            self._drain_param_list()

    def send_tick_marker(self, now_us: int) -> None:
        """Lockstep tick marker: SYSTEM_TIME stamped with the control instant, on the offboard link."""
        snap = self.vehicle.snapshot
        link = self.links[0]
        # The lockstep clock channel is a simulation artifact, not telemetry: link faults never touch it.
        link.send(link.mav.system_time_encode(snap.unix_epoch_us + now_us, now_us // 1000), fault_exempt=True)

    def status_text(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        chunks = self._statustext_chunks(text)
        for link in self.links:
            self._send_statustext(link, severity, chunks)

    def _statustext_chunks(self, text: str) -> tuple[int, list[bytes]]:
        """``text`` as MAVLink 2 STATUSTEXT chunks of 50 bytes, as PX4 sends a long one: the chunks share a
        non-zero ``id`` and count up in ``chunk_seq``; a text that fills its last chunk exactly is followed by an
        empty one, the terminator. A text that fits one message goes as one with id 0."""
        data = text.encode("ascii", "replace")
        if len(data) <= STATUSTEXT_LEN:
            return 0, [data]
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        chunks = [data[i:i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
        if len(chunks[-1]) == STATUSTEXT_LEN:
            chunks.append(b"")
        return self._statustext_id, chunks

    @staticmethod
    def _send_statustext(link: UdpLink, severity: int, chunks: tuple[int, list[bytes]]) -> None:
        text_id, parts = chunks
        for seq, part in enumerate(parts):
            link.send(link.mav.statustext_encode(severity, part, text_id, seq))

    def _warn(self, link: UdpLink, text: str) -> None:
        """A warning STATUSTEXT to the client on ``link`` (a refused command or parameter, and why)."""
        self._send_statustext(link, mavlink.MAV_SEVERITY_WARNING, self._statustext_chunks(text))

    # ---- incoming -------------------------------------------------------------------------------------
    def setpoints_withheld(self, data: bytes) -> None:
        """A link fault dropped or delayed ``data``: tell the vehicle the stamps of its setpoints (lockstep)."""
        withheld = getattr(self.vehicle, "setpoint_withheld", None)
        if withheld is None:
            return
        for stamp_ms in lockstep_stamps_ms(data):
            withheld(stamp_ms)

    def source_allowed(self, source: tuple[int, int]) -> bool:
        return not self.allowed_sources or source in self.allowed_sources

    def _for_us(self, msg: Any, link: UdpLink, system_field: str = "target_system") -> bool:
        target_sys = getattr(msg, system_field, 0)
        target_comp = getattr(msg, "target_component", 0)
        ok = target_sys in (0, self.sysid) and target_comp in (0, self.compid)
        if not ok:
            link.stats.rx_foreign_target += 1
        return ok

    def handle(self, link: UdpLink, msg: Any) -> None:
        kind = msg.get_type()
        if self.on_message is not None:
            self.on_message(link.name, msg)
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "SET_ATTITUDE_TARGET":
            self._attitude_target(link, msg, source)
            return
        if self._source_refused(link, kind, source):
            return
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_us(msg, link):
                self.vehicle.position_target(msg, source)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_us(msg, link):
                self._handle_command(link, msg, source)
        elif kind == "PARAM_REQUEST_LIST":
            if self._for_us(msg, link):
                self._param_tx = [(link, i) for i in range(len(self.params.names()))]
        elif kind == "PARAM_REQUEST_READ":
            if self._for_us(msg, link):
                self._param_read(link, msg)
        elif kind == "PARAM_SET":
            if self._for_us(msg, link):
                self._param_set(link, msg)
        elif kind == "MISSION_REQUEST_LIST":
            if self._for_us(msg, link):
                link.send(link.mav.mission_count_encode(source[0], source[1], 0, msg.mission_type))
        elif kind == "MISSION_CLEAR_ALL":
            if self._for_us(msg, link):
                link.send(link.mav.mission_ack_encode(source[0], source[1], mavlink.MAV_MISSION_ACCEPTED,
                                                      msg.mission_type))
        elif kind == "SYSTEM_TIME" and link is self.links[0]:
            # The companion answering a lockstep tick without flying (the autopilot has the vehicle): releases
            # the instant like a setpoint would, but is not one, so it does not keep an offboard signal alive.
            if self.source_allowed(source):
                answer = getattr(self.vehicle, "lockstep_answer", None)
                if answer is not None:
                    answer(int(msg.time_boot_ms))
        elif kind == "HEARTBEAT":
            # A ground station's heartbeat on either link, from any system, feeds the data-link-loss check (PX4's
            # mavlink_receiver: MAV_TYPE_GCS -> telemetry_status.heartbeat_type_gcs -> NAV_DLL_ACT / COM_DL_LOSS_T).
            if self.heartbeat_listener is not None:  # ArduPilot: SYSID_MYGCS's heartbeats, any type
                self.heartbeat_listener(source)
            if msg.type == mavlink.MAV_TYPE_GCS:
                heard = getattr(self.vehicle, "gcs_heartbeat", None)
                if heard is not None:
                    heard(source)
        elif kind == "REQUEST_DATA_STREAM" and self.personality is not None:
            if self._for_us(msg, link) and not self._source_refused(link, kind, source):
                self.personality.request_data_stream(link, msg, self.vehicle.now_us())
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:  # a request: answer with our clock in ns, echoing theirs
                link.send(link.mav.timesync_encode(self.vehicle.now_us() * 1000, msg.ts1))
        elif kind == "SET_MODE" and self._for_us(msg, link):
            # Legacy message, no ACK in the protocol; PX4 still answers with COMMAND_ACK for DO_SET_MODE.
            params = (float(msg.base_mode), float(msg.custom_mode >> 16 & 0xFF), float(msg.custom_mode >> 24 & 0xFF),
                      0.0, 0.0, 0.0, 0.0)
            if self.personality is not None:
                params = self.personality.set_mode_params(msg)
            result, text = self.vehicle.command(mavlink.MAV_CMD_DO_SET_MODE, params, source)
            self._answered(link, kind, mavlink.MAV_CMD_DO_SET_MODE, params, source, result, text)

    def _source_refused(self, link: UdpLink, kind: str, source: tuple[int, int]) -> bool:
        """A control message from a source the allow-list does not name: counted, warned about once."""
        if kind not in CONTROL_MESSAGES or self.source_allowed(source):
            return False
        link.stats.rx_foreign_source += 1
        if source not in self._warned_sources:
            self._warned_sources.add(source)
            log.warning("%s: ignoring %s from %d:%d, not an allowed source", link.name, kind, *source)
        return True

    def _attitude_target(self, link: UdpLink, msg: Any, source: tuple[int, int]) -> None:
        """SET_ATTITUDE_TARGET: to the vehicle if it is for us, from an allowed source and usable as its type_mask
        reads; otherwise refused, and the vehicle told why (``setpoint_rejected``, for the run log)."""
        if self._source_refused(link, "SET_ATTITUDE_TARGET", source):
            reason = "source not allowed"
        elif not self._for_us(msg, link):
            reason = "foreign target"
        else:
            reason = attitude_target_problem(msg)
            if reason:
                link.stats.setpoints_rejected[reason] += 1
        if reason:
            rejected = getattr(self.vehicle, "setpoint_rejected", None)
            if rejected is not None:
                rejected(link.name, msg, source, reason)
            return
        link.stats.setpoints_accepted += 1
        self.vehicle.attitude_target(msg, source)

    def _answered(self, link: UdpLink, kind: str, cmd: int, params: tuple[float, ...], source: tuple[int, int],
                  result: int, text: str, confirmation: int = 0, retry: bool = False) -> None:
        """Tell the vehicle (its run log) about a command it was answered for; ``retry``: from the cache."""
        answered = getattr(self.vehicle, "command_answered", None)
        if answered is not None:
            answered(link.name, kind, cmd, params, source, result, text, confirmation, retry)

    def _handle_command(self, link: UdpLink, msg: Any, source: tuple[int, int]) -> None:
        cmd = int(msg.command)
        if msg.get_type() == "COMMAND_INT":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
            confirmation = 0
        else:
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            confirmation = int(msg.confirmation)
        # A retry repeats the command bit for bit but for the confirmation (MAVSDK, QGC): the same parameters
        # from the same source. A different command with a confirmation > 0 (its first attempt lost) executes.
        key = (source[0], source[1], cmd, struct.pack("<7d", *params))
        now = asyncio.get_running_loop().time()
        cached = self._ack_cache.get(key)
        retry = (confirmation > 0 and cached is not None and now - cached[0] < ACK_CACHE_S
                 and cmd not in _RUN_AGAIN_ON_RETRY)
        if retry:
            result, text = cached[1], cached[2]  # a retry of a command we already executed
        else:
            result, text = self._execute(link, cmd, params, source)
            self._ack_cache[key] = (now, result, text)
            if len(self._ack_cache) > _ACK_CACHE_PRUNE:
                self._ack_cache = {k: v for k, v in self._ack_cache.items() if now - v[0] < ACK_CACHE_S}
        self._answered(link, msg.get_type(), cmd, params, source, result, text, confirmation, retry)
        link.send(link.mav.command_ack_encode(cmd, result, 0, 0, source[0], source[1]))
        for msg in self._after_ack:  # requested messages follow their acknowledgement, as on PX4
            link.send(msg)
        self._after_ack.clear()
        if text and result != mavlink.MAV_RESULT_ACCEPTED:
            self._warn(link, text)

    def _execute(self, link: UdpLink, cmd: int, p: tuple[float, ...], source: tuple[int, int]) -> tuple[int, str]:
        # NaN means "unused / keep the default" in MAVLink commands (MAVSDK sends it); each command checks
        # the parameters it reads.
        needs = _FINITE_PARAMS.get(cmd, 0)
        if not all(math.isfinite(x) for x in p[:needs]):
            return mavlink.MAV_RESULT_DENIED, f"command {cmd}: parameters 1..{needs} must be finite"
        top_id = _MESSAGE_ID_COMMANDS.get(cmd)
        if top_id is not None and not (p[0] == int(p[0]) and 0 <= p[0] <= top_id):
            return mavlink.MAV_RESULT_DENIED, f"command {cmd}: param1 must be a message id 0..{top_id}"
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            refusal = None if self.personality is None else self.personality.interval_refusal(msg_id)
            if refusal is not None:  # ArduPilot: no ap_message for that id (its STATUSTEXT follows the ACK)
                self._after_ack.append(link.mav.statustext_encode(mavlink.MAV_SEVERITY_INFO, refusal[1].encode(), 0, 0))
                return refusal[0], ""
            if interval_us == 0 and self.personality is not None:
                link.streams.set_rate(msg_id, self.personality.rates_hz.get(msg_id, 0.0), self.vehicle.now_us())
            elif interval_us == 0:  # default rate
                default = (ONBOARD_RATES_HZ if link.name == "offboard" else GCS_RATES_HZ).get(msg_id, 0.0)
                link.streams.set_rate(msg_id, default, self.vehicle.now_us())
            elif interval_us < 0:
                link.streams.set_rate(msg_id, 0.0, self.vehicle.now_us())
            else:
                if msg_id != mavlink.MAVLINK_MSG_ID_HEARTBEAT and not self._streamable(msg_id):
                    return mavlink.MAV_RESULT_UNSUPPORTED, f"cannot stream message {msg_id}"
                link.streams.set_rate(msg_id, 1e6 / interval_us, self.vehicle.now_us())
            return mavlink.MAV_RESULT_ACCEPTED, ""
        if cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            interval = link.streams.interval_us(int(p[0]))
            self._after_ack.append(link.mav.message_interval_encode(int(p[0]), interval))
            return mavlink.MAV_RESULT_ACCEPTED, ""
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(link, int(p[0]))
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request_message(link, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        if cmd == mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION:
            return self._request_message(link, PROTOCOL_VERSION_MSG_ID)
        if cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            return self._request_message(link, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        return self.vehicle.command(cmd, p, source)

    def _streamable(self, msg_id: int) -> bool:
        if self.personality is not None and not self.personality.streamable(msg_id):
            return False
        return telemetry.build(self.links[0].mav.__class__(None), msg_id, self.vehicle.snapshot) is not None

    def _request_message(self, link: UdpLink, msg_id: int) -> tuple[int, str]:
        if msg_id in self.withheld_msg_ids:  # not available yet: acknowledged, nothing to send (ArduPilot)
            return mavlink.MAV_RESULT_ACCEPTED, ""
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            version = telemetry.autopilot_version if self.personality is None else self.personality.autopilot_version
            msg = version(link.mav)
        elif msg_id == PROTOCOL_VERSION_MSG_ID:
            msg = ProtocolVersionMessage()
        elif msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            build = telemetry.heartbeat if self.personality is None else self.personality.heartbeat
            msg = build(link.mav, self.vehicle.snapshot)
        else:
            msg = telemetry.build(link.mav, msg_id, self.vehicle.snapshot)
            if msg is None:
                return mavlink.MAV_RESULT_UNSUPPORTED, f"message {msg_id} not available"
        self._after_ack.append(msg)
        return mavlink.MAV_RESULT_ACCEPTED, ""

    # ---- parameter protocol ---------------------------------------------------------------------------
    def _param_value(self, link: UdpLink, index: int) -> None:
        names = self.params.names()
        name = names[index]
        ptype = self.params.param_type(name)
        value = self.params.get(name)
        wire = encode_param_bytewise(value, ptype) if self.param_bytewise else float(value)
        link.send(link.mav.param_value_encode(name.encode(), wire, ptype, len(names), index))

    def _drain_param_list(self, batch: int = 20) -> None:
        """PARAM_REQUEST_LIST answers are paced (PX4 streams them too) so they don't flood a UDP buffer."""
        for _ in range(min(batch, len(self._param_tx))):
            link, index = self._param_tx.pop(0)
            self._param_value(link, index)

    def _param_read(self, link: UdpLink, msg: Any) -> None:
        names = self.params.names()
        name = _param_name(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._param_value(link, msg.param_index)
            return
        if name in names:
            self._param_value(link, names.index(name))

    def _param_set(self, link: UdpLink, msg: Any) -> None:
        name = _param_name(msg.param_id)
        names = self.params.names()
        if name not in names:
            self._warn(link, f"unknown param {name}")
            return
        try:
            wire = float(msg.param_value)
            ptype = self.params.param_type(name)
            self.params.set(name, decode_param_bytewise(wire, ptype) if self.param_bytewise else wire)
        except ValueError as exc:  # out of range / wrong type: PX4 answers with the unchanged value
            self._warn(link, str(exc))
        self._param_value(link, names.index(name))


def encode_param_bytewise(value: float, param_type: int) -> float:
    """PX4 puts an INT32 parameter's bytes into PARAM_VALUE's float field (MAVSDK and QGC read it so)."""
    if param_type == mavlink.MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_param_bytewise(wire: float, param_type: int) -> float:
    if param_type == mavlink.MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return wire


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


def decode_thrust_body(msg: Any) -> tuple[float, float, float]:
    """SET_ATTITUDE_TARGET's ``thrust_body`` extension (float[3] after the 39 base bytes of the payload), read
    from the received frame and kept on ``msg.thrust_body``: pymavlink's common dialect no longer declares it, so
    it decodes the base fields only. A frame without it (MAVLink 1, or trailing zeros cut by MAVLink 2) gives
    zeros, as MAVLink 2's zero-extension does. A message that already has the field keeps it."""
    have = getattr(msg, "thrust_body", None)
    if have is None:
        have = (0.0, 0.0, 0.0)
        buf = msg.get_msgbuf() if hasattr(msg, "get_msgbuf") else None
        if buf is not None and len(buf) > 10 and buf[0] == mavlink.PROTOCOL_MARKER_V2:
            payload = bytes(buf[10:10 + buf[1]])  # MAVLink 2: 10 header bytes, then the payload
            if len(payload) > _SET_ATTITUDE_TARGET_BASE_LEN:
                have = struct.unpack_from("<3f", payload.ljust(_SET_ATTITUDE_TARGET_BASE_LEN + 12, b"\0"),
                                          _SET_ATTITUDE_TARGET_BASE_LEN)
        msg.thrust_body = have
    return tuple(float(x) for x in have)  # type: ignore[return-value]


def attitude_target_problem(msg: Any) -> str:
    """Why a SET_ATTITUDE_TARGET must be refused, or '' if it is usable.

    The fields are read as PX4's mavlink receiver reads them for a multicopter (docs/architecture.md,
    "SET_ATTITUDE_TARGET"); what the type_mask tells it to ignore is not looked at, so a NaN there is fine. What is
    read must be finite, the quaternion unit, the collective thrust in [0, 1]. A message that carries nothing PX4
    would fly (attitude ignored and a roll or pitch rate ignored: PX4 drops it) is refused too."""
    mask = int(msg.type_mask)
    if not mask & ATTITUDE_IGNORE:
        q = msg.q
        if not all(math.isfinite(c) for c in q):
            return "non-finite quaternion"
        norm = math.sqrt(sum(c * c for c in q))
        if abs(norm - 1.0) > UNIT_QUAT_TOL:
            return "non-unit quaternion"
        # Roll and pitch rates are not read with an attitude; the yaw rate would be PX4's yaw feed-forward,
        # which the plant does not model, so it is not read either.
        if mask & THRUST_BODY_SET:  # the 3D body thrust instead of the throttle; a multicopter flies its z
            thrust_body = decode_thrust_body(msg)
            if not all(math.isfinite(c) for c in thrust_body):
                return "non-finite thrust_body"
            if not -1.0 - 1e-6 <= thrust_body[2] <= 1e-6:
                return "thrust_body z outside [-1, 0]"
            return ""
    else:
        if mask & (ROLL_RATE_IGNORE | PITCH_RATE_IGNORE):
            return "attitude and a roll or pitch rate ignored"
        rates = (msg.body_roll_rate, msg.body_pitch_rate) + (() if mask & YAW_RATE_IGNORE else (msg.body_yaw_rate,))
        if not all(math.isfinite(r) for r in rates):
            return "non-finite body rate"
    if not mask & THROTTLE_IGNORE:
        if not math.isfinite(msg.thrust):
            return "non-finite thrust"
        if not -1e-6 <= msg.thrust <= 1.0 + 1e-6:
            return "thrust outside [0, 1]"
    return ""


# PROTOCOL_VERSION (300) is not in pymavlink's generated dialects any more; it is simple enough to carry here.
PROTOCOL_VERSION_MSG_ID = 300


class ProtocolVersionMessage(mavlink.MAVLink_message):
    """MAVLink 2 PROTOCOL_VERSION: version 200, min 100, max 200, hashes zero."""

    id = PROTOCOL_VERSION_MSG_ID
    msgname = "PROTOCOL_VERSION"
    fieldnames: ClassVar[list[str]] = [
        "version", "min_version", "max_version", "spec_version_hash", "library_version_hash"
    ]
    ordered_fieldnames: ClassVar[list[str]] = fieldnames
    fieldtypes: ClassVar[list[str]] = ["uint16_t", "uint16_t", "uint16_t", "uint8_t", "uint8_t"]
    crc_extra = 217
    unpacker = struct.Struct("<HHH8B8B")

    def __init__(self) -> None:
        super().__init__(PROTOCOL_VERSION_MSG_ID, "PROTOCOL_VERSION")
        self._fieldnames = self.fieldnames
        self.version, self.min_version, self.max_version = 200, 100, 200
        self.spec_version_hash = [0] * 8
        self.library_version_hash = [0] * 8

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(200, 100, 200, *([0] * 16))
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)

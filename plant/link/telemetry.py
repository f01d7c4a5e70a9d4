"""Telemetry messages built from what the emulated autopilot knows (its sensors), never from ground truth.

A plant streams a few hundred messages per simulated second, so framing is on the hot path. Each streamed
message has one builder (snapshot -> the pymavlink constructor's arguments); ``build`` makes pymavlink's own
message from them (with a faster MAVLink 2 framing, ``_fast_pack``), ``frame`` / ``framers`` make the wire
bytes straight from them with the class's own struct and CRC extra, no message object (the per-block path;
both byte-identical to pymavlink's ``pack``, tests/plant/test_plant_fastpath.py). Signed links, MAVLink 1 and a
missing ``fastcrc`` use pymavlink's framing unchanged. Euler angles are computed once per attitude sample, not
once per message.
"""

from __future__ import annotations

import inspect
import math
import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightcore.frames import euler_zyx_floats

EARTH_RADIUS_M = 6378137.0

# SYS_STATUS bits MAVSDK reads for health (gyro, accel, mag, GPS/vision -> position, pre-arm check).
SENSOR_BITS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_OPTICAL_FLOW
    | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)


@dataclass
class HomeLocation:
    lat_deg: float = 47.397742  # PX4 SITL default home (Zurich)
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0

    def ned_to_global(self, pos_ned_m: np.ndarray) -> tuple[int, int, int]:
        """Flat-earth offset from home -> (lat 1e7 deg, lon 1e7 deg, alt mm AMSL)."""
        lat = self.lat_deg + math.degrees(pos_ned_m[0] / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(
            pos_ned_m[1] / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg)))
        )
        return round(lat * 1e7), round(lon * 1e7), round((self.alt_amsl_m - pos_ned_m[2]) * 1e3)


Vector = np.ndarray | list[float]  # the sim puts its sensors' float lists here; tests and tools may put arrays


@dataclass
class TelemetrySnapshot:
    """The autopilot's view at one instant; the sim refreshes it every 10 ms block (vectors are read, never
    changed in place: the sim's are the sensor samples' own lists)."""

    time_us: int = 0
    armed: bool = False
    custom_mode: int = 0
    landed_state: int = mavlink.MAV_LANDED_STATE_ON_GROUND
    system_status: int = mavlink.MAV_STATE_STANDBY
    prearm_ok: bool = True  # the pre-arm checks pass now (always when armed): SYS_STATUS's PREARM_CHECK health bit
    sensors_present: int = SENSOR_BITS  # SYS_STATUS present/enabled bits: less those of sensors the vehicle lacks
    q_frd_ned: Vector = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    omega_frd_radps: Vector = field(default_factory=lambda: np.zeros(3))
    att_time_us: int = 0
    pos_ned_m: Vector = field(default_factory=lambda: np.zeros(3))
    pos_time_us: int = 0
    vel_ned_mps: Vector = field(default_factory=lambda: np.zeros(3))
    acc_frd_mps2: Vector = field(default_factory=lambda: np.array([0.0, 0.0, -9.80665]))
    gyro_frd_radps: Vector = field(default_factory=lambda: np.zeros(3))
    imu_time_us: int = 0
    thrust_sp_norm: float = 0.0
    q_sp_frd_ned: Vector = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    battery_voltage_v: float = 16.2
    battery_remaining_pct: int = 100
    home: HomeLocation = field(default_factory=HomeLocation)
    unix_epoch_us: int = 0
    cpu_load: float = 0.0
    _euler_key: tuple[float, ...] = field(default=(), init=False, repr=False, compare=False)
    _euler: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), init=False, repr=False, compare=False)

    def euler_zyx_rad(self) -> tuple[float, float, float]:
        """Roll, pitch, yaw of ``q_frd_ned``, recomputed only when the attitude changed."""
        key = tuple(_floats(self.q_frd_ned))
        if key != self._euler_key:
            self._euler_key = key
            self._euler = euler_zyx_floats(*key)
        return self._euler


_HEADER_V2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


def frame_v2(mav: mavlink.MAVLink, msg_id: int, crc_extra: bytes, payload: bytes) -> bytes:
    """An unsigned MAVLink 2 frame of ``payload`` stamped with ``mav``'s sequence and ids (pymavlink's bytes)."""
    body = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2 drops trailing zeros, keeps at least one byte
    frame = _HEADER_V2.pack(253, len(body), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, msg_id & 0xFFFF,
                            msg_id >> 16) + body
    return frame + _CRC.pack(mavlink.mcrf4xx(frame[1:] + crc_extra))


def _fast_pack(self: mavlink.MAVLink_message, mav: mavlink.MAVLink, crc_extra: int, payload: bytes,
               force_mavlink1: bool = False) -> bytes:
    """MAVLink_message._pack for unsigned MAVLink 2 (the bytes pymavlink produces, tested against it)."""
    if force_mavlink1 or mav.signing.sign_outgoing or mavlink.mcrf4xx is None:
        return mavlink.MAVLink_message._pack(self, mav, crc_extra, payload, force_mavlink1=force_mavlink1)
    frame = frame_v2(mav, self._header.msgId, bytes((crc_extra,)), payload)
    self._payload, self._crc, self._msgbuf = frame[10:-2], frame[-2] | frame[-1] << 8, bytearray(frame)
    return frame


def _fast(cls: type) -> Any:
    """``cls`` (a pymavlink message class) with the fast framing."""
    return type(cls.__name__, (cls,), {"_pack": _fast_pack})


class _Packer:
    """Payload bytes of one message class straight from its constructor arguments (no message object).

    The arguments are in the constructor's order (``fieldnames``), trailing extension fields may be left out
    (the constructor's defaults), arrays are sequences; the payload is in wire order (``ordered_fieldnames``).
    """

    __slots__ = ("_arrays", "_defaults", "_order", "_segments", "cls", "getter", "in_wire_order", "n_fields", "struct")

    def __init__(self, cls: type) -> None:
        self.cls = cls
        self.struct = cls.unpacker
        names = list(cls.fieldnames)
        params = list(inspect.signature(cls.__init__).parameters.values())[1:]
        if [q.name for q in params] != names:
            raise TypeError(f"{cls.__name__}: constructor arguments {[q.name for q in params]} are not {names}")
        self.n_fields = len(names)
        self._defaults = tuple(q.default for q in params)
        self._order = tuple(names.index(name) for name in cls.ordered_fieldnames)
        self.in_wire_order = self._order == tuple(range(len(names)))
        self._arrays = tuple(n > 0 for n in cls.array_lengths)  # per wire-order field
        # all arguments -> the wire-order tuple in one C call (two or more fields, no arrays), else None
        self.getter = None if any(self._arrays) or len(names) < 2 else operator.itemgetter(*self._order)
        # With arrays: the wire order as runs of scalars (one itemgetter each) and single arrays, so flattening
        # costs a call per run, not per field: (True, index) for an array, (False, getter) for scalars.
        self._segments: list[tuple[bool, Any]] = []
        run: list[int] = []
        for index, is_array in zip(self._order, self._arrays, strict=True):
            if is_array:
                if run:
                    self._segments.append((False, _tuple_getter(run)))
                    run = []
                self._segments.append((True, index))
            else:
                run.append(index)
        if run:
            self._segments.append((False, _tuple_getter(run)))

    def payload(self, args: tuple[Any, ...]) -> bytes:
        if len(args) < self.n_fields:
            if any(d is inspect.Parameter.empty for d in self._defaults[len(args):]):
                raise TypeError(f"{self.cls.__name__}: {len(args)} arguments, needs more")
            args = args + self._defaults[len(args):]
        if self.getter is not None:
            return self.struct.pack(*self.getter(args))
        flat: list[Any] = []
        for is_array, part in self._segments:
            flat.extend(args[part] if is_array else part(args))
        return self.struct.pack(*flat)


def _tuple_getter(indices: list[int]) -> Callable[[tuple[Any, ...]], tuple[Any, ...]]:
    """``args -> tuple(args[i] for i in indices)`` in one C call (itemgetter of one index returns no tuple)."""
    if len(indices) == 1:
        index = indices[0]
        return lambda args: (args[index],)
    return operator.itemgetter(*indices)


_Heartbeat = _fast(mavlink.MAVLink_heartbeat_message)
_Attitude = _fast(mavlink.MAVLink_attitude_message)
_AttitudeQuaternion = _fast(mavlink.MAVLink_attitude_quaternion_message)
_LocalPositionNed = _fast(mavlink.MAVLink_local_position_ned_message)
_HighresImu = _fast(mavlink.MAVLink_highres_imu_message)
_GlobalPositionInt = _fast(mavlink.MAVLink_global_position_int_message)
_GpsRawInt = _fast(mavlink.MAVLink_gps_raw_int_message)
_SysStatus = _fast(mavlink.MAVLink_sys_status_message)
_ExtendedSysState = _fast(mavlink.MAVLink_extended_sys_state_message)
_BatteryStatus = _fast(mavlink.MAVLink_battery_status_message)
_HomePosition = _fast(mavlink.MAVLink_home_position_message)
_SystemTime = _fast(mavlink.MAVLink_system_time_message)
_Timesync = _fast(mavlink.MAVLink_timesync_message)
_Altitude = _fast(mavlink.MAVLink_altitude_message)
_VfrHud = _fast(mavlink.MAVLink_vfr_hud_message)
_AttitudeTarget = _fast(mavlink.MAVLink_attitude_target_message)


def heartbeat(mav: mavlink.MAVLink, s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if s.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    return _Heartbeat(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, s.custom_mode, s.system_status, 3)


def build(mav: mavlink.MAVLink, msg_id: int, s: TelemetrySnapshot) -> mavlink.MAVLink_message | None:
    """One telemetry message, or None for ids this autopilot does not stream (``mav`` is the link's)."""
    entry = _BUILDERS.get(msg_id)
    if entry is None:
        return None
    cls, args = entry
    return cls(*args(s))


def frame(mav: mavlink.MAVLink, msg_id: int, s: TelemetrySnapshot) -> bytes | None:
    """The wire bytes of ``build(mav, msg_id, s).pack(mav)`` without the message object (the per-block path);
    None for ids this autopilot does not stream. Signed links go through pymavlink's framing."""
    fast = _FRAMERS.get(msg_id)
    if fast is None:
        return None
    if not fast_framing(mav):
        cls, args = _BUILDERS[msg_id]
        return cls(*args(s)).pack(mav)
    return fast(mav, s)


def fast_framing(mav: mavlink.MAVLink) -> bool:
    """Whether the ``framers``' frames are what ``mav`` would send (unsigned MAVLink 2, ``fastcrc`` present)."""
    return not mav.signing.sign_outgoing and mavlink.mcrf4xx is not None


Framer = Callable[[mavlink.MAVLink, TelemetrySnapshot], bytes]


def framers() -> dict[int, Framer]:
    """``frame`` per streamed message id, for a link that checked ``fast_framing`` (the table itself: read it,
    do not change it)."""
    return _FRAMERS


def _framer(msg_id: int, cls: type, args: Callable[[TelemetrySnapshot], tuple[Any, ...]]) -> Callable[..., bytes]:
    """One message's snapshot -> unsigned MAVLink 2 frame, its constants bound (``frame_v2`` inlined)."""
    packer = _Packer(cls)
    payload, crc_extra, lo, hi = packer.payload, bytes((cls.crc_extra,)), msg_id & 0xFFFF, msg_id >> 16
    header, crc_pack = _HEADER_V2.pack, _CRC.pack
    struct_pack, getter, n = packer.struct.pack, packer.getter, packer.n_fields
    in_wire_order = getter is not None and packer.in_wire_order  # constructor order is wire order: no reordering

    def fast(mav: mavlink.MAVLink, s: TelemetrySnapshot) -> bytes:
        values = args(s)
        if in_wire_order and len(values) == n:
            body = struct_pack(*values).rstrip(b"\0") or b"\0"
        elif getter is not None and len(values) == n:  # the usual case: every field given, no arrays
            body = struct_pack(*getter(values)).rstrip(b"\0") or b"\0"
        else:
            body = payload(values).rstrip(b"\0") or b"\0"
        head = header(253, len(body), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, lo, hi) + body
        return head + crc_pack(mavlink.mcrf4xx(head[1:] + crc_extra))

    return fast


# One function per streamed message, found by id (a chain of 15 id comparisons cost more than most builders).
def _attitude(s: TelemetrySnapshot) -> tuple[Any, ...]:
    roll, pitch, yaw = s.euler_zyx_rad()
    w = _floats(s.omega_frd_radps)
    return (s.att_time_us // 1000, roll, pitch, yaw, w[0], w[1], w[2])


def _attitude_quaternion(s: TelemetrySnapshot) -> tuple[Any, ...]:
    q, w = _floats(s.q_frd_ned), _floats(s.omega_frd_radps)
    return (s.att_time_us // 1000, q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0] * 4)


def _local_position_ned(s: TelemetrySnapshot) -> tuple[Any, ...]:
    p, v = _floats(s.pos_ned_m), _floats(s.vel_ned_mps)
    return (s.pos_time_us // 1000, p[0], p[1], p[2], v[0], v[1], v[2])


def _highres_imu(s: TelemetrySnapshot) -> tuple[Any, ...]:
    a, g = _floats(s.acc_frd_mps2), _floats(s.gyro_frd_radps)
    alt = s.home.alt_amsl_m - _floats(s.pos_ned_m)[2]
    pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
    return (
        s.imu_time_us, a[0], a[1], a[2], g[0], g[1], g[2], 0.21, 0.0, 0.42,
        pressure_hpa, 0.0, alt, 25.0, 0x1FFF, 0,
    )


def _global_position_int(s: TelemetrySnapshot) -> tuple[Any, ...]:
    p, v = _floats(s.pos_ned_m), _floats(s.vel_ned_mps)
    lat, lon, alt = s.home.ned_to_global(p)
    yaw = s.euler_zyx_rad()[2]
    hdg = round(math.degrees(yaw) % 360.0 * 100.0) % 36000
    return (
        s.time_us // 1000, lat, lon, alt, round(-p[2] * 1e3),
        _cms(v[0]), _cms(v[1]), _cms(v[2]), hdg,
    )


def _gps_raw_int(s: TelemetrySnapshot) -> tuple[Any, ...]:
    v = _floats(s.vel_ned_mps)
    lat, lon, alt = s.home.ned_to_global(_floats(s.pos_ned_m))
    speed = math.hypot(v[0], v[1])
    if speed == speed:
        vel_cms, cog = int(speed * 100), int(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100) % 36000
    else:  # velocity unknown (flow dropout): MAVLink's "unknown" for both
        vel_cms = cog = _UINT16_UNKNOWN
    return (
        s.time_us, mavlink.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 70, 90, vel_cms, cog, 12,
        alt, 500, 800, 200, 0, 0,
    )


def _sys_status(s: TelemetrySnapshot) -> tuple[Any, ...]:
    present = s.sensors_present
    health = present if s.prearm_ok else present & ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
    return (
        present, present, health, int(s.cpu_load * 1000), int(s.battery_voltage_v * 1000),
        -1, s.battery_remaining_pct, 0, 0, 0, 0, 0, 0, 0, 0, 0,
    )


def _extended_sys_state(s: TelemetrySnapshot) -> tuple[Any, ...]:
    return (mavlink.MAV_VTOL_STATE_UNDEFINED, s.landed_state)


def _battery_status(s: TelemetrySnapshot) -> tuple[Any, ...]:
    cell_mv = int(s.battery_voltage_v * 1000 / 4)
    voltages = [cell_mv] * 4 + [65535] * 6
    return (
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500, voltages, -1, -1, -1,
        s.battery_remaining_pct, 0, mavlink.MAV_BATTERY_CHARGE_STATE_OK, [0, 0, 0, 0], 0, 0,
    )


def _home_position(s: TelemetrySnapshot) -> tuple[Any, ...]:
    h = s.home
    return (
        round(h.lat_deg * 1e7), round(h.lon_deg * 1e7), round(h.alt_amsl_m * 1e3),
        0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, s.time_us,
    )


def _system_time(s: TelemetrySnapshot) -> tuple[Any, ...]:
    return (s.unix_epoch_us + s.time_us, s.time_us // 1000)


def _timesync(s: TelemetrySnapshot) -> tuple[Any, ...]:
    return (0, s.time_us * 1000)


def _altitude(s: TelemetrySnapshot) -> tuple[Any, ...]:
    alt_rel = -_floats(s.pos_ned_m)[2]
    return (s.time_us, alt_rel, s.home.alt_amsl_m + alt_rel, alt_rel, alt_rel, float("nan"), float("nan"))


def _vfr_hud(s: TelemetrySnapshot) -> tuple[Any, ...]:
    yaw = s.euler_zyx_rad()[2]
    p, v = _floats(s.pos_ned_m), _floats(s.vel_ned_mps)
    speed = math.hypot(v[0], v[1])
    return (
        speed, speed, int(math.degrees(yaw) % 360.0), int(s.thrust_sp_norm * 100), s.home.alt_amsl_m - p[2], -v[2],
    )


def _attitude_target(s: TelemetrySnapshot) -> tuple[Any, ...]:
    return (s.time_us // 1000, 0b00000111, _floats(s.q_sp_frd_ned), 0.0, 0.0, 0.0, s.thrust_sp_norm)


# msg id -> (message class, its constructor arguments from a snapshot)
_BUILDERS: dict[int, tuple[type, Callable[[TelemetrySnapshot], tuple[Any, ...]]]] = {
    mavlink.MAVLINK_MSG_ID_ATTITUDE: (_Attitude, _attitude),
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: (_AttitudeQuaternion, _attitude_quaternion),
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (_LocalPositionNed, _local_position_ned),
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: (_HighresImu, _highres_imu),
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: (_GlobalPositionInt, _global_position_int),
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: (_GpsRawInt, _gps_raw_int),
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: (_SysStatus, _sys_status),
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: (_ExtendedSysState, _extended_sys_state),
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: (_BatteryStatus, _battery_status),
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: (_HomePosition, _home_position),
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: (_SystemTime, _system_time),
    mavlink.MAVLINK_MSG_ID_TIMESYNC: (_Timesync, _timesync),
    mavlink.MAVLINK_MSG_ID_ALTITUDE: (_Altitude, _altitude),
    mavlink.MAVLINK_MSG_ID_VFR_HUD: (_VfrHud, _vfr_hud),
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: (_AttitudeTarget, _attitude_target),
}
_FRAMERS = {msg_id: _framer(msg_id, cls, args) for msg_id, (cls, args) in _BUILDERS.items()}

# Which of the snapshot's sensor-sourced fields each streamed message reads (bits), so a caller that refreshes the
# snapshot per block can refresh only what the messages due in that block read (plant.sim). A message not listed
# reads them all. The other fields (time, arming, mode, setpoints, battery, home) are refreshed every block.
READS_ATTITUDE = 1  # q_frd_ned, omega_frd_radps, att_time_us (the attitude sensor)
READS_POSITION = 2  # pos_ned_m, pos_time_us (mocap)
READS_VELOCITY = 4  # vel_ned_mps (flow)
READS_IMU = 8  # gyro_frd_radps, acc_frd_mps2, imu_time_us (imu)
READS_ALL = READS_ATTITUDE | READS_POSITION | READS_VELOCITY | READS_IMU
SENSOR_READS: dict[int, int] = {
    mavlink.MAVLINK_MSG_ID_ATTITUDE: READS_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: READS_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: READS_POSITION | READS_VELOCITY,
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: READS_IMU | READS_POSITION,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: READS_POSITION | READS_VELOCITY | READS_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: READS_POSITION | READS_VELOCITY,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 0,
    mavlink.MAVLINK_MSG_ID_TIMESYNC: 0,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: READS_POSITION,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: READS_ATTITUDE | READS_POSITION | READS_VELOCITY,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: 0,
}


def _floats(x: Any) -> list[float]:
    """Python floats (numpy scalars make ``round`` and ``math`` ten times slower); a list is taken as floats
    (the sim's snapshot holds its sensors' float lists)."""
    if type(x) is list:
        return x
    return x.tolist() if isinstance(x, np.ndarray) else [float(c) for c in x]


_UINT16_UNKNOWN = 65535  # GPS_RAW_INT vel / cog: "If unknown, set to: UINT16_MAX"


def _cms(v_mps: float) -> int:
    """cm/s in int16. Unknown (NaN: a flow dropout) is 0: GLOBAL_POSITION_INT has no "unknown" value (PX4
    sends whatever its estimator holds); the cleared OPTICAL_FLOW health bit in SYS_STATUS says it is unknown."""
    if v_mps != v_mps:
        return 0
    cms = round(v_mps * 100.0)  # an int (inf raises OverflowError, as before)
    return cms if -32768 <= cms <= 32767 else (32767 if cms > 0 else -32768)


AUTOPILOT_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
)


def autopilot_version(mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
    """Reports itself as PX4 v1.15.0 (release) so clients pick PX4 semantics."""
    px4_version = (1 << 24) | (15 << 16) | (0 << 8) | 255
    return mav.autopilot_version_encode(
        AUTOPILOT_CAPABILITIES, px4_version, px4_version, 0, 0,
        [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x4D50434631, [0] * 18,
    )

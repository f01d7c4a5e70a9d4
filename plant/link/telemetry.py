"""Telemetry messages built from what the emulated autopilot knows (its sensors), never from ground truth.

A plant streams a few hundred messages per simulated second, so framing is on the hot path: the messages built
here are pymavlink's own classes with a faster MAVLink 2 framing (``_fast_pack``: the same bytes, one struct
call and one CRC call instead of pymavlink's header object, bytearray growth and CRC object). Signed links,
MAVLink 1 and a missing ``fastcrc`` use pymavlink's framing unchanged. Euler angles are computed once per
attitude sample, not once per message.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightcore.frames import euler_zyx_from_wxyz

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


@dataclass
class TelemetrySnapshot:
    """The autopilot's view at one instant; the sim refreshes it every 10 ms block."""

    time_us: int = 0
    armed: bool = False
    custom_mode: int = 0
    landed_state: int = mavlink.MAV_LANDED_STATE_ON_GROUND
    system_status: int = mavlink.MAV_STATE_STANDBY
    sensors_healthy: bool = True
    q_frd_ned: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    omega_frd_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    att_time_us: int = 0
    pos_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    pos_time_us: int = 0
    vel_ned_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acc_frd_mps2: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -9.80665]))
    gyro_frd_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    imu_time_us: int = 0
    thrust_sp_norm: float = 0.0
    q_sp_frd_ned: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    battery_voltage_v: float = 16.2
    battery_remaining_pct: int = 100
    home: HomeLocation = field(default_factory=HomeLocation)
    unix_epoch_us: int = 0
    cpu_load: float = 0.0
    _euler_key: tuple[float, ...] = field(default=(), init=False, repr=False, compare=False)
    _euler: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), init=False, repr=False, compare=False)

    def euler_zyx_rad(self) -> tuple[float, float, float]:
        """Roll, pitch, yaw of ``q_frd_ned``, recomputed only when the attitude changed."""
        key = tuple(self.q_frd_ned.tolist()) if isinstance(self.q_frd_ned, np.ndarray) else tuple(self.q_frd_ned)
        if key != self._euler_key:
            self._euler_key = key
            self._euler = tuple(euler_zyx_from_wxyz(self.q_frd_ned).tolist())
        return self._euler


_HEADER_V2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


def _fast_pack(self: mavlink.MAVLink_message, mav: mavlink.MAVLink, crc_extra: int, payload: bytes,
               force_mavlink1: bool = False) -> bytes:  # fmt: skip
    """MAVLink_message._pack for unsigned MAVLink 2 (the bytes pymavlink produces, tested against it)."""
    if force_mavlink1 or mav.signing.sign_outgoing or mavlink.mcrf4xx is None:
        return mavlink.MAVLink_message._pack(self, mav, crc_extra, payload, force_mavlink1=force_mavlink1)
    body = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2 drops trailing zeros, keeps at least one byte
    msg_id = self._header.msgId
    frame = _HEADER_V2.pack(253, len(body), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, msg_id & 0xFFFF,
                            msg_id >> 16) + body  # fmt: skip
    crc = mavlink.mcrf4xx(frame[1:] + bytes((crc_extra,)))
    frame += _CRC.pack(crc)
    self._payload, self._crc, self._msgbuf = body, crc, bytearray(frame)
    return frame


def _fast(cls: type) -> Any:
    """``cls`` (a pymavlink message class) with the fast framing."""
    return type(cls.__name__, (cls,), {"_pack": _fast_pack})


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
    builder = _BUILDERS.get(msg_id)
    return None if builder is None else builder(s)


# One function per streamed message, found by id (a chain of 15 id comparisons cost more than most builders).
def _attitude(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    roll, pitch, yaw = s.euler_zyx_rad()
    w = _floats(s.omega_frd_radps)
    return _Attitude(s.att_time_us // 1000, roll, pitch, yaw, w[0], w[1], w[2])


def _attitude_quaternion(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    q, w = _floats(s.q_frd_ned), _floats(s.omega_frd_radps)
    return _AttitudeQuaternion(s.att_time_us // 1000, q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0] * 4)


def _local_position_ned(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    p, v = _floats(s.pos_ned_m), _floats(s.vel_ned_mps)
    return _LocalPositionNed(s.pos_time_us // 1000, p[0], p[1], p[2], v[0], v[1], v[2])


def _highres_imu(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    a, g = _floats(s.acc_frd_mps2), _floats(s.gyro_frd_radps)
    alt = s.home.alt_amsl_m - _floats(s.pos_ned_m)[2]
    pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
    return _HighresImu(
        s.imu_time_us, a[0], a[1], a[2], g[0], g[1], g[2], 0.21, 0.0, 0.42,
        pressure_hpa, 0.0, alt, 25.0, 0x1FFF, 0,
    )  # fmt: skip


def _global_position_int(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    p, v = _floats(s.pos_ned_m), _floats(s.vel_ned_mps)
    lat, lon, alt = s.home.ned_to_global(p)
    yaw = s.euler_zyx_rad()[2]
    hdg = round(math.degrees(yaw) % 360.0 * 100.0) % 36000
    return _GlobalPositionInt(
        s.time_us // 1000, lat, lon, alt, round(-p[2] * 1e3),
        _cms(v[0]), _cms(v[1]), _cms(v[2]), hdg,
    )  # fmt: skip


def _gps_raw_int(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    v = _floats(s.vel_ned_mps)
    lat, lon, alt = s.home.ned_to_global(_floats(s.pos_ned_m))
    speed = math.hypot(v[0], v[1])
    cog = int(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100) % 36000
    return _GpsRawInt(
        s.time_us, mavlink.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 70, 90, int(speed * 100), cog, 12,
        alt, 500, 800, 200, 0, 0,
    )  # fmt: skip


def _sys_status(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    health = SENSOR_BITS if s.sensors_healthy else SENSOR_BITS & ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
    return _SysStatus(
        SENSOR_BITS, SENSOR_BITS, health, int(s.cpu_load * 1000), int(s.battery_voltage_v * 1000),
        -1, s.battery_remaining_pct, 0, 0, 0, 0, 0, 0, 0, 0, 0,
    )  # fmt: skip


def _extended_sys_state(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    return _ExtendedSysState(mavlink.MAV_VTOL_STATE_UNDEFINED, s.landed_state)


def _battery_status(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    cell_mv = int(s.battery_voltage_v * 1000 / 4)
    voltages = [cell_mv] * 4 + [65535] * 6
    return _BatteryStatus(
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500, voltages, -1, -1, -1,
        s.battery_remaining_pct, 0, mavlink.MAV_BATTERY_CHARGE_STATE_OK, [0, 0, 0, 0], 0, 0,
    )  # fmt: skip


def _home_position(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    h = s.home
    return _HomePosition(
        round(h.lat_deg * 1e7), round(h.lon_deg * 1e7), round(h.alt_amsl_m * 1e3),
        0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, s.time_us,
    )  # fmt: skip


def _system_time(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    return _SystemTime(s.unix_epoch_us + s.time_us, s.time_us // 1000)


def _timesync(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    return _Timesync(0, s.time_us * 1000)


def _altitude(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    alt_rel = -_floats(s.pos_ned_m)[2]
    return _Altitude(s.time_us, alt_rel, s.home.alt_amsl_m + alt_rel, alt_rel, alt_rel, float("nan"), float("nan"))


def _vfr_hud(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    yaw = s.euler_zyx_rad()[2]
    p, v = _floats(s.pos_ned_m), _floats(s.vel_ned_mps)
    speed = math.hypot(v[0], v[1])
    return _VfrHud(
        speed, speed, int(math.degrees(yaw) % 360.0), int(s.thrust_sp_norm * 100), s.home.alt_amsl_m - p[2], -v[2],
    )  # fmt: skip


def _attitude_target(s: TelemetrySnapshot) -> mavlink.MAVLink_message:
    return _AttitudeTarget(s.time_us // 1000, 0b00000111, list(s.q_sp_frd_ned), 0.0, 0.0, 0.0, s.thrust_sp_norm)


_BUILDERS: dict[int, Callable[[TelemetrySnapshot], mavlink.MAVLink_message]] = {
    mavlink.MAVLINK_MSG_ID_ATTITUDE: _attitude,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _attitude_quaternion,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _local_position_ned,
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: _highres_imu,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _global_position_int,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: _gps_raw_int,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: _sys_status,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _extended_sys_state,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: _battery_status,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: _home_position,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: _system_time,
    mavlink.MAVLINK_MSG_ID_TIMESYNC: _timesync,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: _altitude,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: _vfr_hud,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: _attitude_target,
}


def _floats(x: Any) -> list[float]:
    """Python floats (numpy scalars make ``round`` and ``math`` ten times slower)."""
    return x.tolist() if isinstance(x, np.ndarray) else [float(c) for c in x]


def _cms(v_mps: float) -> int:
    return int(min(max(round(v_mps * 100.0), -32768), 32767))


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
    )  # fmt: skip

"""MAVLink state messages -> timestamped ENU / FLU measurements for the EKF, and ENU setpoints -> MAVLink.

This is the companion's only NED/FRD <-> ENU/FLU boundary; every conversion is ``flightcore.frames``.
Euler angles in ATTITUDE are FRD -> NED (aeronautical); the companion's are FLU -> ENU intrinsic Z-Y-X,
so they go through the quaternion (roll stays, pitch flips sign, yaw_enu = pi/2 - yaw_ned).
Times are the autopilot's boot clock in seconds (``time_boot_ms``, or ``time_usec`` for HIGHRES_IMU).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from flightcore.frames import (
    enu_to_ned,
    euler_zyx_from_wxyz,
    frd_to_flu,
    ned_to_enu,
    quat_flu_enu_to_frd_ned,
    quat_frd_ned_to_flu_enu,
    wrap_pi,
    wxyz_from_euler_zyx,
)

_Q_UNIT_TOL = 1e-2  # float32 on the wire; anything further off is a corrupt message, not rounding


class MeasurementError(ValueError):
    """A message that must not reach the estimator; the text names the message and field."""


class NonFiniteFieldError(MeasurementError):
    pass


@dataclass(frozen=True, slots=True)
class PositionMeasurement:
    t_s: float
    pos_enu_m: np.ndarray


@dataclass(frozen=True, slots=True)
class VelocityMeasurement:
    t_s: float
    vel_enu_mps: np.ndarray


@dataclass(frozen=True, slots=True)
class AttitudeMeasurement:
    t_s: float
    att_rad: np.ndarray  # [roll, pitch, yaw] of FLU -> ENU, intrinsic Z-Y-X
    q_flu_enu: np.ndarray  # [w, x, y, z]
    rates_flu_radps: np.ndarray


@dataclass(frozen=True, slots=True)
class ImuMeasurement:
    t_s: float
    acc_flu_mps2: np.ndarray  # specific force: +g along body up at rest
    gyro_flu_radps: np.ndarray


@dataclass(frozen=True, slots=True)
class AttitudeTargetMeasurement:
    """The autopilot's own attitude and thrust setpoint (ATTITUDE_TARGET): what its loops command while they fly
    our velocity targets, the input eq. 1 needs. A part its type_mask marks ignored is None."""

    t_s: float
    att_rad: np.ndarray | None  # [roll, pitch, yaw] of FLU -> ENU, intrinsic Z-Y-X
    thrust_norm: float | None  # normalised collective thrust, 0..1


Measurement = (PositionMeasurement | VelocityMeasurement | AttitudeMeasurement | ImuMeasurement
               | AttitudeTargetMeasurement)


def _vec(msg: Any, fields: Sequence[str]) -> np.ndarray:
    """The fields as an array; NonFiniteFieldError naming those that are not finite (checked on the Python
    floats: the same values, without a numpy scalar per element)."""
    values = [float(getattr(msg, f)) for f in fields]
    if not all(map(math.isfinite, values)):
        bad = [f for f, v in zip(fields, values, strict=True) if not math.isfinite(v)]
        raise NonFiniteFieldError(f"{msg.get_type()}.{', '.join(bad)} not finite")
    return np.array(values)


def _stamp_s(msg: Any) -> float:
    if msg.get_type() == "HIGHRES_IMU":
        return int(msg.time_usec) * 1e-6
    return int(msg.time_boot_ms) * 1e-3


def from_local_position_ned(msg: Any) -> tuple[PositionMeasurement] | tuple[PositionMeasurement, VelocityMeasurement]:
    """LOCAL_POSITION_NED -> ENU position and velocity, or the position alone when the velocity is not finite.

    A NaN velocity is "unknown", not corrupt: the autopilot has a position but no velocity (the plant's flow
    dropout; PX4 sends NaN for what its estimator does not have). The position is still good and is used.
    """
    t_s = _stamp_s(msg)
    pos = PositionMeasurement(t_s, ned_to_enu(_vec(msg, ("x", "y", "z"))))
    vel_ned_mps = np.array([float(msg.vx), float(msg.vy), float(msg.vz)])
    if not np.all(np.isfinite(vel_ned_mps)):
        return (pos,)
    return pos, VelocityMeasurement(t_s, ned_to_enu(vel_ned_mps))


def _attitude(t_s: float, q_frd_ned: np.ndarray, rates_frd_radps: np.ndarray) -> AttitudeMeasurement:
    q_flu_enu = quat_frd_ned_to_flu_enu(q_frd_ned)
    return AttitudeMeasurement(t_s, euler_zyx_from_wxyz(q_flu_enu), q_flu_enu, frd_to_flu(rates_frd_radps))


def from_attitude(msg: Any) -> AttitudeMeasurement:
    """ATTITUDE (roll, pitch, yaw of FRD -> NED) -> FLU -> ENU attitude."""
    roll, pitch, yaw = _vec(msg, ("roll", "pitch", "yaw"))
    rates_frd_radps = _vec(msg, ("rollspeed", "pitchspeed", "yawspeed"))
    return _attitude(_stamp_s(msg), wxyz_from_euler_zyx(roll, pitch, yaw), rates_frd_radps)


def _unit(q_wxyz: np.ndarray, field: str) -> np.ndarray:
    """A received quaternion, normalised; MeasurementError naming ``field`` when it is not a unit one."""
    norm = float(np.linalg.norm(q_wxyz))
    if abs(norm - 1.0) > _Q_UNIT_TOL:
        raise MeasurementError(f"{field} not a unit quaternion (|q| = {norm:.4f})")
    return q_wxyz / norm


def from_attitude_quaternion(msg: Any) -> AttitudeMeasurement:
    """ATTITUDE_QUATERNION (q1..q4 = w, x, y, z of FRD -> NED) -> FLU -> ENU attitude."""
    q_frd_ned = _unit(_vec(msg, ("q1", "q2", "q3", "q4")), "ATTITUDE_QUATERNION.q1..q4")
    rates_frd_radps = _vec(msg, ("rollspeed", "pitchspeed", "yawspeed"))
    return _attitude(_stamp_s(msg), q_frd_ned, rates_frd_radps)


def from_highres_imu(msg: Any) -> ImuMeasurement:
    """HIGHRES_IMU (body FRD, time_usec since boot) -> body FLU specific force and rates."""
    acc_frd_mps2 = _vec(msg, ("xacc", "yacc", "zacc"))
    gyro_frd_radps = _vec(msg, ("xgyro", "ygyro", "zgyro"))
    return ImuMeasurement(_stamp_s(msg), frd_to_flu(acc_frd_mps2), frd_to_flu(gyro_frd_radps))


def from_attitude_target(msg: Any) -> AttitudeTargetMeasurement:
    """ATTITUDE_TARGET (q of FRD -> NED, thrust 0..1) -> FLU -> ENU attitude setpoint and normalised thrust.

    The parts the type_mask marks ignored are None (and may be NaN on the wire); a used part that is not finite,
    a q that is not a unit quaternion or a thrust outside [0, 1] is refused."""
    mask = int(msg.type_mask)
    att = thrust = None
    if not mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
        q_frd_ned = np.array([float(c) for c in msg.q])
        if q_frd_ned.shape != (4,) or not np.all(np.isfinite(q_frd_ned)):
            raise NonFiniteFieldError("ATTITUDE_TARGET.q not finite")
        att = euler_zyx_from_wxyz(quat_frd_ned_to_flu_enu(_unit(q_frd_ned, "ATTITUDE_TARGET.q")))
    if not mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
        thrust = float(msg.thrust)
        if not math.isfinite(thrust):
            raise NonFiniteFieldError("ATTITUDE_TARGET.thrust not finite")
        if not 0.0 <= thrust <= 1.0:
            raise MeasurementError(f"ATTITUDE_TARGET.thrust {thrust:g} outside [0, 1]")
    return AttitudeTargetMeasurement(_stamp_s(msg), att, thrust)


def attitude_target_from_enu(att_cmd_rad: Sequence[float], thrust_norm: float) -> tuple[np.ndarray, float]:
    """The MPC's command (roll, pitch, yaw of FLU -> ENU; normalised thrust) as SET_ATTITUDE_TARGET's
    q (FRD -> NED, [w, x, y, z]) and thrust. ValueError on non-finite input or thrust outside [0, 1]."""
    att = np.asarray(att_cmd_rad, dtype=float)
    if att.shape != (3,) or not np.all(np.isfinite(att)):
        raise ValueError(f"att_cmd_rad must be 3 finite angles [roll, pitch, yaw], got {att_cmd_rad!r}")
    thrust = float(thrust_norm)
    if not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
        raise ValueError(f"thrust_norm must be finite and in [0, 1], got {thrust_norm!r}")
    q_flu_enu = wxyz_from_euler_zyx(*att)
    return quat_flu_enu_to_frd_ned(q_flu_enu), thrust


def velocity_target_from_enu(vel_enu_mps: Sequence[float], yaw_enu_rad: float) -> tuple[np.ndarray, float]:
    """A velocity command (ENU, m/s) and heading (ENU yaw: 0 east, counter-clockwise) as
    SET_POSITION_TARGET_LOCAL_NED's velocity (NED) and yaw (NED: 0 north, clockwise), in [-pi, pi).
    ValueError on non-finite input."""
    vel = np.asarray(vel_enu_mps, dtype=float)
    if vel.shape != (3,) or not np.all(np.isfinite(vel)) or not math.isfinite(float(yaw_enu_rad)):
        raise ValueError(f"a velocity target needs 3 finite velocities and a finite yaw, got {vel_enu_mps!r}, "
                         f"{yaw_enu_rad!r}")
    return enu_to_ned(vel), float(wrap_pi(0.5 * math.pi - float(yaw_enu_rad)))


_DECODERS: dict[str, Callable[[Any], Any]] = {
    "LOCAL_POSITION_NED": from_local_position_ned,
    "ATTITUDE": lambda m: (from_attitude(m),),
    "ATTITUDE_QUATERNION": lambda m: (from_attitude_quaternion(m),),
    "HIGHRES_IMU": lambda m: (from_highres_imu(m),),
    "ATTITUDE_TARGET": lambda m: (from_attitude_target(m),),
}
MESSAGE_TYPES = tuple(_DECODERS)


@dataclass(slots=True)
class DecoderStats:
    accepted: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    non_finite: int = 0
    invalid: int = 0
    time_resets: int = 0
    ignored: int = 0
    velocity_unknown: int = 0  # LOCAL_POSITION_NED with a non-finite velocity: its position alone was used


class MeasurementDecoder:
    """Per stream (source, message type): drops repeated and older stamps (UDP reorders, links duplicate),
    rejects non-finite or corrupt messages (a non-finite velocity alone drops only the velocity: "unknown"),
    and treats a step back of more than ``time_reset_s`` as the autopilot restarting: all streams start afresh
    and ``on_time_reset(old_t_s, new_t_s)`` is called."""

    def __init__(
        self, *, time_reset_s: float = 1.0, on_time_reset: Callable[[float, float], None] | None = None
    ) -> None:
        if not (math.isfinite(time_reset_s) and time_reset_s > 0.0):
            raise ValueError(f"time_reset_s must be > 0, got {time_reset_s!r}")
        self.time_reset_s = float(time_reset_s)
        self.on_time_reset = on_time_reset
        self.stats = DecoderStats()
        self._last_t_s: dict[tuple[int, int, str], float] = {}

    def reset(self) -> None:
        self._last_t_s.clear()

    def decode(self, msg: Any) -> list[Measurement]:
        """The measurements in ``msg`` (empty if it is not a state message or was dropped)."""
        mtype = msg.get_type()
        decoder = _DECODERS.get(mtype)
        if decoder is None:
            self.stats.ignored += 1
            return []
        try:
            t_s = _stamp_s(msg)
        except (TypeError, ValueError, AttributeError):
            self.stats.invalid += 1
            return []
        key = (msg.get_srcSystem(), msg.get_srcComponent(), mtype)
        last_t_s = self._last_t_s.get(key)
        if last_t_s is not None and t_s <= last_t_s:
            if t_s == last_t_s:
                self.stats.duplicates += 1
                return []
            if last_t_s - t_s <= self.time_reset_s:
                self.stats.out_of_order += 1
                return []
            self.stats.time_resets += 1
            self._last_t_s.clear()
            if self.on_time_reset is not None:
                self.on_time_reset(last_t_s, t_s)
        try:
            out = list(decoder(msg))
        except NonFiniteFieldError:
            self.stats.non_finite += 1
            return []
        except (MeasurementError, TypeError, ValueError, AttributeError):
            self.stats.invalid += 1
            return []
        self._last_t_s[key] = t_s
        self.stats.accepted += 1
        if mtype == "LOCAL_POSITION_NED" and len(out) == 1:
            self.stats.velocity_unknown += 1
        return out

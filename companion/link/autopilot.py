"""Autopilot profiles: what differs between PX4 and ArduCopter for an attitude + thrust offboard controller.

Chosen from HEARTBEAT.autopilot, as MAVSDK does. A profile only builds messages and reads heartbeats; the
:class:`~companion.link.connection.MavlinkLink` sends them. :func:`configure_autopilot` applies a profile's
parameter requirements and stream rates over a link.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.link.connection import IGNORE_BODY_RATES
from flightcore import px4

if TYPE_CHECKING:
    from companion.link.connection import MavlinkLink

MULTIROTOR_TYPES = frozenset(
    {
        mavlink2.MAV_TYPE_QUADROTOR,
        mavlink2.MAV_TYPE_COAXIAL,
        mavlink2.MAV_TYPE_HEXAROTOR,
        mavlink2.MAV_TYPE_OCTOROTOR,
        mavlink2.MAV_TYPE_TRICOPTER,
        mavlink2.MAV_TYPE_DODECAROTOR,
        mavlink2.MAV_TYPE_DECAROTOR,
    }
)
_ARM_FORCE_MAGIC = (
    21196.0  # MAV_CMD_COMPONENT_ARM_DISARM param2: arm/disarm despite checks (PX4 and ArduPilot)
)


class UnsupportedAutopilotError(ValueError):
    """The heartbeat is from an autopilot / vehicle type the companion cannot fly."""


class AutopilotConfigError(RuntimeError):
    """The autopilot's parameters make attitude + thrust offboard unsafe; names the parameter."""


class HeartbeatLike(Protocol):
    autopilot: int
    type: int
    base_mode: int
    custom_mode: int


@dataclass(frozen=True, slots=True)
class CommandSpec:
    """A COMMAND_LONG to send: ``await link.command_long(spec.command, spec.params)``."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    description: str


@dataclass(frozen=True, slots=True)
class StreamRequest:
    msg_id: int
    name: str
    rate_hz: float


@dataclass(frozen=True, slots=True)
class ParamRequirement:
    """Bits that must be set in an integer parameter before the companion may fly."""

    name: str
    param_type: int
    set_bits: int
    reason: str

    def satisfied(self, value: float) -> bool:
        return math.isfinite(value) and (int(value) & self.set_bits) == self.set_bits

    def patched(self, value: float) -> int:
        """The value with the required bits added and every other bit kept."""
        return (int(value) if math.isfinite(value) else 0) | self.set_bits


def _set_mode(base_mode: int, custom: float, sub: float, what: str) -> CommandSpec:
    return CommandSpec(
        mavlink2.MAV_CMD_DO_SET_MODE, (float(base_mode), custom, sub, 0.0, 0.0, 0.0, 0.0), what
    )


def _rates(defaults: Mapping[str, float], overrides: Mapping[str, float] | None) -> tuple[StreamRequest, ...]:
    merged = dict(defaults)
    for name, rate_hz in (overrides or {}).items():
        if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz >= 0.0):
            raise ValueError(f"stream rate for {name} must be finite and >= 0 Hz, got {rate_hz!r}")
        merged[name] = float(rate_hz)
    out = []
    for name, rate_hz in merged.items():
        msg_id = getattr(mavlink2, f"MAVLINK_MSG_ID_{name}", None)
        if msg_id is None:
            raise ValueError(f"stream {name!r} is not a MAVLink message name")
        out.append(StreamRequest(int(msg_id), name, float(rate_hz)))
    return tuple(out)


# Streams the EKF and the mission logic read, at the rates a mocap + flow + IMU vehicle delivers them, and the
# streams PX4 sends an onboard link by default that nothing here reads (0 Hz: stopped): the EKF takes position
# and velocity from LOCAL_POSITION_NED and attitude from ATTITUDE (eq. 2), no IMU samples, no GPS. Every message
# received is parsed and logged, so these unread streams (~330 messages/s) cost a lockstep flight about a fifth
# of its CPU, and a serial link its bandwidth. Override per flight with the mission's ``stream_rates_hz`` (e.g.
# ``{HIGHRES_IMU: 100}`` to have the IMU in the log).
DEFAULT_STREAM_RATES_HZ: Mapping[str, float] = {
    "ATTITUDE": 50.0,
    "LOCAL_POSITION_NED": 50.0,
    "EXTENDED_SYS_STATE": 5.0,
    "SYS_STATUS": 2.0,
    "ATTITUDE_QUATERNION": 0.0,
    "HIGHRES_IMU": 0.0,
    "GLOBAL_POSITION_INT": 0.0,
    "GPS_RAW_INT": 0.0,
    "ALTITUDE": 0.0,
    "VFR_HUD": 0.0,
    "ATTITUDE_TARGET": 0.0,
}


def check_stream_rates(rates_hz: Mapping[str, float]) -> None:
    """Raise ValueError naming the stream if a rate override is not a MAVLink message at a finite rate >= 0."""
    _rates({}, rates_hz)


class AutopilotProfile(Protocol):
    name: str
    thrust_semantics: str
    attitude_target_type_mask: int
    setpoint_stream_required_before_offboard: bool
    param_bytewise: bool

    def offboard_mode_command(self) -> CommandSpec: ...
    def hold_mode_command(self) -> CommandSpec: ...
    def land_command(self) -> CommandSpec: ...
    def arm_command(self, arm: bool, *, force: bool = False) -> CommandSpec: ...
    def is_offboard(self, heartbeat: HeartbeatLike) -> bool: ...
    def is_landing(self, heartbeat: HeartbeatLike) -> bool: ...
    def mode_name(self, heartbeat: HeartbeatLike) -> str: ...
    def armed(self, heartbeat: HeartbeatLike) -> bool: ...
    def stream_requests(self) -> tuple[StreamRequest, ...]: ...
    def param_requirements(self) -> tuple[ParamRequirement, ...]: ...
    def check_params(self, values: Mapping[str, float]) -> None: ...


@dataclass
class _Common:
    rates_hz: Mapping[str, float] | None = None
    attitude_target_type_mask: int = IGNORE_BODY_RATES

    def armed(self, heartbeat: HeartbeatLike) -> bool:
        return bool(heartbeat.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)

    def arm_command(self, arm: bool, *, force: bool = False) -> CommandSpec:
        return CommandSpec(
            mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
            (1.0 if arm else 0.0, _ARM_FORCE_MAGIC if force else 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            ("arm" if arm else "disarm") + (" (forced)" if force else ""),
        )

    def stream_requests(self) -> tuple[StreamRequest, ...]:
        return _rates(DEFAULT_STREAM_RATES_HZ, self.rates_hz)

    def param_requirements(self) -> tuple[ParamRequirement, ...]:
        return ()

    def check_params(self, values: Mapping[str, float]) -> None:
        for req in self.param_requirements():
            value = values.get(req.name)
            if value is None or not req.satisfied(value):
                raise AutopilotConfigError(
                    f"{req.name} = {value} lacks bits 0x{req.set_bits:x}: {req.reason}; refusing to fly"
                )


@dataclass
class PX4Profile(_Common):
    """PX4: OFFBOARD custom main mode 6, Hold = AUTO.LOITER, SET_ATTITUDE_TARGET.thrust is normalised
    collective thrust (``thrust_n = u * T_max``), integer params packed bytewise."""

    name: str = "PX4"
    thrust_semantics: str = (
        "SET_ATTITUDE_TARGET.thrust in [0, 1] is normalised collective thrust, linear in newtons "
        "(thrust_n = u * T_max, hover at MPC_THR_HOVER)"
    )
    setpoint_stream_required_before_offboard: bool = True
    param_bytewise: bool = True

    def offboard_mode_command(self) -> CommandSpec:
        return _set_mode(
            mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(px4.MainMode.OFFBOARD), 0.0, "PX4 OFFBOARD"
        )

    def hold_mode_command(self) -> CommandSpec:
        return _set_mode(
            mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            float(px4.MainMode.AUTO),
            float(px4.AutoSubMode.LOITER),
            "PX4 AUTO.LOITER (Hold)",
        )

    def land_command(self) -> CommandSpec:
        return _set_mode(
            mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            float(px4.MainMode.AUTO),
            float(px4.AutoSubMode.LAND),
            "PX4 AUTO.LAND",
        )

    def is_offboard(self, heartbeat: HeartbeatLike) -> bool:
        main, _ = px4.decode_custom_mode(heartbeat.custom_mode)
        return bool(heartbeat.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and (
            main == px4.MainMode.OFFBOARD
        )

    def is_landing(self, heartbeat: HeartbeatLike) -> bool:
        """AUTO.LAND (a commanded or failsafe landing): the companion does not take over low down."""
        main, sub = px4.decode_custom_mode(heartbeat.custom_mode)
        return bool(heartbeat.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and (
            main == px4.MainMode.AUTO and sub == px4.AutoSubMode.LAND
        )

    def mode_name(self, heartbeat: HeartbeatLike) -> str:
        return px4.mode_name(heartbeat.custom_mode)


# ArduCopter custom modes (ArduCopter/mode.h), the ones this profile commands or accepts.
COPTER_LOITER = 5
COPTER_GUIDED = 4
COPTER_LAND = 9
COPTER_GUIDED_NOGPS = 20
GUID_OPTIONS_THRUST_AS_THRUST = 1 << 3


@dataclass
class ArduCopterProfile(_Common):
    """ArduCopter: GUIDED (or GUIDED_NOGPS) takes SET_ATTITUDE_TARGET; LOITER holds, LAND lands.

    ArduCopter reads SET_ATTITUDE_TARGET.thrust as a climb-rate demand unless GUID_OPTIONS bit 3 is set,
    so :meth:`check_params` refuses to fly attitude + thrust without it.
    """

    guided_nogps: bool = False
    name: str = "ArduCopter"
    thrust_semantics: str = (
        "with GUID_OPTIONS bit 3 set, SET_ATTITUDE_TARGET.thrust in [0, 1] is normalised thrust (through "
        "MOT_THST_EXPO, so only near-linear if that is 0); without it, thrust is a climb-rate demand "
        "(0.5 = hold altitude)"
    )
    setpoint_stream_required_before_offboard: bool = False
    param_bytewise: bool = False

    def offboard_mode_command(self) -> CommandSpec:
        mode = COPTER_GUIDED_NOGPS if self.guided_nogps else COPTER_GUIDED
        return _set_mode(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(mode), 0.0, self._name_of(mode))

    def hold_mode_command(self) -> CommandSpec:
        return _set_mode(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(COPTER_LOITER), 0.0, "LOITER")

    def land_command(self) -> CommandSpec:
        return _set_mode(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(COPTER_LAND), 0.0, "LAND")

    def is_offboard(self, heartbeat: HeartbeatLike) -> bool:
        return bool(heartbeat.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and (
            heartbeat.custom_mode in (COPTER_GUIDED, COPTER_GUIDED_NOGPS)
        )

    def is_landing(self, heartbeat: HeartbeatLike) -> bool:
        return bool(heartbeat.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and (
            heartbeat.custom_mode == COPTER_LAND
        )

    def mode_name(self, heartbeat: HeartbeatLike) -> str:
        return self._name_of(heartbeat.custom_mode, heartbeat.type)

    @staticmethod
    def _name_of(mode: int, mav_type: int = mavlink2.MAV_TYPE_QUADROTOR) -> str:
        names = mavutil.mode_mapping_bynumber(mav_type) or mavutil.mode_mapping_acm
        return names.get(mode, f"MODE_{mode}")

    def param_requirements(self) -> tuple[ParamRequirement, ...]:
        return (
            ParamRequirement(
                "GUID_OPTIONS",
                mavlink2.MAV_PARAM_TYPE_INT32,
                GUID_OPTIONS_THRUST_AS_THRUST,
                "without bit 3 ArduCopter reads SET_ATTITUDE_TARGET.thrust as a climb rate",
            ),
        )


def select_profile(heartbeat: HeartbeatLike, **options: Any) -> PX4Profile | ArduCopterProfile:
    """The profile for the autopilot that sent ``heartbeat`` (a HEARTBEAT or an AutopilotInfo)."""
    vehicle = mavlink2.enums["MAV_TYPE"].get(heartbeat.type)
    vehicle_name = vehicle.name if vehicle is not None else str(heartbeat.type)
    if heartbeat.type not in MULTIROTOR_TYPES:
        raise UnsupportedAutopilotError(
            f"HEARTBEAT.type {vehicle_name}: the companion flies multirotors only "
            f"(supported: {sorted(MULTIROTOR_TYPES)})"
        )
    if heartbeat.autopilot == mavlink2.MAV_AUTOPILOT_PX4:
        return PX4Profile(**options)
    if heartbeat.autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ArduCopterProfile(**options)
    pilot = mavlink2.enums["MAV_AUTOPILOT"].get(heartbeat.autopilot)
    raise UnsupportedAutopilotError(
        f"HEARTBEAT.autopilot {pilot.name if pilot else heartbeat.autopilot} is not supported "
        "(supported: MAV_AUTOPILOT_PX4, MAV_AUTOPILOT_ARDUPILOTMEGA)"
    )


@dataclass
class ConfigureReport:
    params: dict[str, float] = field(default_factory=dict)
    param_writes: dict[str, float] = field(default_factory=dict)
    stream_results: dict[str, int] = field(default_factory=dict)


async def configure_autopilot(
    link: MavlinkLink, profile: AutopilotProfile, *, request_streams: bool = True
) -> ConfigureReport:
    """Make the autopilot ready for this companion: required parameter bits (read, OR in, write, verify
    the echo), then the message streams. Raises AutopilotConfigError if a requirement does not stick."""
    report = ConfigureReport()
    for req in profile.param_requirements():
        value = await link.param_get(req.name, bytewise=profile.param_bytewise)
        if not req.satisfied(value):
            value = await link.param_set(
                req.name, float(req.patched(value)), req.param_type, bytewise=profile.param_bytewise
            )
            report.param_writes[req.name] = value
        report.params[req.name] = value
    profile.check_params(report.params)
    if request_streams:
        for stream in profile.stream_requests():
            report.stream_results[stream.name] = await link.set_message_interval(
                stream.msg_id, stream.rate_hz
            )
    return report

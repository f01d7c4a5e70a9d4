"""Autopilot profiles: what differs between PX4 and ArduCopter for an attitude + thrust offboard controller.

Chosen from HEARTBEAT.autopilot, as MAVSDK does. A profile is the one place per autopilot family for:

* modes: the offboard mode, Hold, Land, and the order of arming and the mode switch
  (PX4 arms, then OFFBOARD once the setpoint stream runs; ArduCopter switches to GUIDED first, then arms:
  it does not arm in LAND, where every flight leaves it);
* readiness (:class:`Readiness`): what the autopilot must report before the companion arms (position,
  SYS_STATUS pre-arm bit, ArduPilot's EKF_STATUS_REPORT flags), with its STATUSTEXT reasons;
* the motors' start (``motor_start_delay_s``: ArduCopter's 2 s arming delay plus MOT_SPOOL_TIME) and what may
  be streamed when (``stream_before_control``: PX4 ignores setpoints outside OFFBOARD and wants the stream
  first; ArduCopter obeys them in GUIDED, so nothing goes out before the companion has control);
* the hover thrust parameter that calibrates the linear thrust map (``MPC_THR_HOVER``, ``MOT_THST_HOVER``);
* parameters written at connect (each recorded as a :class:`ParamWrite`, restored by :func:`restore_params`)
  and read for its timing (``timing_params``);
* the message streams it can send, and whether its LOCAL_POSITION_NED is its own estimator's output
  (``fused_local_position``, for ``estimation.source: auto``).

A profile only builds messages and reads heartbeats; the :class:`~companion.link.connection.MavlinkLink`
sends them. :func:`configure_autopilot` applies a profile's parameters and stream rates over a link.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.link.connection import CommandTimeoutError, LinkError
from flightcore import px4
from flightcore.mavlink_streams import check_stream_rate, stream_message_id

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
# ArduCopter SITL: no position until its EKF origin is set (~42 s after the first connection), arming refused for
# ~25 s after boot: the companion waits this long (wall seconds; `run --ready-timeout`) for readiness.
READY_TIMEOUT_S = 120.0
HOVER_THRUST_WARN_FRACTION = 0.10  # the autopilot's hover thrust this far from the model's is worth a warning
_PARAM_PROBE_TIMEOUT_S = 0.3  # a parameter that may not exist (renamed across versions) is asked briefly
_PARAM_PROBE_RETRIES = 1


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


@dataclass(frozen=True, slots=True)
class ParamSetting:
    """A parameter the companion sets at connect for its own flight and restores at the end.

    ``names``: the first one the autopilot answers is used (ArduPilot renamed SYSID_MYGCS to MAV_GCS_SYSID).
    ``wanted(current) -> value | None``: what to write given the current value (None: leave it as it is).
    ``optional``: an autopilot without any of the names is flown all the same (the setting is reported).
    """

    names: tuple[str, ...]
    param_type: int
    reason: str
    wanted: Callable[[float], float | None]
    optional: bool = True


@dataclass(frozen=True, slots=True)
class ParamWrite:
    """One parameter write the companion made: what it was, what it became, why (an event in the log)."""

    name: str
    old_value: float
    new_value: float
    param_type: int
    reason: str

    def describe(self) -> str:
        return f"{self.name} {_fmt(self.old_value)} -> {_fmt(self.new_value)} ({self.reason})"


def _fmt(value: float) -> str:
    return f"{value:g}" if math.isfinite(value) else str(value)


def _set_mode(base_mode: int, custom: float, sub: float, what: str) -> CommandSpec:
    return CommandSpec(
        mavlink2.MAV_CMD_DO_SET_MODE, (float(base_mode), custom, sub, 0.0, 0.0, 0.0, 0.0), what
    )


def _rates(defaults: Mapping[str, float], overrides: Mapping[str, float] | None) -> tuple[StreamRequest, ...]:
    merged = dict(defaults)
    for name, rate_hz in (overrides or {}).items():
        merged[name] = check_stream_rate(name, rate_hz)
    return tuple(StreamRequest(stream_message_id(name), name, float(rate_hz)) for name, rate_hz in merged.items())


# The autopilot's own attitude and thrust setpoint: eq. 1's input while its loops fly our velocity targets
# (companion.flight.inputs, ``feed_autopilot_flown``), at the plant's default rate (PX4's on an onboard link).
ATTITUDE_TARGET_RATE_HZ = 10.0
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
    "ATTITUDE_TARGET": ATTITUDE_TARGET_RATE_HZ,
}
# ArduCopter sends nothing but HEARTBEAT until streams are asked for, and answers a SET_MESSAGE_INTERVAL for a
# message it has no ap_message for with "No ap_message for mavlink id (N)" (ALTITUDE, 141): only what it can
# send is asked (GCS_Common.cpp, mavlink_id_to_ap_message_id), EKF_STATUS_REPORT added for readiness.
ARDUPILOT_STREAM_RATES_HZ: Mapping[str, float] = {
    "ATTITUDE": 50.0,
    "LOCAL_POSITION_NED": 50.0,
    "EXTENDED_SYS_STATE": 5.0,
    "SYS_STATUS": 2.0,
    "EKF_STATUS_REPORT": 2.0,
    "ATTITUDE_QUATERNION": 0.0,
    "HIGHRES_IMU": 0.0,
    "GLOBAL_POSITION_INT": 0.0,
    "GPS_RAW_INT": 0.0,
    "VFR_HUD": 0.0,
    "ATTITUDE_TARGET": ATTITUDE_TARGET_RATE_HZ,
}
ARDUPILOT_STREAMABLE = frozenset(
    {
        "HEARTBEAT", "HOME_POSITION", "GPS_GLOBAL_ORIGIN", "SYS_STATUS", "POWER_STATUS", "MEMINFO",
        "NAV_CONTROLLER_OUTPUT", "MISSION_CURRENT", "SERVO_OUTPUT_RAW", "RC_CHANNELS", "RC_CHANNELS_RAW",
        "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "HIGHRES_IMU", "SCALED_PRESSURE",
        "SCALED_PRESSURE2", "SCALED_PRESSURE3", "GPS_RAW_INT", "GPS2_RAW", "SYSTEM_TIME", "FENCE_STATUS",
        "SIMSTATE", "AHRS", "AHRS2", "ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT",
        "LOCAL_POSITION_NED", "VFR_HUD", "WIND", "RANGEFINDER", "DISTANCE_SENSOR", "OPTICAL_FLOW",
        "EKF_STATUS_REPORT", "PID_TUNING", "VIBRATION", "ATTITUDE_TARGET", "POSITION_TARGET_GLOBAL_INT",
        "POSITION_TARGET_LOCAL_NED", "BATTERY_STATUS", "EXTENDED_SYS_STATE", "AUTOPILOT_VERSION",
        "ESC_TELEMETRY_1_TO_4",
    }
)


# ---- readiness ----------------------------------------------------------------------------------------------

# EKF_STATUS_REPORT flags ArduCopter's EKF must report before the companion arms: the attitude, both velocities
# and a position (relative horizontal is enough: the companion flies in the local frame), and not uninitialised.
ARDUPILOT_EKF_READY_FLAGS = (
    mavlink2.EKF_ATTITUDE | mavlink2.EKF_VELOCITY_HORIZ | mavlink2.EKF_VELOCITY_VERT | mavlink2.EKF_POS_HORIZ_REL
    | mavlink2.EKF_POS_VERT_ABS
)
_STATUSTEXT_CHUNK = 50


@dataclass
class Readiness:
    """What the autopilot says about being ready to fly, from its own messages (fed by :meth:`on_message`).

    ``missing(have_state)`` lists what is not there yet, in words for the progress line and the log:
    no position / attitude (the companion's EKF has not started), SYS_STATUS's PREARM_CHECK bit clear (with the
    autopilot's last pre-arm STATUSTEXT), ArduPilot's EKF flags short of ``ekf_flags_required``. A check the
    autopilot never reports (no SYS_STATUS, no EKF_STATUS_REPORT) is not waited for: arming answers it.
    """

    ekf_flags_required: int = 0
    sys_present: int | None = None
    sys_health: int | None = None
    ekf_flags: int | None = None
    last_prearm_text: str = ""
    last_text: str = ""
    _chunks: dict[int, list[str]] = field(default_factory=dict)

    def on_message(self, msg: Any) -> str | None:
        """Update from SYS_STATUS / EKF_STATUS_REPORT / STATUSTEXT; a whole STATUSTEXT (chunks joined) is
        returned, for the caller to log as an event. (The landed state is the vehicle status's.)"""
        kind = msg.get_type()
        if kind == "SYS_STATUS":
            self.sys_present = int(msg.onboard_control_sensors_present)
            self.sys_health = int(msg.onboard_control_sensors_health)
        elif kind == "EKF_STATUS_REPORT":
            self.ekf_flags = int(msg.flags)
        elif kind == "STATUSTEXT":
            text = self._assemble(msg)
            if text:
                self.last_text = text
                lowered = text.lower()
                if lowered.startswith(("prearm", "arm:", "preflight")) or "not ready" in lowered:
                    self.last_prearm_text = text
            return text
        return None

    def _assemble(self, msg: Any) -> str | None:
        raw = msg.text
        text = raw.decode("utf-8", "replace") if isinstance(raw, bytes | bytearray) else str(raw)
        text = text.split("\x00", 1)[0]
        chunk_id = int(getattr(msg, "id", 0) or 0)
        if chunk_id == 0:
            return text.strip() or None
        parts = self._chunks.setdefault(chunk_id, [])
        parts.append(text)
        if len(text) < _STATUSTEXT_CHUNK or len(parts) > 20:
            return "".join(self._chunks.pop(chunk_id)).strip() or None
        return None

    @property
    def prearm_reported(self) -> bool:
        return self.sys_present is not None and bool(self.sys_present & mavlink2.MAV_SYS_STATUS_PREARM_CHECK)

    @property
    def prearm_ok(self) -> bool:
        """SYS_STATUS's PREARM_CHECK health bit (True if the autopilot does not report it)."""
        if not self.prearm_reported or self.sys_health is None:
            return True
        return bool(self.sys_health & mavlink2.MAV_SYS_STATUS_PREARM_CHECK)

    @property
    def ekf_ok(self) -> bool:
        if not self.ekf_flags_required or self.ekf_flags is None:
            return True
        flags = self.ekf_flags
        return (flags & self.ekf_flags_required) == self.ekf_flags_required and not flags & mavlink2.EKF_UNINITIALIZED

    def missing(self, have_position: bool, have_attitude: bool, prearm: bool = True) -> list[str]:
        """``prearm`` False leaves the pre-arm bit out: a profile that switches mode before arming reads it
        after the switch (a vehicle in a mode it cannot arm in may report its checks failing until then)."""
        out = []
        if not have_position:
            out.append("no position (LOCAL_POSITION_NED)")
        if not have_attitude:
            out.append("no attitude (ATTITUDE)")
        if not self.ekf_ok:
            short = self.ekf_flags_required & ~(self.ekf_flags or 0)
            out.append(f"autopilot EKF not ready (EKF_STATUS_REPORT flags 0x{self.ekf_flags or 0:x}, "
                       f"lacking 0x{short:x})")
        if prearm and not self.prearm_ok:
            why = f": {self.last_prearm_text}" if self.last_prearm_text else ""
            out.append(f"pre-arm checks failing (SYS_STATUS){why}")
        return out


# ---- profiles -----------------------------------------------------------------------------------------------


class AutopilotProfile(Protocol):
    name: str
    thrust_semantics: str
    setpoint_stream_required_before_offboard: bool
    stream_before_control: bool
    mode_before_arming: bool
    param_bytewise: bool
    hover_thrust_param: str
    motor_start_delay_s: float
    timing_params: tuple[str, ...]  # read at connect for note_params (ArduCopter's MOT_SPOOL_TIME)
    fused_local_position: bool | None  # its LOCAL_POSITION_NED is its own estimator's output (None: data decides)

    def offboard_mode_command(self) -> CommandSpec: ...
    def hold_mode_command(self) -> CommandSpec: ...
    def land_command(self) -> CommandSpec: ...
    def arm_command(self, arm: bool, *, force: bool = False) -> CommandSpec: ...
    def is_offboard(self, heartbeat: HeartbeatLike) -> bool: ...
    def is_landing(self, heartbeat: HeartbeatLike) -> bool: ...
    def mode_name(self, heartbeat: HeartbeatLike) -> str: ...
    def armed(self, heartbeat: HeartbeatLike) -> bool: ...
    def stream_requests(self) -> tuple[StreamRequest, ...]: ...
    def skipped_streams(self) -> tuple[str, ...]: ...
    def param_requirements(self) -> tuple[ParamRequirement, ...]: ...
    def param_settings(self, companion_sysid: int) -> tuple[ParamSetting, ...]: ...
    def check_params(self, values: Mapping[str, float]) -> None: ...
    def readiness(self) -> Readiness: ...
    def note_params(self, values: Mapping[str, float]) -> None: ...


@dataclass
class _Common:
    rates_hz: Mapping[str, float] | None = None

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

    def skipped_streams(self) -> tuple[str, ...]:
        """Mission stream overrides this autopilot cannot send (left out of ``stream_requests``)."""
        return ()

    def param_requirements(self) -> tuple[ParamRequirement, ...]:
        return ()

    def param_settings(self, companion_sysid: int) -> tuple[ParamSetting, ...]:
        return ()

    def readiness(self) -> Readiness:
        return Readiness()

    def note_params(self, values: Mapping[str, float]) -> None:
        """Parameters read at connect that shape the profile's timing (ArduCopter's MOT_SPOOL_TIME)."""

    def check_params(self, values: Mapping[str, float]) -> None:
        for req in self.param_requirements():
            value = values.get(req.name)
            if value is None or not req.satisfied(value):
                raise AutopilotConfigError(
                    f"{req.name} = {value} lacks bits 0x{req.set_bits:x}: {req.reason}; refusing to fly"
                )


@dataclass
class PX4Profile(_Common):
    """PX4: stream setpoints, arm, then OFFBOARD (custom main mode 6); Hold = AUTO.LOITER, Land = AUTO.LAND.

    SET_ATTITUDE_TARGET.thrust is normalised collective thrust (``thrust_n = u * T_max``, hover at
    MPC_THR_HOVER), integer params packed bytewise. Outside OFFBOARD setpoints are ignored, so the stream may
    (must) run before the switch. A companion that stops streaming is caught by PX4's offboard-loss failsafe
    (COM_OF_LOSS_T, then COM_OBL_RC_ACT: hold, then land), so nothing is written to its parameters.
    """

    name: str = "PX4"
    thrust_semantics: str = (
        "SET_ATTITUDE_TARGET.thrust in [0, 1] is normalised collective thrust, linear in newtons "
        "(thrust_n = u * T_max, hover at MPC_THR_HOVER)"
    )
    setpoint_stream_required_before_offboard: bool = True
    stream_before_control: bool = True
    mode_before_arming: bool = False
    param_bytewise: bool = True
    hover_thrust_param: str = "MPC_THR_HOVER"
    motor_start_delay_s: float = 0.0  # thrust follows the command from arming (measured motion covers the rest)
    timing_params: tuple[str, ...] = ()
    fused_local_position: bool | None = None  # may pass motion capture through (or be our plant): data decides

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
COPTER_STABILIZE = 0
COPTER_GUIDED = 4
COPTER_LOITER = 5
COPTER_RTL = 6
COPTER_LAND = 9
COPTER_BRAKE = 17
COPTER_GUIDED_NOGPS = 20
GUID_OPTIONS_THRUST_AS_THRUST = 1 << 3
COPTER_ARMING_DELAY_S = 2.0  # ArduCopter/config.h ARMING_DELAY_SEC: motors held at minimum after arming
COPTER_SPOOL_TIME_S = 0.5  # MOT_SPOOL_TIME default: the ramp from spin-armed to full range
FS_GCS_DISABLED = 0
FS_GCS_ALWAYS_LAND = 5  # ArduCopter/defines.h FS_GCS_ENABLED_ALWAYS_LAND
FS_GCS_CONTINUE_MISSION = 2  # removed in 4.0 (pre-arm fails with it): replaced like "disabled"
GCS_SYSID_PARAMS = ("MAV_GCS_SYSID", "SYSID_MYGCS")  # 4.7 renamed SYSID_MYGCS (ArduCopter/Parameters.cpp)


@dataclass
class ArduCopterProfile(_Common):
    """ArduCopter: GUIDED (or GUIDED_NOGPS) takes SET_ATTITUDE_TARGET; BRAKE holds, LAND lands.

    * Sequence: GUIDED first, then arm (ArduCopter arms in GUIDED, never in LAND where a flight leaves it),
      arming retried while its pre-arm checks settle; the motors idle for the 2 s arming delay and spool up
      for MOT_SPOOL_TIME, so the take-off starts after ``motor_start_delay_s``.
    * Streams: nothing before the companion has control (GUIDED obeys every setpoint it is sent, also while
      the companion is still preparing); only messages ArduCopter can send are asked for.
    * Hold: BRAKE, which stops and holds position and altitude without a pilot (LOITER takes its climb rate
      from the throttle stick and, with no RC, descends at 2.5 m/s). In GUIDED_NOGPS there is no position to
      hold: Hold is LAND (level, descending at LAND_SPEED), the only autonomous mode that needs no position.
    * Thrust: with GUID_OPTIONS bit 3 SET_ATTITUDE_TARGET.thrust is thrust (linear, hover at MOT_THST_HOVER);
      without it a climb-rate demand, so :meth:`check_params` refuses to fly without it.
    * A companion that dies: GUIDED with attitude targets only levels with zero climb after GUID_TIMEOUT and
      never lands, so the profile arms ArduCopter's GCS failsafe on the companion: MAV_GCS_SYSID
      (SYSID_MYGCS before 4.7) = the companion's system id (any HEARTBEAT from that system counts,
      GCS_MAVLINK::handle_heartbeat; no MAV_TYPE_GCS needed) and FS_GCS_ENABLE = 5 (Land) if it was off, so
      FS_GCS_TIMEOUT (5 s) after the companion's heartbeats stop the vehicle lands (disarms if landed).
      An FS_GCS_ENABLE the operator chose (RTL, SmartRTL, brake-or-land) is kept. With MAV_OPTIONS bit 0
      (accept only the GCS) the GCS id is not moved away from the ground station.
    """

    guided_nogps: bool = False
    name: str = "ArduCopter"
    thrust_semantics: str = (
        "with GUID_OPTIONS bit 3 set, SET_ATTITUDE_TARGET.thrust in [0, 1] is normalised thrust (through "
        "MOT_THST_EXPO, so only near-linear if that is 0); without it, thrust is a climb-rate demand "
        "(0.5 = hold altitude)"
    )
    setpoint_stream_required_before_offboard: bool = False
    stream_before_control: bool = False
    mode_before_arming: bool = True
    param_bytewise: bool = False
    hover_thrust_param: str = "MOT_THST_HOVER"
    arming_delay_s: float = COPTER_ARMING_DELAY_S
    spool_time_s: float = COPTER_SPOOL_TIME_S
    timing_params: tuple[str, ...] = ("MOT_SPOOL_TIME",)
    fused_local_position: bool | None = True  # ArduPilot sends only its EKF's output

    @property
    def motor_start_delay_s(self) -> float:
        """From the arming ACK until the motors give the commanded thrust: arming delay + spool-up."""
        return self.arming_delay_s + self.spool_time_s

    def offboard_mode_command(self) -> CommandSpec:
        mode = COPTER_GUIDED_NOGPS if self.guided_nogps else COPTER_GUIDED
        return _set_mode(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(mode), 0.0, self._name_of(mode))

    def hold_mode_command(self) -> CommandSpec:
        if self.guided_nogps:
            return _set_mode(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(COPTER_LAND), 0.0,
                             "LAND (Hold: no position hold without a position)")
        return _set_mode(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(COPTER_BRAKE), 0.0, "BRAKE (Hold)")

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

    def stream_requests(self) -> tuple[StreamRequest, ...]:
        """The ArduCopter set; a mission override ArduCopter cannot send is left out (see ``skipped_streams``)."""
        return tuple(s for s in _rates(ARDUPILOT_STREAM_RATES_HZ, self.rates_hz) if s.name in ARDUPILOT_STREAMABLE)

    def skipped_streams(self) -> tuple[str, ...]:
        return tuple(name for name in (self.rates_hz or {}) if name not in ARDUPILOT_STREAMABLE)

    def param_requirements(self) -> tuple[ParamRequirement, ...]:
        return (
            ParamRequirement(
                "GUID_OPTIONS",
                mavlink2.MAV_PARAM_TYPE_INT32,
                GUID_OPTIONS_THRUST_AS_THRUST,
                "without bit 3 ArduCopter reads SET_ATTITUDE_TARGET.thrust as a climb rate",
            ),
        )

    def param_settings(self, companion_sysid: int) -> tuple[ParamSetting, ...]:
        def land_if_off(value: float) -> float | None:
            return float(FS_GCS_ALWAYS_LAND) if int(value) in (FS_GCS_DISABLED, FS_GCS_CONTINUE_MISSION) else None

        def companion(value: float) -> float | None:
            return float(companion_sysid) if int(value) != companion_sysid else None

        watch = "the GCS failsafe watches the companion's heartbeat"
        land = "a companion that stops (killed, hung) is landed by the GCS failsafe"
        return (
            ParamSetting(GCS_SYSID_PARAMS, mavlink2.MAV_PARAM_TYPE_INT16, watch, companion),
            ParamSetting(("FS_GCS_ENABLE",), mavlink2.MAV_PARAM_TYPE_INT8, land, land_if_off),
        )

    def note_params(self, values: Mapping[str, float]) -> None:
        spool = values.get("MOT_SPOOL_TIME")
        if spool is not None and math.isfinite(spool) and 0.0 <= spool <= 2.0:
            self.spool_time_s = float(spool)

    def readiness(self) -> Readiness:
        return Readiness(ekf_flags_required=ARDUPILOT_EKF_READY_FLAGS)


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
    writes: list[ParamWrite] = field(default_factory=list)  # in the order made (restored in reverse)
    stream_results: dict[str, int] = field(default_factory=dict)
    hover_thrust: float | None = None  # the autopilot's hover thrust parameter, if it answered a sane value
    notes: list[str] = field(default_factory=list)  # settings not made, streams not asked, and why


def hover_thrust_disagreement(autopilot_hover: float, model_hover: float) -> float:
    """|autopilot - model| / model: above HOVER_THRUST_WARN_FRACTION the companion warns."""
    return abs(autopilot_hover - model_hover) / model_hover


async def _probe(link: MavlinkLink, names: tuple[str, ...], bytewise: bool) -> tuple[str, float] | None:
    """The first of ``names`` the autopilot answers (asked briefly: missing ones get no answer)."""
    for name in names:
        try:
            return name, await link.param_get(name, bytewise=bytewise, timeout_s=_PARAM_PROBE_TIMEOUT_S,
                                              retries=_PARAM_PROBE_RETRIES)
        except CommandTimeoutError:
            continue
    return None


async def _write(link: MavlinkLink, report: ConfigureReport, name: str, old: float, new: float, param_type: int,
                 reason: str, bytewise: bool, on_write: Callable[[ParamWrite], None] | None) -> float:
    echoed = await link.param_set(name, new, param_type, bytewise=bytewise)
    write = ParamWrite(name, old, echoed, param_type, reason)
    report.writes.append(write)
    report.param_writes[name] = echoed
    if on_write is not None:
        on_write(write)
    return echoed


async def configure_autopilot(
    link: MavlinkLink,
    profile: AutopilotProfile,
    *,
    request_streams: bool = True,
    companion_sysid: int | None = None,
    report: ConfigureReport | None = None,
    on_write: Callable[[ParamWrite], None] | None = None,
) -> ConfigureReport:
    """Make the autopilot ready for this companion: required parameter bits (read, OR in, write, verify the
    echo), the profile's settings (failsafe on the companion's heartbeat), the hover thrust and timing
    parameters read, then the message streams. Raises AutopilotConfigError if a requirement does not stick.

    Every write is appended to ``report.writes`` as it is made (and passed to ``on_write``), so that a caller
    that passed its own ``report`` can restore what was written even when this raises half-way."""
    report = report if report is not None else ConfigureReport()
    bytewise = profile.param_bytewise
    for req in profile.param_requirements():
        value = await link.param_get(req.name, bytewise=bytewise)
        if not req.satisfied(value):
            value = await _write(link, report, req.name, value, float(req.patched(value)), req.param_type,
                                 req.reason, bytewise, on_write)
        report.params[req.name] = value
    profile.check_params(report.params)
    sysid = companion_sysid if companion_sysid is not None else link.source_system
    settings = profile.param_settings(sysid)
    if settings and any(s.names == GCS_SYSID_PARAMS for s in settings):
        options = await _probe(link, ("MAV_OPTIONS", "SYSID_ENFORCE"), bytewise)
        enforce = options is not None and (int(options[1]) & 1 if options[0] == "MAV_OPTIONS" else int(options[1]))
        if enforce:
            settings = tuple(s for s in settings if s.names != GCS_SYSID_PARAMS)
            report.notes.append(f"{options[0]} = {options[1]:g} accepts MAVLink only from the ground station: the GCS "
                                "failsafe stays on the ground station's heartbeat, not the companion's")
    for setting in settings:
        found = await _probe(link, setting.names, bytewise)
        if found is None:
            report.notes.append(f"{' / '.join(setting.names)}: not on this autopilot ({setting.reason}: not set)")
            continue
        name, value = found
        report.params[name] = value
        new = setting.wanted(value)
        if new is not None:
            report.params[name] = await _write(link, report, name, value, new, setting.param_type, setting.reason,
                                               bytewise, on_write)
        if setting.names == GCS_SYSID_PARAMS:
            # A heartbeat on the new id at once: the GCS failsafe's "last seen" may still be a previous
            # companion's (stale), and a vehicle armed before our next periodic heartbeat would be disarmed.
            link.send_heartbeat()
    hover = await _probe(link, (profile.hover_thrust_param,), bytewise)
    if hover is not None:
        report.params[hover[0]] = hover[1]
        if math.isfinite(hover[1]) and 0.05 < hover[1] < 1.0:
            report.hover_thrust = hover[1]
        else:
            report.notes.append(f"{hover[0]} = {hover[1]}: not a hover thrust; the vehicle model's is used")
    for name in profile.timing_params:
        found = await _probe(link, (name,), bytewise)
        if found is not None:
            report.params[found[0]] = found[1]
    profile.note_params(report.params)
    if request_streams:
        skipped = profile.skipped_streams()
        if skipped:
            report.notes.append(f"streams {list(skipped)}: {profile.name} cannot send them, not asked")
        for stream in profile.stream_requests():
            report.stream_results[stream.name] = await link.set_message_interval(
                stream.msg_id, stream.rate_hz
            )
    return report


async def restore_params(
    link: MavlinkLink, profile: AutopilotProfile, report: ConfigureReport,
    on_restore: Callable[[ParamWrite, float | None], None] | None = None,
) -> list[ParamWrite]:
    """Write back the values ``report.writes`` replaced, newest first; returns the writes it could not undo.

    ``on_restore(write, echoed)`` is called for each (``echoed`` None: no answer)."""
    failed = []
    for write in reversed(report.writes):
        try:
            echoed: float | None = await link.param_set(write.name, write.old_value, write.param_type,
                                                        bytewise=profile.param_bytewise)
        except (TimeoutError, OSError, ValueError, LinkError):
            echoed = None
        if echoed is None or not math.isclose(echoed, write.old_value, abs_tol=1e-6):
            failed.append(write)
        if on_restore is not None:
            on_restore(write, echoed)
    report.writes = [w for w in report.writes if w in failed]
    return failed

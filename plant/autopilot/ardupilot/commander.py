"""ArduCopter's mode machine, arming and failsafes, modelled compactly on ArduCopter 4.7 (mode.h, mode.cpp,
AP_Arming_Copter.cpp, events.cpp, motors.cpp). Pure logic on the plant clock (``t_s``), like the PX4 commander.

What the real one does and this keeps:
* Modes (``custom_mode`` = ArduCopter's number): STABILIZE 0, GUIDED 4, LOITER 5, RTL 6, LAND 9, BRAKE 17,
  GUIDED_NOGPS 20; any other number is refused ("No such mode" for numbers ArduCopter does not have). Boots in
  STABILIZE. GUIDED, LOITER, RTL and BRAKE need a position (``requires_GPS``): "Mode change to X failed: requires
  position" until the EKF origin is set.
* Arming (``Mode::allows_arming``): LAND, RTL and BRAKE are not armable ("Arm: LAND mode not armable", MAV_RESULT
  FAILED); before the EKF is ready "PreArm: EKF3 still initialising"; a position mode without position
  "PreArm: Need Position Estimate". Pre-arm failures are repeated every 30 s while disarmed (AP_Arming).
* The arming delay (ARMING_DELAY_SEC, 2 s: motor interlock off) is the flight stack's: ``in_arming_delay``.
* Disarm over MAVLink is refused while not landed unless forced (21196); auto-disarm after DISARM_DELAY landed
  and idle; LAND disarms on touchdown.
* GCS failsafe (FS_GCS_ENABLE): armed only by a heartbeat from SYSID_MYGCS; none for FS_GCS_TIMEOUT runs the
  action (landed or in the arming delay: disarm; landing with FS_OPTIONS bit 4: keep landing).
* Guided: no target yet is a position hold where the mode was entered (GUIDED) or level with zero climb rate
  (GUIDED_NOGPS); SET_ATTITUDE_TARGET switches to angle control at once; after GUID_TIMEOUT without one: level at
  the current heading, zero climb rate (and thrust-as-thrust falls back to climb rate, as mode_guided.cpp).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightcore.frames import yaw_zyx_floats
from plant.autopilot.ardupilot.params import ARMING_DELAY_S, LAND_WITH_DELAY_S
from plant.autopilot.commander import CommandOutcome, Event, PreflightStatus, VehicleSnapshot
from plant.autopilot.params import ParamTable

STABILIZE, GUIDED, LOITER, RTL, LAND, BRAKE, GUIDED_NOGPS = 0, 4, 5, 6, 9, 17, 20
MODE_NAMES = {STABILIZE: "STABILIZE", GUIDED: "GUIDED", LOITER: "LOITER", RTL: "RTL", LAND: "LAND", BRAKE: "BRAKE",
              GUIDED_NOGPS: "GUIDED_NOGPS"}
# ArduCopter modes the plant does not fly (mode.h numbers): refused with "Mode change to X failed: not emulated"
_OTHER_MODES = {1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 7: "CIRCLE", 11: "DRIFT", 13: "SPORT", 14: "FLIP",
                15: "AUTOTUNE", 16: "POSHOLD", 18: "THROW", 19: "AVOID_ADSB", 21: "SMART_RTL", 22: "FLOWHOLD",
                23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL", 28: "TURTLE"}
ARMABLE = frozenset({STABILIZE, GUIDED, GUIDED_NOGPS, LOITER})
REQUIRES_POSITION = frozenset({GUIDED, LOITER, RTL, BRAKE})
GUIDED_MODES = frozenset({GUIDED, GUIDED_NOGPS})
GUIDED_THRUST_AS_THRUST = 1 << 3  # GUID_OPTIONS bit 3 (ModeGuided::Option::SetAttitudeTarget_ThrustAsThrust)
FORCE_ARM = (2989.0, 21196.0)  # GCS_MAVLINK magic_force_arm_value, magic_force_arm_disarm_value
FORCE_DISARM = 21196.0
PREARM_DISPLAY_S = 30.0  # AP_Arming: pre-arm failures are reported this often while disarmed
FS_OPTION_CONTINUE_IF_LANDING = 1 << 4

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
FAILED = mavlink.MAV_RESULT_FAILED
_WARN = mavlink.MAV_SEVERITY_WARNING
_CRIT = mavlink.MAV_SEVERITY_CRITICAL


def mode_name(mode: int) -> str:
    return MODE_NAMES.get(mode, _OTHER_MODES.get(mode, f"MODE_{mode}"))


@dataclass
class GuidedTarget:
    """Guided's angle target as ModeGuided keeps it (``guided_angle_state``): quaternion FRD -> NED, and either a
    normalised thrust or a climb rate (m/s, up positive)."""

    q_frd_ned: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    use_thrust: bool = False
    thrust_norm: float = 0.0
    climb_mps: float = 0.0
    t_update_s: float = 0.0


class CopterCommander:
    """Modes, arming and failsafes; the flight stack reads ``custom_mode``, ``guided_submode``, the hold and RTL
    targets, and tells it ``land_complete`` and the spool state through ``update``'s snapshot / attributes."""

    def __init__(self, params: ParamTable) -> None:
        self.params = params
        self.armed = False
        self.custom_mode = STABILIZE
        self.landed_state = mavlink.MAV_LANDED_STATE_ON_GROUND
        self.land_complete = True
        self.hold_position_ned_m = np.zeros(3)
        self.hold_yaw_rad = 0.0
        self.home_position_ned_m = np.zeros(3)
        self.guided_submode = "hold"  # 'hold' (velaccel at zero: position hold) | 'position' | 'angle'
        self.guided_position_ned_m = np.full(3, np.nan)
        self.guided_velocity_ned_mps = np.full(3, np.nan)
        self.guided_yaw_rad = math.nan
        self.angle = GuidedTarget()
        self.land_pause_until_s = -math.inf
        self.rtl_stage = "climb"  # 'climb' | 'return' | 'loiter' | 'land'
        self.rtl_alt_m = 0.0
        self.rtl_stage_since_s = 0.0
        self.t_armed_s = -math.inf
        self.spool_idle = True  # the stack's spool state is at or below GROUND_IDLE (auto-disarm may count)
        self.ekf_ready = False
        self.origin_set = False
        self._snapshot: VehicleSnapshot | None = None
        self._t_s = 0.0
        self._gcs_seen_s: float | None = None
        self.failsafe_gcs = False
        self._disarm_since_s: float | None = None
        self._next_prearm_report_s = 0.0
        self._last_preflight = PreflightStatus()
        self._events: list[Event] = []

    # ---- what the sim and the stack read ---------------------------------------------------------------
    @property
    def mode_name(self) -> str:
        return mode_name(self.custom_mode)

    @property
    def failsafe_active(self) -> bool:
        return self.failsafe_gcs

    @property
    def in_arming_delay(self) -> bool:
        return self.armed and self._t_s - self.t_armed_s < ARMING_DELAY_S - 1e-9

    def position_ok(self, pre: PreflightStatus | None = None) -> bool:
        pre = self._last_preflight if pre is None else pre
        return self.origin_set and pre.position_valid

    def pop_events(self) -> list[Event]:
        events, self._events = self._events, []
        return events

    # ---- inputs -----------------------------------------------------------------------------------------
    def gcs_heartbeat(self, t_s: float) -> None:
        """PX4's hook (MAV_TYPE_GCS heartbeats): ArduPilot goes by the sender's system id (``heartbeat_from``)."""

    def heartbeat_from(self, sysid: int, t_s: float) -> None:
        """A HEARTBEAT from ``sysid``: the one from SYSID_MYGCS keeps the GCS failsafe away (GCS_Common.cpp)."""
        if sysid == int(self.params.get("SYSID_MYGCS")):
            self._gcs_seen_s = float(t_s)

    def attitude_target(self, t_s: float, q_frd_ned: np.ndarray, thrust_field: float) -> None:
        """SET_ATTITUDE_TARGET in a guided mode (GCS_MAVLink_Copter.cpp): thrust as thrust with GUID_OPTIONS bit 3,
        else ``thrust`` in [0, 1] is a climb rate: 0.5 holds, above climbs up to WPNAV_SPEED_UP, below descends up
        to WPNAV_SPEED_DN."""
        a = self.angle
        a.q_frd_ned, a.t_update_s = q_frd_ned, float(t_s)
        a.use_thrust = bool(int(self.params.get("GUID_OPTIONS")) & GUIDED_THRUST_AS_THRUST)
        if a.use_thrust:
            a.thrust_norm, a.climb_mps = min(max(thrust_field, -1.0), 1.0), 0.0
        else:
            u = min(max(thrust_field, 0.0), 1.0)
            up, dn = float(self.params.get("WPNAV_SPEED_UP")) / 100.0, float(self.params.get("WPNAV_SPEED_DN")) / 100.0
            a.climb_mps = 0.0 if u == 0.5 else ((u - 0.5) * 2.0 * up if u > 0.5 else (u - 0.5) * 2.0 * dn)
            a.thrust_norm = 0.0
        self.guided_submode = "angle"

    def position_target(self, t_s: float, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, yaw_rad: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED in GUIDED (not GUIDED_NOGPS: no position there)."""
        if self.custom_mode != GUIDED:
            return
        self.guided_position_ned_m, self.guided_velocity_ned_mps = pos_ned_m, vel_ned_mps
        self.guided_yaw_rad = yaw_rad
        self.guided_submode = "position"

    def takeoff(self, t_s: float, alt_m: float) -> CommandOutcome:
        """MAV_CMD_NAV_TAKEOFF in GUIDED: climb to ``alt_m`` above home (ModeGuided::do_user_takeoff_start)."""
        if self.custom_mode != GUIDED or not self.armed or not self.land_complete:
            return CommandOutcome(FAILED, "takeoff needs GUIDED, armed and landed")
        if not (math.isfinite(alt_m) and alt_m > 0.0):
            return CommandOutcome(FAILED, "takeoff altitude must be positive")
        here = self._snapshot.pos_ned_m if self._snapshot is not None else self.home_position_ned_m
        self.guided_position_ned_m = np.array([here[0], here[1], self.home_position_ned_m[2] - alt_m])
        self.guided_velocity_ned_mps = np.full(3, np.nan)
        self.guided_yaw_rad = self.hold_yaw_rad
        self.guided_submode = "position"
        return CommandOutcome(ACCEPTED, "")

    def arm(self, t_s: float, arm: bool, magic: float, preflight: PreflightStatus) -> CommandOutcome:
        self._t_s = max(self._t_s, float(t_s))
        self._last_preflight = preflight
        if not arm:
            if not self.armed:
                return CommandOutcome(ACCEPTED, "")
            if not self.land_complete and magic != FORCE_DISARM:
                return CommandOutcome(FAILED, "")  # AP_Arming_Copter::disarm: not while flying (no text)
            self._disarm("Disarming motors")
            return CommandOutcome(ACCEPTED, "")
        if self.armed:
            return CommandOutcome(ACCEPTED, "")
        if magic not in FORCE_ARM:
            problem = self._prearm_problem(preflight)
            if problem:
                self._emit(problem, _CRIT)
                return CommandOutcome(FAILED, "")  # the text went out as the pre-arm report
        if self.custom_mode not in ARMABLE:
            self._emit(f"Arm: {self.mode_name} mode not armable", _CRIT)
            return CommandOutcome(FAILED, "")
        self.armed = True
        self.t_armed_s = self._t_s
        self.land_complete = True
        self._disarm_since_s = None
        if self._snapshot is not None:
            self.home_position_ned_m = self._snapshot.pos_ned_m.copy()
            self._latch_hold()
        self._emit("Arming motors")
        return CommandOutcome(ACCEPTED, "")

    def set_mode(self, t_s: float, mode: int, *, user: bool = True, pause_land: bool = False) -> CommandOutcome:
        """Copter::set_mode: an unknown number or a position mode without position fails with ArduPilot's text."""
        self._t_s = max(self._t_s, float(t_s))
        if mode not in MODE_NAMES:
            if mode in _OTHER_MODES:
                self._emit(f"Mode change to {_OTHER_MODES[mode]} failed: not emulated by this plant", _WARN)
            else:
                self._emit(f"No such mode {mode}", _WARN)
            return CommandOutcome(FAILED, "")
        if mode == self.custom_mode:
            return CommandOutcome(ACCEPTED, "")
        if user and mode in REQUIRES_POSITION and not self.position_ok():
            self._emit(f"Mode change to {mode_name(mode)} failed: requires position", _WARN)
            return CommandOutcome(FAILED, "")
        self._enter(mode, pause_land)
        return CommandOutcome(ACCEPTED, "")

    def prearm_problem(self, t_s: float, preflight: PreflightStatus) -> str:
        """Why an (unforced) arm would fail now, '' if not: SYS_STATUS's pre-arm bit."""
        self._last_preflight = preflight
        problem = self._prearm_problem(preflight)
        if not problem and self.custom_mode not in ARMABLE:
            problem = f"Arm: {self.mode_name} mode not armable"
        return problem

    # ---- the 100 Hz update -----------------------------------------------------------------------------
    def update(self, t_s: float, vehicle: VehicleSnapshot, preflight: PreflightStatus | None = None) -> list[Event]:
        self._t_s = max(self._t_s, float(t_s))
        self._snapshot = vehicle
        if preflight is not None:
            self._last_preflight = preflight
        self.landed_state = vehicle.landed_state
        if not self.armed:
            problem = self._prearm_problem(self._last_preflight)
            if problem and self._t_s >= self._next_prearm_report_s:
                self._emit(problem, _CRIT)
                self._next_prearm_report_s = self._t_s + PREARM_DISPLAY_S
            elif not problem:
                self._next_prearm_report_s = self._t_s  # the next failure is reported at once
            self._latch_hold()
        else:
            self._update_modes(vehicle)
            self._update_gcs_failsafe()
            self._update_auto_disarm()
        return self.pop_events()

    def _update_modes(self, vehicle: VehicleSnapshot) -> None:
        t = self._t_s
        if self.custom_mode == LAND and self.land_complete:
            self._disarm("Disarming motors")  # ModeLand::run: disarm when the land detector says landed
        elif self.custom_mode == RTL:
            self._update_rtl(vehicle)
        if self.custom_mode in GUIDED_MODES and self.guided_submode == "angle":
            a = self.angle
            if t - a.t_update_s > max(float(self.params.get("GUID_TIMEOUT")), 0.1):
                yaw = yaw_zyx_floats(*(float(c) for c in a.q_frd_ned)) if vehicle.yaw_rad is None else vehicle.yaw_rad
                a.q_frd_ned = np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])
                a.climb_mps, a.use_thrust = 0.0, False
                a.t_update_s = math.inf  # timed out: stays level until the next target (no second timeout)

    def _update_rtl(self, vehicle: VehicleSnapshot) -> None:
        pos = vehicle.pos_ned_m
        home = self.home_position_ned_m
        t = self._t_s
        if self.rtl_stage == "climb" and -(pos[2] - home[2]) >= self.rtl_alt_m - 0.2:
            self._rtl_next("return")
        elif self.rtl_stage == "return" and math.hypot(pos[0] - home[0], pos[1] - home[1]) < 0.5:
            self._rtl_next("loiter")
        elif self.rtl_stage == "loiter" and t - self.rtl_stage_since_s >= float(self.params.get("RTL_LOIT_TIME")) / 1e3:
            self._rtl_next("land")
        elif self.rtl_stage == "land" and self.land_complete:
            self._disarm("Disarming motors")

    def _rtl_next(self, stage: str) -> None:
        self.rtl_stage, self.rtl_stage_since_s = stage, self._t_s

    def _update_gcs_failsafe(self) -> None:
        """Copter::failsafe_gcs_check / failsafe_gcs_on_event."""
        enable = int(self.params.get("FS_GCS_ENABLE"))
        if enable == 0 or self._gcs_seen_s is None:
            return
        lost = self._t_s - self._gcs_seen_s > float(self.params.get("FS_GCS_TIMEOUT"))
        if not lost:
            if self.failsafe_gcs:
                self.failsafe_gcs = False
                self._emit("GCS Failsafe Cleared", _WARN)
            return
        if self.failsafe_gcs:
            return
        self.failsafe_gcs = True
        if self.land_complete or self.in_arming_delay:
            self._emit("GCS Failsafe - Disarming", _WARN)
            self._disarm("Disarming motors")
            return
        continue_landing = int(self.params.get("FS_OPTIONS")) & FS_OPTION_CONTINUE_IF_LANDING
        if self.custom_mode == LAND and continue_landing:
            self._emit("GCS Failsafe - Continuing Landing", _WARN)
            return
        self._emit("GCS Failsafe", _WARN)
        action = {1: RTL, 2: RTL, 3: RTL, 4: LAND, 5: LAND, 6: RTL, 7: BRAKE}.get(enable, RTL)
        if action in REQUIRES_POSITION and not self.position_ok():
            action = LAND  # set_mode_RTL_or_land_with_pause / set_mode_brake_or_land_with_pause
        self.set_mode(self._t_s, action, user=False, pause_land=True)

    def _update_auto_disarm(self) -> None:
        """Copter::auto_disarm_check: landed, motors at or below ground idle, throttle low (no RC: always)."""
        delay = float(self.params.get("DISARM_DELAY"))
        if delay <= 0 or not (self.land_complete and self.spool_idle):
            self._disarm_since_s = None
            return
        if self._disarm_since_s is None:
            self._disarm_since_s = self._t_s
        elif self._t_s - self._disarm_since_s >= delay - 1e-9:
            self._disarm("Disarming motors")

    # ---- plumbing -----------------------------------------------------------------------------------------
    def _prearm_problem(self, pre: PreflightStatus) -> str:
        if not pre.sensors_healthy or pre.failed_sensors:
            return f"PreArm: {', '.join(pre.failed_sensors) or 'sensors'} not healthy"
        if not self.ekf_ready:
            return "PreArm: EKF3 still initialising"
        if self.custom_mode in REQUIRES_POSITION and not self.position_ok(pre):
            return "PreArm: Need Position Estimate"
        if not pre.battery_ok:
            return "PreArm: Battery 1 below minimum arming capacity"
        if pre.q_frd_ned is not None:
            w, x, y, z = (float(c) for c in pre.q_frd_ned)
            n = w * w + x * x + y * y + z * z
            cos_tilt = 1.0 - 2.0 * (x * x + y * y) / n if n > 0.25 else -1.0
            if math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt)))) * 100.0 > float(self.params.get("ANGLE_MAX")):
                return "Arm: Leaning"
        return ""

    def _enter(self, mode: int, pause_land: bool = False) -> None:
        self.custom_mode = mode
        self._latch_hold()
        if mode in GUIDED_MODES:  # ModeGuided::init / ModeGuidedNoGPS::init
            self.guided_submode = "hold" if mode == GUIDED else "angle"
            yaw = self.hold_yaw_rad
            self.angle = GuidedTarget(q_frd_ned=np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]),
                                      t_update_s=math.inf)
        self.land_pause_until_s = self._t_s + LAND_WITH_DELAY_S if (mode == LAND and pause_land) else -math.inf
        if mode == RTL:
            here_alt = -(self.hold_position_ned_m[2] - self.home_position_ned_m[2])
            rtl_alt = float(self.params.get("RTL_ALT")) / 100.0
            self.rtl_alt_m = here_alt if rtl_alt <= 0 else max(rtl_alt, here_alt)
            self._rtl_next("climb")

    def _latch_hold(self) -> None:
        if self._snapshot is not None:
            self.hold_position_ned_m = self._snapshot.pos_ned_m.copy()
            if self._snapshot.yaw_rad is not None:
                self.hold_yaw_rad = float(self._snapshot.yaw_rad)

    def _disarm(self, message: str) -> None:
        self.armed = False
        self.land_complete = True
        self.failsafe_gcs = False
        self._disarm_since_s = None
        self._emit(message)

    def _emit(self, message: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        kind = "mode" if message.startswith(("Mode", "No such")) else "arming"
        kind = "failsafe" if "Failsafe" in message else kind
        self._events.append(Event(self._t_s, kind, message, severity))

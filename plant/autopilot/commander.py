"""The emulated autopilot's commander: arming, flight modes and failsafes, PX4 style.

Pure logic: no I/O, no clock of its own. Every call takes ``t_s`` (seconds on the plant's clock, never going
backwards), so lockstep and real-time runs behave the same and tests drive it directly.

Modes are PX4 custom modes (``flightcore.px4``): Hold (AUTO.LOITER), Land (AUTO.LAND), Takeoff (AUTO.TAKEOFF),
Offboard and Position (POSCTL). What the autopilot should fly is ``active_setpoint``:
'idle' (disarmed), 'offboard', 'hold' (Hold and Position without sticks), 'land' or 'takeoff'.

PX4 behaviour kept on purpose:
* OFFBOARD is entered (and armed in) only while the setpoint stream is alive: a setpoint within
  COM_OF_LOSS_T and at least 2 in the last second (PX4 documents ">2 Hz").
* Offboard loss (no setpoint for COM_OF_LOSS_T while armed in OFFBOARD) runs COM_OBL_RC_ACT. Like PX4's
  failsafe framework, an action the user may take over from (Land, Return) is preceded by COM_FAIL_ACT_T of
  Hold; with no manual control (COM_RC_IN_MODE = 4) the Position/Altitude/Stabilized actions fall back to
  Hold.
  Return is not emulated and lands at the current position instead.
* If setpoints come back during that Hold the pending action is dropped and the vehicle stays in Hold: PX4
  never switches back to Offboard by itself; the client must ask again.
* Data-link loss: a ground station's HEARTBEAT (MAV_TYPE_GCS, on any link: ``gcs_heartbeat``) keeps the link
  alive; none for COM_DL_LOSS_T runs NAV_DLL_ACT (PX4 default 0: disabled), not while landing. With an action
  set, arming needs a GCS heard within COM_DL_LOSS_T (the link counts as lost from boot, as on PX4).
* Auto-disarm COM_DISARM_LAND s after landing, or COM_DISARM_PRFLT s after arming without a takeoff.
* On disarm a mode that forbids arming (Land) or Takeoff reverts to the last mode the user chose that allows
  arming (PX4's UserModeIntention::onDisarm).
* Disarming in the air needs force (MAV_CMD_COMPONENT_ARM_DISARM param2 = 21196); forced arming skips checks.
* Mode switches that cannot happen now are TEMPORARILY_REJECTED, as PX4 answers; modes this plant does not
  emulate (Manual, Altitude, Mission, Return, ...) or that do not exist are UNSUPPORTED.

Events (mode changes, arming, failsafes, denials) are queued with PX4-like texts; ``update`` returns the
queue (including those caused by commands since the last update) and the caller logs them / sends STATUSTEXT.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4
from plant.autopilot.params import ParamTable

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED

ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
UNDEFINED = mavlink.MAV_LANDED_STATE_UNDEFINED
_LANDED_STATES = (
    UNDEFINED,
    ON_GROUND,
    mavlink.MAV_LANDED_STATE_IN_AIR,
    mavlink.MAV_LANDED_STATE_TAKEOFF,
    mavlink.MAV_LANDED_STATE_LANDING,
)

FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces (PX4)
MAX_ARM_TILT_RAD = math.radians(30.0)  # an estimator this far from level is not trusted for arming
STREAM_WINDOW_S = 1.0  # the ">2 Hz" check counts setpoints in this window
STREAM_MIN_COUNT = 2  # what it takes to call the stream "back" during a failsafe (a straggler is not)
ENGAGE_MIN_COUNT = 1  # PX4 engages Offboard on a setpoint fresher than COM_OF_LOSS_T (MAVSDK sets one, then starts)
FAIL_DELAY_MIN_S = 0.1  # PX4 skips the hold delay when COM_FAIL_ACT_T is this small
_T_EPS_S = 1e-9

_MODE_LABEL = {
    px4.HOLD_MODE: "Hold",
    px4.LAND_MODE: "Land",
    px4.TAKEOFF_MODE: "Takeoff",
    px4.OFFBOARD_MODE: "Offboard",
    px4.POSCTL_MODE: "Position",
}
_MANUAL_MAIN_MODES = {
    px4.MainMode.MANUAL: "Manual",
    px4.MainMode.ALTCTL: "Altitude",
    px4.MainMode.ACRO: "Acro",
    px4.MainMode.STABILIZED: "Stabilized",
    px4.MainMode.RATTITUDE: "Rattitude",
}
_PREVENTS_ARMING = {px4.LAND_MODE}
_SOURCE_OF_MODE = {
    px4.OFFBOARD_MODE: "offboard",
    px4.HOLD_MODE: "hold",
    px4.POSCTL_MODE: "hold",
    px4.LAND_MODE: "land",
    px4.TAKEOFF_MODE: "takeoff",
}
_SEVERITY_OF_ACTION = {"hold": 1, "position": 1, "land": 2, "disarm": 3, "terminate": 3}
_F64 = np.dtype(np.float64)


def mode_label(custom_mode: int) -> str:
    """PX4's human name of a mode (as QGroundControl shows it)."""
    return _MODE_LABEL.get(custom_mode, px4.mode_name(custom_mode))


@dataclass(frozen=True)
class CommandOutcome:
    result: int  # MAV_RESULT
    reason: str = ""

    @property
    def accepted(self) -> bool:
        return self.result == ACCEPTED


@dataclass(frozen=True)
class Event:
    t_s: float
    kind: str  # 'mode' | 'arming' | 'failsafe' | 'battery' | 'takeoff'
    message: str
    severity: int = mavlink.MAV_SEVERITY_INFO


@dataclass(frozen=True)
class PreflightStatus:
    """What the pre-arm checks look at (the plant fills it from its sensors and battery)."""

    sensors_healthy: bool = True
    q_frd_ned: Sequence[float] | np.ndarray | None = (
        None  # attitude estimate [w, x, y, z]; None = not checked
    )
    battery_ok: bool = True
    battery_remaining_frac: float | None = None
    position_valid: bool = True
    failed_sensors: tuple[str, ...] = ()


@dataclass(frozen=True)
class VehicleSnapshot:
    """The autopilot's view of the vehicle at one update (NED, m, m/s)."""

    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    landed_state: int = ON_GROUND
    yaw_rad: float | None = None
    battery_remaining_frac: float | None = None

    def __post_init__(self) -> None:
        for name in ("pos_ned_m", "vel_ned_mps"):
            v = np.asarray(getattr(self, name), dtype=float).reshape(-1)
            if v.shape != (3,) or not np.isfinite(v).all():
                raise ValueError(f"VehicleSnapshot.{name}: need 3 finite values, got {v.tolist()}")
            object.__setattr__(self, name, v)
        if self.landed_state not in _LANDED_STATES:
            raise ValueError(f"VehicleSnapshot.landed_state: {self.landed_state!r} is not a MAV_LANDED_STATE")
        if self.yaw_rad is not None and not math.isfinite(self.yaw_rad):
            raise ValueError(f"VehicleSnapshot.yaw_rad: must be finite, got {self.yaw_rad!r}")
        frac = self.battery_remaining_frac
        if frac is not None and not (math.isfinite(frac) and 0.0 <= frac <= 1.0):
            raise ValueError(f"VehicleSnapshot.battery_remaining_frac: must be in [0, 1], got {frac!r}")

    @classmethod
    def of_state(cls, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, landed_state: int,
                 yaw_rad: float) -> VehicleSnapshot:
        """The autopilot's per-tick snapshot: the same checks as the constructor, made on floats for the plain
        float64 arrays the physics hands over (anything else goes through the constructor and its errors)."""
        if (type(pos_ned_m) is np.ndarray and type(vel_ned_mps) is np.ndarray and pos_ned_m.dtype is _F64
                and vel_ned_mps.dtype is _F64 and pos_ned_m.shape == (3,) and vel_ned_mps.shape == (3,)
                and landed_state in _LANDED_STATES and type(yaw_rad) is float):
            isf = math.isfinite
            p0, p1, p2 = pos_ned_m.tolist()
            v0, v1, v2 = vel_ned_mps.tolist()
            if isf(p0) and isf(p1) and isf(p2) and isf(v0) and isf(v1) and isf(v2) and isf(yaw_rad):
                return cls.of_checked(pos_ned_m, vel_ned_mps, landed_state, yaw_rad)
        return cls(pos_ned_m=pos_ned_m, vel_ned_mps=vel_ned_mps, landed_state=landed_state, yaw_rad=yaw_rad)

    @classmethod
    def of_checked(cls, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, landed_state: int,
                   yaw_rad: float) -> VehicleSnapshot:
        """``of_state`` for a caller that has made its checks (float64 (3,) arrays, all finite, a MAV_LANDED_STATE,
        a finite float yaw): no second pass over the same numbers."""
        snap = object.__new__(cls)
        snap.__dict__.update(pos_ned_m=pos_ned_m, vel_ned_mps=vel_ned_mps, landed_state=landed_state,
                             yaw_rad=yaw_rad, battery_remaining_frac=None)
        return snap


@dataclass
class _Failsafe:
    cause: str  # 'offboard' | 'gcs' | 'battery'
    text: str  # "no offboard"
    action: str  # 'hold' | 'position' | 'land' | 'disarm' | 'terminate'
    t_action_s: float | None = None  # when the delayed action runs; None once run (or if none is pending)


@dataclass
class _Stream:
    """Arrival times of offboard setpoints, enough for PX4's 'alive and > 2 Hz' checks."""

    times: deque[float] = field(default_factory=deque)
    last_s: float | None = None

    def add(self, t_s: float) -> None:
        self.times.append(t_s)
        self.last_s = t_s
        self.trim(t_s)

    def trim(self, t_s: float) -> None:
        while self.times and self.times[0] <= t_s - STREAM_WINDOW_S:
            self.times.popleft()


class Commander:
    def __init__(self, params: ParamTable, initial_mode: int = px4.HOLD_MODE) -> None:
        if initial_mode not in _MODE_LABEL:
            raise ValueError(f"initial_mode: {px4.mode_name(initial_mode)} is not a mode this commander runs")
        self.params = params
        self.armed = False
        self.custom_mode = initial_mode
        self.landed_state = ON_GROUND
        self.hold_position_ned_m = np.zeros(3)
        self.hold_yaw_rad = 0.0
        self.takeoff_target_ned_m = np.zeros(3)
        self.home_position_ned_m = np.zeros(3)
        self._home_valid = False
        self._snapshot: VehicleSnapshot | None = None
        self._t_last_s: float | None = None
        self._stream = _Stream()
        self._t_armed_s = 0.0
        self._taken_off = False
        self._landed_since_s: float | None = None
        self._failsafe: _Failsafe | None = None
        self._mode_after_disarm = initial_mode
        self._takeoff_alt_m = float(params.get("MIS_TAKEOFF_ALT"))
        self._gcs_last_s: float | None = None
        self._gcs_was_lost = False
        self._battery_level = 0  # 0 ok, 1 low, 2 critical, 3 emergency
        self._events: list[Event] = []

    # ---- what the flight stack reads ------------------------------------------------------------------
    @property
    def active_setpoint(self) -> str:
        """Who flies: 'idle' | 'offboard' | 'hold' | 'land' | 'takeoff'."""
        if not self.armed:
            return "idle"
        return _SOURCE_OF_MODE[self.custom_mode]

    setpoint_source = active_setpoint

    @property
    def mode_name(self) -> str:
        return mode_label(self.custom_mode)

    @property
    def failsafe_active(self) -> bool:
        return self._failsafe is not None

    @property
    def failsafe_cause(self) -> str | None:
        return None if self._failsafe is None else self._failsafe.cause

    def offboard_stream_ok(self, t_s: float, min_count: int = STREAM_MIN_COUNT) -> bool:
        """PX4's condition to enter (or arm in) Offboard: a fresh setpoint and at least ~2 Hz."""
        self._stream.trim(t_s)
        return self._stream_fresh(t_s) and len(self._stream.times) >= min_count

    def pop_events(self) -> list[Event]:
        events, self._events = self._events, []
        return events

    # ---- inputs ---------------------------------------------------------------------------------------
    def offboard_setpoint(self, t_s: float) -> None:
        """Called for every valid offboard setpoint (SET_ATTITUDE_TARGET, SET_POSITION_TARGET_LOCAL_NED)."""
        self._stream.add(self._tick(t_s))

    def gcs_heartbeat(self, t_s: float) -> None:
        """A ground station's HEARTBEAT arrived (for NAV_DLL_ACT)."""
        self._gcs_last_s = self._tick(t_s)

    def arm(self, t_s: float, arm: bool, force: bool, preflight: PreflightStatus) -> CommandOutcome:
        t_s = self._tick(t_s)
        if arm:
            return self._arm(t_s, force, preflight)
        if not self.armed:
            return CommandOutcome(ACCEPTED, "already disarmed")
        if not force and self.landed_state != ON_GROUND:
            return self._deny(t_s, "arming", "Disarming denied: not landed")
        self._disarm(t_s, "Disarmed by external command" + (" (forced)" if force else ""))
        return CommandOutcome(ACCEPTED, "disarmed")

    def set_mode(self, t_s: float, custom_mode: int) -> CommandOutcome:
        t_s = self._tick(t_s)
        if isinstance(custom_mode, bool) or not isinstance(custom_mode, int | np.integer):
            return CommandOutcome(DENIED, f"custom_mode must be an integer, got {custom_mode!r}")
        custom_mode = int(custom_mode)
        if not 0 <= custom_mode < 2**32:
            return CommandOutcome(DENIED, f"custom_mode {custom_mode} is not a 32-bit PX4 custom mode")
        main, sub = px4.decode_custom_mode(custom_mode)
        target, problem = self._resolve_mode(main, sub)
        if target is None:
            return CommandOutcome(UNSUPPORTED, problem)
        label = mode_label(target)
        if problem:
            return self._deny(t_s, "mode", f"Switching to {label} is currently not possible: {problem}")
        if target == px4.OFFBOARD_MODE and not self.offboard_stream_ok(t_s, ENGAGE_MIN_COUNT):
            return self._deny(
                t_s, "mode", "Switching to Offboard is currently not possible: no offboard setpoints"
            )
        self._user_takeover(t_s)
        if target == self.custom_mode:
            return CommandOutcome(ACCEPTED, f"already in {label}")
        if target == px4.TAKEOFF_MODE:
            self._takeoff_alt_m = float(self.params.get("MIS_TAKEOFF_ALT"))
        self._enter_mode(t_s, target, user=True)
        return CommandOutcome(ACCEPTED, label)

    def takeoff(self, t_s: float, altitude_m: float | None = None) -> CommandOutcome:
        """MAV_CMD_NAV_TAKEOFF; ``altitude_m`` is height above home (NaN/None: MIS_TAKEOFF_ALT).

        PX4's param7 is AMSL; the link layer subtracts the home altitude before calling.
        """
        t_s = self._tick(t_s)
        alt = float(self.params.get("MIS_TAKEOFF_ALT")) if altitude_m is None else float(altitude_m)
        if math.isnan(alt):
            alt = float(self.params.get("MIS_TAKEOFF_ALT"))
        if not math.isfinite(alt) or alt <= 0.0:
            return CommandOutcome(
                DENIED, f"takeoff altitude must be a positive height above home, got {altitude_m}"
            )
        if self.custom_mode == px4.TAKEOFF_MODE and alt == self._takeoff_alt_m:
            self._user_takeover(t_s)
            return CommandOutcome(ACCEPTED, "already taking off")
        self._user_takeover(t_s)
        self._takeoff_alt_m = alt
        if self.custom_mode == px4.TAKEOFF_MODE:
            self._compute_takeoff_target()
            self._emit(t_s, "mode", f"Takeoff to {alt:.1f} m above home")
        else:
            self._enter_mode(t_s, px4.TAKEOFF_MODE, user=True)
        return CommandOutcome(ACCEPTED, f"takeoff to {alt:.1f} m")

    def land(self, t_s: float) -> CommandOutcome:
        """MAV_CMD_NAV_LAND: land at the current position."""
        t_s = self._tick(t_s)
        self._user_takeover(t_s)
        if self.custom_mode == px4.LAND_MODE:
            return CommandOutcome(ACCEPTED, "already landing")
        self._enter_mode(t_s, px4.LAND_MODE, user=True)
        return CommandOutcome(ACCEPTED, "landing")

    def update(self, t_s: float, vehicle: VehicleSnapshot) -> list[Event]:
        """Advance the state machines to ``t_s``; returns the events since the last call."""
        t_s = self._tick(t_s)
        self._snapshot = vehicle
        self.landed_state = vehicle.landed_state
        if not self._home_valid:
            self._set_home(vehicle)
            self.hold_position_ned_m = vehicle.pos_ned_m.copy()
        if self.armed:
            if vehicle.landed_state not in (ON_GROUND, UNDEFINED):
                self._taken_off = True
            self._update_takeoff(t_s, vehicle)
            self._update_failsafes(t_s, vehicle)
        if self.armed:
            self._update_auto_disarm(t_s)
        return self.pop_events()

    def prearm_problem(self, t_s: float, preflight: PreflightStatus) -> str:
        """Why arming (unforced) would be denied now, '' if it would pass; no event, no state change (what
        SYS_STATUS's MAV_SYS_STATUS_PREARM_CHECK health bit reports while disarmed, as PX4's)."""
        return self._prearm_problem(float(t_s), preflight)

    # ---- arming ---------------------------------------------------------------------------------------
    def _arm(self, t_s: float, force: bool, pre: PreflightStatus) -> CommandOutcome:
        if self.armed:
            return CommandOutcome(ACCEPTED, "already armed")
        if not force:
            problem = self._prearm_problem(t_s, pre)
            if problem:
                return self._deny(t_s, "arming", f"Arming denied: {problem}")
        self.armed = True
        self._t_armed_s = t_s
        self._taken_off = False
        self._landed_since_s = None
        self._failsafe = None
        if self._snapshot is not None:
            self._set_home(self._snapshot)
        if self.custom_mode in (px4.HOLD_MODE, px4.POSCTL_MODE, px4.LAND_MODE):
            self._latch_hold()
        elif self.custom_mode == px4.TAKEOFF_MODE:
            self._compute_takeoff_target()
        self._emit(t_s, "arming", "Armed by external command" + (" (forced)" if force else ""))
        return CommandOutcome(ACCEPTED, "armed")

    def _prearm_problem(self, t_s: float, pre: PreflightStatus) -> str:
        if not pre.sensors_healthy or pre.failed_sensors:
            which = ", ".join(pre.failed_sensors)
            return "sensors unhealthy" + (f" ({which})" if which else "")
        if pre.q_frd_ned is not None:
            q = np.asarray(pre.q_frd_ned, dtype=float).reshape(-1)
            if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 0.5:
                return "attitude estimate invalid"
            # the body z axis's NED down component, R[2][2] of the normalised q (no rotation object: SYS_STATUS's
            # pre-arm bit runs this check at 5 Hz)
            w, x, y, z = q.tolist()
            cos_tilt = 1.0 - 2.0 * (x * x + y * y) / (w * w + x * x + y * y + z * z)
            tilt = math.acos(max(-1.0, min(1.0, cos_tilt)))
            if tilt > MAX_ARM_TILT_RAD:
                return f"vehicle not level (tilt {math.degrees(tilt):.0f} deg)"
        frac = pre.battery_remaining_frac
        if not pre.battery_ok or (frac is not None and frac < float(self.params.get("BAT_LOW_THR"))):
            return "low battery"
        if int(self.params.get("COM_ARM_WO_GPS")) == 0:
            return "GNSS required (COM_ARM_WO_GPS = 0) and this vehicle has none"
        if self.custom_mode in _PREVENTS_ARMING:
            return f"not possible in {self.mode_name} mode"
        needs_position = self.custom_mode in (px4.HOLD_MODE, px4.POSCTL_MODE, px4.TAKEOFF_MODE)
        if needs_position and not pre.position_valid:
            return f"{self.mode_name} mode needs a local position estimate"
        if self.custom_mode == px4.OFFBOARD_MODE and not self.offboard_stream_ok(t_s, ENGAGE_MIN_COUNT):
            return "no offboard setpoints"
        if int(self.params.get("NAV_DLL_ACT")) > 0 and (self._gcs_last_s is None or self._gcs_lost(t_s)):
            # PX4 (rcAndDataLinkCheck): the link counts as lost from boot until a GCS heartbeat arrives, and with a
            # data-link-loss action configured arming needs it
            return "no connection to the ground station (NAV_DLL_ACT > 0)"
        return ""

    def _disarm(self, t_s: float, message: str) -> None:
        self.armed = False
        self._failsafe = None
        self._landed_since_s = None
        self._emit(t_s, "arming", message)
        if self.custom_mode in _PREVENTS_ARMING or self.custom_mode == px4.TAKEOFF_MODE:
            self._enter_mode(t_s, self._mode_after_disarm, user=False)

    def _update_auto_disarm(self, t_s: float) -> None:
        if self.landed_state == ON_GROUND:
            if self._landed_since_s is None:
                self._landed_since_s = t_s
        else:
            self._landed_since_s = None
        disarm_land_s = float(self.params.get("COM_DISARM_LAND"))
        disarm_prflt_s = float(self.params.get("COM_DISARM_PRFLT"))
        landed_for_s = -1.0 if self._landed_since_s is None else t_s - self._landed_since_s
        if self._taken_off:
            if disarm_land_s > 0.0 and landed_for_s >= disarm_land_s - _T_EPS_S:
                self._disarm(t_s, "Disarmed by landing")
        elif disarm_prflt_s > 0.0 and t_s - self._t_armed_s >= disarm_prflt_s - _T_EPS_S:
            self._disarm(t_s, "Disarmed by auto preflight disarming")

    # ---- modes ----------------------------------------------------------------------------------------
    def _resolve_mode(self, main: int, sub: int) -> tuple[int | None, str]:
        """(mode to enter, why not now) or (None, why unsupported)."""
        no_manual = int(self.params.get("COM_RC_IN_MODE")) == 4
        if main == px4.MainMode.OFFBOARD:
            return px4.OFFBOARD_MODE, ""
        if main == px4.MainMode.AUTO:
            by_sub = {
                px4.AutoSubMode.LOITER: px4.HOLD_MODE,
                px4.AutoSubMode.LAND: px4.LAND_MODE,
                px4.AutoSubMode.TAKEOFF: px4.TAKEOFF_MODE,
            }
            if sub in by_sub:
                return by_sub[sub], ""
            name = px4.mode_name(px4.encode_custom_mode(main, sub))
            return None, f"{name} is not emulated by this plant (Hold, Land, Takeoff, Offboard, Position are)"
        if main == px4.MainMode.POSCTL:
            return px4.POSCTL_MODE, "no manual control (COM_RC_IN_MODE = 4)" if no_manual else ""
        if main in _MANUAL_MAIN_MODES:
            return None, f"{_MANUAL_MAIN_MODES[main]} mode is not emulated by this plant"
        return None, f"unknown PX4 custom mode main={main} sub={sub}"

    def _enter_mode(self, t_s: float, mode: int, user: bool) -> None:
        self.custom_mode = mode
        if user and mode not in _PREVENTS_ARMING and mode != px4.TAKEOFF_MODE:
            self._mode_after_disarm = mode
        if mode in (px4.HOLD_MODE, px4.POSCTL_MODE, px4.LAND_MODE):
            self._latch_hold()
        if mode == px4.LAND_MODE:
            self._emit(t_s, "mode", "Landing at current position")
        elif mode == px4.TAKEOFF_MODE:
            self._compute_takeoff_target()
            self._emit(t_s, "mode", f"Takeoff to {self._takeoff_alt_m:.1f} m above home")
        else:
            self._emit(t_s, "mode", f"Flight mode: {mode_label(mode)}")

    def _latch_hold(self) -> None:
        if self._snapshot is not None:
            self.hold_position_ned_m = self._snapshot.pos_ned_m.copy()
            if self._snapshot.yaw_rad is not None:
                self.hold_yaw_rad = float(self._snapshot.yaw_rad)

    def _set_home(self, vehicle: VehicleSnapshot) -> None:
        self.home_position_ned_m = vehicle.pos_ned_m.copy()
        self._home_valid = True

    def _compute_takeoff_target(self) -> None:
        here = self._snapshot.pos_ned_m if self._snapshot is not None else self.home_position_ned_m
        ground_z = self.home_position_ned_m[2] if self._home_valid else here[2]
        self.takeoff_target_ned_m = np.array([here[0], here[1], ground_z - self._takeoff_alt_m])

    def _update_takeoff(self, t_s: float, vehicle: VehicleSnapshot) -> None:
        if self.custom_mode != px4.TAKEOFF_MODE or not self._taken_off:
            return
        target = self.takeoff_target_ned_m
        if vehicle.pos_ned_m[2] <= target[2] + float(self.params.get("NAV_MC_ALT_RAD")):
            hold = target.copy() if vehicle.pos_ned_m[2] >= target[2] else vehicle.pos_ned_m.copy()
            self._enter_mode(t_s, px4.HOLD_MODE, user=False)
            self.hold_position_ned_m = hold
            self._emit(t_s, "takeoff", "Takeoff complete, holding")

    # ---- failsafes ------------------------------------------------------------------------------------
    def _stream_fresh(self, t_s: float) -> bool:
        last = self._stream.last_s
        return last is not None and t_s - last <= float(self.params.get("COM_OF_LOSS_T")) + _T_EPS_S

    def _offboard_loss_action(self) -> str:
        act = int(self.params.get("COM_OBL_RC_ACT"))
        manual = int(self.params.get("COM_RC_IN_MODE")) != 4
        if act in (0, 1, 2):
            return "position" if manual else "hold"
        return {3: "land", 4: "land", 5: "hold", 6: "terminate", 7: "disarm"}[act]

    def _gcs_loss_action(self) -> str | None:
        act = int(self.params.get("NAV_DLL_ACT"))
        return {0: None, 1: "hold", 2: "land", 3: "land", 4: "hold", 5: "terminate", 6: "disarm"}[act]

    def _update_failsafes(self, t_s: float, vehicle: VehicleSnapshot) -> None:
        fs = self._failsafe
        # Conditions that cleared: the pending action is dropped, the mode stays what the failsafe made it.
        # A stream, not one late packet, clears the offboard loss (same test as for entering Offboard).
        if fs is not None and fs.cause == "offboard" and self.offboard_stream_ok(t_s):
            self._clear_failsafe(t_s, "offboard setpoints back")
        elif fs is not None and fs.cause == "gcs" and not self._gcs_lost(t_s):
            self._clear_failsafe(t_s, "ground station link back")
        if self.custom_mode == px4.OFFBOARD_MODE and not self._stream_fresh(t_s):
            self._trigger(t_s, "offboard", "no offboard", self._offboard_loss_action())
        gcs_lost = self._gcs_lost(t_s)
        if gcs_lost and not self._gcs_was_lost:  # on the edge, as PX4 (the action is read there, not per tick)
            gcs_action = self._gcs_loss_action()
            # PX4 ignores a GCS loss while the user's mode is Land (failsafe.cpp): a landing is not interrupted
            if gcs_action is not None and self.custom_mode != px4.LAND_MODE:
                self._trigger(t_s, "gcs", "no connection to the ground station", gcs_action)
        self._gcs_was_lost = gcs_lost
        self._update_battery(t_s, vehicle.battery_remaining_frac)
        fs = self._failsafe
        if self.armed and fs is not None and fs.t_action_s is not None and t_s >= fs.t_action_s - _T_EPS_S:
            fs.t_action_s = None
            self._run_action(t_s, fs)

    def _gcs_lost(self, t_s: float) -> bool:
        return self._gcs_last_s is not None and t_s - self._gcs_last_s > float(
            self.params.get("COM_DL_LOSS_T")
        )

    def _update_battery(self, t_s: float, frac: float | None) -> None:
        if frac is None:
            return
        thresholds = [float(self.params.get(n)) for n in ("BAT_LOW_THR", "BAT_CRIT_THR", "BAT_EMERGEN_THR")]
        level = sum(frac <= thr for thr in thresholds)
        if level <= self._battery_level:
            return
        self._battery_level = level
        name = {1: "low", 2: "critical", 3: "emergency"}[level]
        self._emit(
            t_s,
            "battery",
            f"Battery level {name}: {frac * 100:.0f} % remaining",
            mavlink.MAV_SEVERITY_WARNING,
        )
        act = int(self.params.get("COM_LOW_BAT_ACT"))
        if level >= 2 and act in (2, 3):
            self._trigger(t_s, "battery", f"battery {name}", "land")

    def _trigger(self, t_s: float, cause: str, text: str, action: str) -> None:
        current = self._failsafe
        if current is not None and _SEVERITY_OF_ACTION[current.action] >= _SEVERITY_OF_ACTION[action]:
            return
        fs = _Failsafe(cause, text, action)
        self._failsafe = fs
        delay_s = float(self.params.get("COM_FAIL_ACT_T"))
        delayable = action == "land" and delay_s > FAIL_DELAY_MIN_S and self.landed_state != ON_GROUND
        if delayable:
            if self.custom_mode != px4.HOLD_MODE:
                self._enter_mode(t_s, px4.HOLD_MODE, user=False)
            fs.t_action_s = t_s + delay_s
            self._emit(t_s, "failsafe", f"Failsafe: {text}, holding; Land in {delay_s:.0f} s", _WARN)
            return
        self._run_action(t_s, fs)

    def _run_action(self, t_s: float, fs: _Failsafe) -> None:
        if fs.action == "hold":
            self._emit(t_s, "failsafe", f"Failsafe: {fs.text}, holding", _WARN)
            if self.custom_mode != px4.HOLD_MODE:
                self._enter_mode(t_s, px4.HOLD_MODE, user=False)
        elif fs.action == "position":
            self._emit(t_s, "failsafe", f"Failsafe: {fs.text}, switching to Position", _WARN)
            if self.custom_mode != px4.POSCTL_MODE:
                self._enter_mode(t_s, px4.POSCTL_MODE, user=False)
        elif fs.action == "land":
            self._emit(t_s, "failsafe", f"Failsafe: {fs.text}, landing", _WARN)
            if self.custom_mode != px4.LAND_MODE:
                self._enter_mode(t_s, px4.LAND_MODE, user=False)
        else:  # disarm / terminate: motors off wherever the vehicle is
            verb = "terminating" if fs.action == "terminate" else "disarming"
            self._emit(t_s, "failsafe", f"Failsafe: {fs.text}, {verb}", mavlink.MAV_SEVERITY_CRITICAL)
            self._disarm(t_s, f"Disarmed by failsafe ({fs.text})")

    def _clear_failsafe(self, t_s: float, why: str) -> None:
        self._failsafe = None
        self._emit(t_s, "failsafe", f"Failsafe cleared: {why}, staying in {self.mode_name}")

    def _user_takeover(self, t_s: float) -> None:
        """A mode command from the user ends a failsafe (PX4 lets the user take over during the delay)."""
        if self._failsafe is not None:
            pending = self._failsafe.t_action_s is not None
            self._failsafe = None
            if pending:
                self._emit(t_s, "failsafe", "Failsafe cleared: user took over")

    # ---- plumbing -------------------------------------------------------------------------------------
    def _tick(self, t_s: float) -> float:
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        if self._t_last_s is not None and t < self._t_last_s - _T_EPS_S:
            raise ValueError(f"t_s went backwards: {t} s after {self._t_last_s} s")
        if self._t_last_s is None or t > self._t_last_s:
            self._t_last_s = t
        return t

    def _emit(self, t_s: float, kind: str, message: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self._events.append(Event(t_s, kind, message, severity))

    def _deny(self, t_s: float, kind: str, message: str) -> CommandOutcome:
        self._emit(t_s, kind, message, mavlink.MAV_SEVERITY_CRITICAL)
        return CommandOutcome(TEMPORARILY_REJECTED, message)


_WARN = mavlink.MAV_SEVERITY_WARNING

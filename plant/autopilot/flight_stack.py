"""The emulated autopilot at 100 Hz: commander decides who flies, this picks the setpoint and runs the loops.

The autopilot controls on the true state (its estimator is taken as ideal); what it *reports* over MAVLink
comes from the sensors. Offboard setpoints are timestamped on the plant clock and take effect after the
modelled delay, so lockstep runs reproduce the computation delay a real companion has.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4
from flightcore.frames import wxyz_from_euler_zyx, yaw_zyx_floats
from plant.autopilot import quat
from plant.autopilot.attitude_control import AttitudeController
from plant.autopilot.cascade import PositionAttitudeCascade
from plant.autopilot.commander import Commander, PreflightStatus, VehicleSnapshot
from plant.autopilot.land_detector import LandDetector
from plant.autopilot.params import ParamTable
from plant.autopilot.position_control import (
    PositionController,
    hold_setpoint,
    land_setpoint,
    takeoff_setpoint,
)
from plant.dynamics.airframe import Airframe
from plant.dynamics.multirotor import VehicleState
from plant.link.mavlink_endpoint import (
    ATTITUDE_IGNORE,
    PITCH_RATE_IGNORE,
    ROLL_RATE_IGNORE,
    THROTTLE_IGNORE,
    THRUST_BODY_SET,
    YAW_RATE_IGNORE,
    decode_thrust_body,
)

FORCE_DISARM_MAGIC = 21196.0
_PositionInputs = tuple[np.ndarray, np.ndarray, float, float | None]  # pos_sp, vel_sp, yaw_sp, climb limit
ATTITUDE_DT_S = 0.01


@dataclass
class OffboardSetpoint:
    """The latest accepted offboard setpoint, as PX4 keeps it (attitude, rates or position/velocity)."""

    kind: str = "none"  # "attitude" | "rates" | "position"
    t_effective_us: int = 0
    q_frd_ned: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    rates_frd_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    thrust_norm: float = 0.0
    pos_ned_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    vel_ned_mps: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    yaw_rad: float = float("nan")


@dataclass
class LoopInternals:
    """What the attitude loop did this tick, for the run log."""

    source: str = "idle"
    q_sp_frd_ned: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    thrust_sp_norm: float = 0.0
    rate_sp_frd_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    torque_norm_frd: np.ndarray = field(default_factory=lambda: np.zeros(3))
    motor_cmd: np.ndarray = field(default_factory=lambda: np.zeros(4))
    saturated: bool = False


class FlightStack:
    def __init__(self, airframe: Airframe, params: ParamTable, home_alt_amsl_m: float = 0.0) -> None:
        self.airframe = airframe
        self.home_alt_amsl_m = home_alt_amsl_m
        self.params = params
        self.commander = Commander(params)
        self.land_detector = LandDetector(params)
        self.attitude = AttitudeController(params.as_mapping(), airframe)
        self.position = PositionController(params.as_mapping())
        # position loop + attitude cascade in one native call; None runs them one after the other (same numbers)
        self.cascade: PositionAttitudeCascade | None = PositionAttitudeCascade(self.position, self.attitude)
        params.on_change(self._params_changed)
        self.pending: list[OffboardSetpoint] = []
        self.setpoint = OffboardSetpoint()
        self.internals = LoopInternals(motor_cmd=np.zeros(len(airframe.rotors)))
        self.landed_state = mavlink.MAV_LANDED_STATE_ON_GROUND
        self._last_source = "idle"
        self._takeoff_target_ned_m: np.ndarray | None = None
        self.events: list[Any] = []
        # The position loop's setpoint of the last tick (Hold, Land, Takeoff), kept while neither its inputs nor
        # the parameters change: (source, hold or target position, yaw) -> read-only arrays (pos_sp, vel_sp).
        self._sp_key: tuple[Any, ...] | None = None
        self._sp_value: _PositionInputs | None = None
        self._sp_floats: list[float] | None = None  # its pos_sp and vel_sp as floats

    def _params_changed(self, *_: Any) -> None:
        self._sp_key = None  # land and takeoff setpoints read MPC_LAND_SPEED / MPC_TKO_SPEED
        values = self.params.as_mapping()
        self.attitude.set_params(values)
        self.position.set_params(values)

    # ---- inputs from the link -------------------------------------------------------------------------
    def attitude_target(self, msg: Any, t_now_us: int, delay_us: int) -> bool:
        """SET_ATTITUDE_TARGET (checked by ``attitude_target_problem``) as PX4's mavlink receiver reads its type_mask
        for a multicopter (docs/architecture.md, "SET_ATTITUDE_TARGET"):

        * attitude not ignored: the quaternion, and the collective thrust from ``-thrust_body[2]`` with
          THRUST_BODY_SET, else from ``thrust``, else (THROTTLE_IGNORE) zero: PX4 publishes a new setpoint whose
          thrust it never filled in, it does not keep the previous one. Body rates are not used.
        * attitude ignored, roll and pitch rates not: body rates; an ignored yaw rate holds the vehicle's yaw
          rate (PX4's rate controller takes the measured rate for a NaN axis); thrust from ``thrust`` unless
          ignored (zero then); THRUST_BODY_SET is not read in this branch (nor by PX4).
        * otherwise nothing: False (PX4 drops such a message; it does not count as an offboard signal)."""
        mask = int(msg.type_mask)
        sp = OffboardSetpoint(t_effective_us=t_now_us + delay_us)  # thrust_norm 0 unless filled in below
        if not mask & ATTITUDE_IGNORE:
            sp.kind = "attitude"
            q = np.asarray(msg.q, dtype=float)
            sp.q_frd_ned = q / np.linalg.norm(q)
            if mask & THRUST_BODY_SET:
                sp.thrust_norm = -decode_thrust_body(msg)[2]
            elif not mask & THROTTLE_IGNORE:
                sp.thrust_norm = float(msg.thrust)
        elif not mask & (ROLL_RATE_IGNORE | PITCH_RATE_IGNORE):
            sp.kind = "rates"
            yaw_rate = math.nan if mask & YAW_RATE_IGNORE else float(msg.body_yaw_rate)
            sp.rates_frd_radps = np.array([msg.body_roll_rate, msg.body_pitch_rate, yaw_rate], dtype=float)
            if not mask & THROTTLE_IGNORE:
                sp.thrust_norm = float(msg.thrust)
        else:
            return False
        self.pending.append(sp)
        self.commander.offboard_setpoint(t_now_us * 1e-6)
        return True

    def _idle_output(self, yaw_now: float) -> np.ndarray:
        """Motors off, level at the held yaw: what the loop reports and returns while it does not fly."""
        internals = self.internals
        internals.q_sp_frd_ned = wxyz_from_euler_zyx(0.0, 0.0, yaw_now)
        internals.thrust_sp_norm = 0.0
        internals.motor_cmd = np.zeros(len(self.airframe.rotors))
        internals.rate_sp_frd_radps = np.zeros(3)
        internals.torque_norm_frd = np.zeros(3)
        internals.saturated = False
        return internals.motor_cmd

    def position_target(self, msg: Any, t_now_us: int, delay_us: int) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED: position and/or velocity, yaw."""
        target = decode_position_target(msg)
        if target is None:
            return False
        pos, vel, yaw = target
        sp = OffboardSetpoint(kind="position", t_effective_us=t_now_us + delay_us, pos_ned_m=pos, vel_ned_mps=vel)
        sp.yaw_rad = yaw
        self.pending.append(sp)
        self.commander.offboard_setpoint(t_now_us * 1e-6)
        return True

    def command(self, cmd: int, p: tuple[float, ...], t_us: int, preflight: PreflightStatus) -> tuple[int, str]:
        result = self._command(cmd, p, t_us * 1e-6, preflight)
        self.events.extend(self.commander.pop_events())
        return result

    def _command(self, cmd: int, p: tuple[float, ...], t_s: float, preflight: PreflightStatus) -> tuple[int, str]:
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = math.isfinite(p[1]) and abs(p[1] - FORCE_DISARM_MAGIC) < 0.5
            out = self.commander.arm(t_s, p[0] > 0.5, force, preflight)
            return out.result, out.reason
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            base_mode = int(p[0])
            if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mavlink.MAV_RESULT_UNSUPPORTED, "only custom modes are supported"
            sub = int(p[2]) if math.isfinite(p[2]) else 0
            out = self.commander.set_mode(t_s, px4.encode_custom_mode(int(p[1]), sub))
            return out.result, out.reason
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            # param7 is altitude AMSL (PX4); NaN (MAVSDK), or a finite one at or below home, means MIS_TAKEOFF_ALT
            # above home; an infinite one is no altitude at all: the commander denies it.
            alt = None if math.isnan(p[6]) else p[6] - self.home_alt_amsl_m
            out = self.commander.takeoff(t_s, alt if alt is None or alt > 0.0 or math.isinf(alt) else None)
            return out.result, out.reason
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            out = self.commander.land(t_s)
            return out.result, out.reason
        if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            out = self.commander.land(t_s)  # RTL from home-hover is a landing; documented simplification
            return out.result, out.reason
        return mavlink.MAV_RESULT_UNSUPPORTED, f"command {cmd} unsupported"

    # ---- the 100 Hz loop ------------------------------------------------------------------------------
    def update(self, t_us: int, truth: VehicleState, on_ground: bool,
               state_floats: list[float] | None = None) -> np.ndarray:
        """One 100 Hz tick on ``truth``; ``state_floats``: the same state as Python floats in VehicleState's order
        (pos, vel, q, omega first: ``Multirotor.state_floats``), which saves converting ``truth`` again."""
        t_s = t_us * 1e-6
        while self.pending and self.pending[0].t_effective_us <= t_us:
            self.setpoint = self.pending.pop(0)
        thrust_for_ld = self.internals.thrust_sp_norm if self.commander.armed else 0.0
        # pos, vel, q, omega as checked floats, once for everything below
        state = truth_state_floats(truth) if state_floats is None else _checked_floats(state_floats)
        self.landed_state = self.land_detector.update(
            t_s, truth.vel_ned_mps if state is None else state[3:6], thrust_for_ld, self.commander.armed, on_ground
        )
        if state is not None:
            yaw_now = yaw_zyx_floats(*state[6:10])  # Z-Y-X yaw on floats, not an Euler triple
            snapshot = VehicleSnapshot.of_checked(truth.pos_ned_m, truth.vel_ned_mps, self.landed_state, yaw_now)
        else:  # anything else: each part's own checks and errors
            yaw_now = yaw_zyx_floats(*quat.floats(truth.q_frd_ned, 4))
            snapshot = VehicleSnapshot.of_state(truth.pos_ned_m, truth.vel_ned_mps, self.landed_state, yaw_now)
        self.events.extend(self.commander.update(t_s, snapshot))
        source = self.commander.active_setpoint
        if source != self._last_source:
            self.position.reset(yaw_now)
            self._last_source = source
        internals = self.internals
        internals.source = source
        if source == "idle":
            return self._idle_output(yaw_now)
        if source == "offboard" and self.setpoint.kind == "rates":
            rate_sp = self.setpoint.rates_frd_radps
            if np.isnan(rate_sp).any():  # an ignored axis (NaN) holds the measured rate, as PX4's rate controller
                rate_sp = np.where(np.isnan(rate_sp), truth.omega_frd_radps, rate_sp)
            out = self.attitude.update_rates(rate_sp, self.setpoint.thrust_norm, truth.omega_frd_radps, ATTITUDE_DT_S)
            internals.q_sp_frd_ned = truth.q_frd_ned
            internals.thrust_sp_norm = self.setpoint.thrust_norm
        else:
            landed = self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
            idle_on_ground = landed and source in ("hold", "land")
            inputs = self._position_inputs(source, yaw_now)
            if inputs is not None and self.cascade is not None and not idle_on_ground:
                # the position loop's setpoint straight into the attitude cascade: one native call for both
                if state is not None and inputs is self._sp_value and self._sp_floats is not None:
                    pos_out, out = self.cascade.update_floats(self._sp_floats, inputs[2], state, ATTITUDE_DT_S,
                                                              landed, inputs[3])
                else:
                    pos_out, out = self.cascade.update(
                        inputs[0], inputs[1], inputs[2], truth.pos_ned_m, truth.vel_ned_mps, truth.q_frd_ned,
                        truth.omega_frd_radps, ATTITUDE_DT_S, landed, inputs[3],
                    )
                q_sp, thrust = pos_out.q_sp_frd_ned, pos_out.thrust_norm
            else:
                q_sp, thrust = self._attitude_setpoint(source, truth, yaw_now, landed)
                if idle_on_ground:
                    q_sp, thrust = wxyz_from_euler_zyx(0.0, 0.0, yaw_now), 0.0  # spin at idle on the ground
                out = self.attitude.update(q_sp, thrust, truth.q_frd_ned, truth.omega_frd_radps, ATTITUDE_DT_S,
                                           landed=landed)
            internals.q_sp_frd_ned = q_sp
            internals.thrust_sp_norm = thrust
        internals.rate_sp_frd_radps = out.rate_sp_frd_radps
        internals.torque_norm_frd = out.torque_norm_frd
        internals.motor_cmd = out.motor_cmd
        internals.saturated = out.saturated
        return out.motor_cmd

    def _attitude_setpoint(
        self, source: str, truth: VehicleState, yaw_now: float, landed: bool
    ) -> tuple[np.ndarray, float]:
        inputs = self._position_inputs(source, yaw_now)
        if inputs is None:
            return self._direct_setpoint(source, yaw_now)
        pos_sp, vel_sp, yaw, vel_max_up = inputs
        out = self.position.update(pos_sp, vel_sp, yaw, truth.pos_ned_m, truth.vel_ned_mps, ATTITUDE_DT_S, landed,
                                   vel_max_up)
        return out.q_sp_frd_ned, out.thrust_norm

    def _position_inputs(self, source: str, yaw_now: float) -> _PositionInputs | None:
        """(pos_sp, vel_sp, yaw_sp, climb limit) for the position loop, None when ``source`` flies without it."""
        if source == "offboard":
            sp = self.setpoint
            if sp.kind != "position":
                return None
            yaw = sp.yaw_rad if math.isfinite(sp.yaw_rad) else yaw_now
            return sp.pos_ned_m, sp.vel_ned_mps, yaw, None
        if source not in ("hold", "land", "takeoff"):
            return None
        yaw_hold = float(getattr(self.commander, "hold_yaw_rad", yaw_now))
        target = self.commander.takeoff_target_ned_m if source == "takeoff" else self.commander.hold_position_ned_m
        key = (source, *(quat.floats(target, 3) or (id(target),)), yaw_hold)
        if key == self._sp_key and self._sp_value is not None:
            return self._sp_value  # the same setpoint as last tick (Hold: every tick but the first)
        values = self.params.as_mapping()
        vel_max_up = None
        if source == "hold":
            pos_sp, vel_sp = hold_setpoint(target)
        elif source == "land":
            pos_sp, vel_sp = land_setpoint(target, values)
        else:
            pos_sp, vel_sp, vel_max_up = takeoff_setpoint(target, values)
        pos_sp, vel_sp = pos_sp.copy(), vel_sp.copy()  # own copies, read-only: shared by the ticks that reuse them
        pos_sp.flags.writeable = vel_sp.flags.writeable = False
        self._sp_key, self._sp_value = key, (pos_sp, vel_sp, yaw_hold, vel_max_up)
        self._sp_floats = [*pos_sp.tolist(), *vel_sp.tolist()]
        return self._sp_value

    def _direct_setpoint(self, source: str, yaw_now: float) -> tuple[np.ndarray, float]:
        """The attitude setpoint of a source that does not use the position loop."""
        if source == "offboard":
            sp = self.setpoint
            if sp.kind == "attitude":
                return sp.q_frd_ned, sp.thrust_norm
            return wxyz_from_euler_zyx(0.0, 0.0, yaw_now), float(self.params.get("MPC_THR_HOVER"))
        return wxyz_from_euler_zyx(0.0, 0.0, yaw_now), 0.0


_F64 = np.dtype(np.float64)


def truth_state_floats(truth: VehicleState) -> list[float] | None:
    """pos, vel, q, omega of ``truth`` as 13 Python floats when they are float64 vectors of the right sizes and
    all finite (the physics' state: every tick), else None."""
    pos, vel, q, omega = truth.pos_ned_m, truth.vel_ned_mps, truth.q_frd_ned, truth.omega_frd_radps
    nd, f64, s3 = np.ndarray, _F64, (3,)
    if not (type(pos) is nd and type(vel) is nd and type(q) is nd and type(omega) is nd and pos.dtype is f64
            and vel.dtype is f64 and q.dtype is f64 and omega.dtype is f64 and pos.shape == s3 and vel.shape == s3
            and q.shape == (4,) and omega.shape == s3):
        return None
    return _checked_floats([*pos.tolist(), *vel.tolist(), *q.tolist(), *omega.tolist()])


def _checked_floats(values: list[float]) -> list[float] | None:
    """The first 13 of ``values`` if they are all finite numbers, else None."""
    values = values[0:13]
    # one finiteness test for all 13 (NaN or inf anywhere makes the sum non-finite; an overflowing sum of finite
    # numbers only sends the tick to the checking path)
    try:
        return values if len(values) == 13 and math.isfinite(sum(values)) else None
    except TypeError:  # not numbers
        return None


def decode_position_target(msg: Any) -> tuple[np.ndarray, np.ndarray, float] | None:
    """A SET_POSITION_TARGET_LOCAL_NED's (pos_ned_m, vel_ned_mps, yaw_rad), ignored fields NaN, as PX4 and
    ArduCopter read its type_mask; None if it is not in MAV_FRAME_LOCAL_NED, sets nothing or is not finite."""
    if int(msg.coordinate_frame) != mavlink.MAV_FRAME_LOCAL_NED:
        return None
    mask = int(msg.type_mask)
    pos = np.array([msg.x, msg.y, msg.z], dtype=float)
    vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
    if mask & 0b111:
        pos[:] = np.nan
    if mask & 0b111000:
        vel[:] = np.nan
    if np.all(np.isnan(pos)) and np.all(np.isnan(vel)):
        return None
    if not (np.all(np.isfinite(pos) | np.isnan(pos)) and np.all(np.isfinite(vel) | np.isnan(vel))):
        return None
    return pos, vel, math.nan if mask & (1 << 10) else float(msg.yaw)

"""ArduCopter's flight stack at 100 Hz on the plant's controllers: what each copter mode flies, the motor spool
states, ``land_complete`` and the readiness of its EKF.

The attitude loop, mixer, position loop and land detector are the PX4 personality's (``FlightStack``); what
differs is which setpoint each mode feeds them and the motors' spool logic of AP_MotorsMulticopter:
SHUT_DOWN while disarmed and for ARMING_DELAY_SEC after arming (motor interlock off), then GROUND_IDLE whose
spin-up takes MOT_SPOOL_TIME, then full range. On the ground (``land_complete``) a mode with no climb demand keeps
the motors at ground idle (``make_safe_ground_handling``), so a thrust demand during the first ~2.5 s after
arming does not lift the vehicle. Ground idle is modelled as no thrust (MOT_SPIN_ARM spins below lift-off).

Guided climb-rate demands and LOITER's pilot climb rate go through a vertical position/velocity loop of its own
(AC_PosControl's U axis: the altitude target integrates the climb rate), so 0.5 holds altitude without drift.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightcore.frames import wxyz_from_euler_zyx, yaw_zyx_floats
from plant.autopilot import quat
from plant.autopilot.ardupilot import commander as cc
from plant.autopilot.ardupilot.commander import CopterCommander
from plant.autopilot.commander import PreflightStatus, VehicleSnapshot
from plant.autopilot.flight_stack import ATTITUDE_DT_S, FlightStack, decode_position_target, truth_state_floats
from plant.autopilot.params import ParamTable
from plant.dynamics.airframe import GRAVITY_MPS2, Airframe
from plant.dynamics.multirotor import VehicleState
from plant.link.mavlink_endpoint import ATTITUDE_IGNORE, THROTTLE_IGNORE

SHUT_DOWN, GROUND_IDLE, THROTTLE_UNLIMITED = 0, 1, 2
ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
_NAN3 = np.full(3, np.nan)
CLIMB_POS_P = 1.0  # 1/s, altitude error -> climb rate (AC_PosControl PSC_POSZ_P)
CLIMB_VEL_P = 5.0  # 1/s, climb-rate error -> acceleration (PSC_VELZ_P)
CLIMB_VEL_I = 2.0  # 1/s^2
CLIMB_I_MAX = 3.0  # m/s^2
LAND_DETECT_S = 1.5  # on the ground this long after a take-off attempt that did not lift: landed again
CLIMB_ACCEL_MAX_MPS2 = 2.5  # PSC_ACCZ_MAX 250 cm/s^2
CLIMB_ALT_LEASH_M = 1.0  # the altitude target stays this close to the vehicle (no wind-up of the target)


class ClimbRateController:
    """Vertical loop for attitude + climb-rate flight: thrust that keeps a climb rate under any attitude."""

    def __init__(self) -> None:
        self.alt_target_m: float | None = None
        self.vel_ff_mps = 0.0
        self.integ_mps2 = 0.0

    def reset(self) -> None:
        self.alt_target_m, self.integ_mps2 = None, 0.0

    def update(self, climb_mps: float, alt_m: float, vz_up_mps: float, cos_tilt: float, hover_norm: float,
               dt_s: float) -> float:
        if self.alt_target_m is None:
            self.alt_target_m, self.vel_ff_mps = alt_m, vz_up_mps
        # the demanded climb rate shaped by an acceleration limit (AC_PosControl's kinematic shaping), so that a
        # change of demand stops or starts the vehicle smoothly and the altitude target is where it stops
        dv = CLIMB_ACCEL_MAX_MPS2 * dt_s
        self.vel_ff_mps += min(max(climb_mps - self.vel_ff_mps, -dv), dv)
        target = self.alt_target_m + self.vel_ff_mps * dt_s
        self.alt_target_m = min(max(target, alt_m - CLIMB_ALT_LEASH_M), alt_m + CLIMB_ALT_LEASH_M)
        vel_sp = self.vel_ff_mps + CLIMB_POS_P * (self.alt_target_m - alt_m)
        err = vel_sp - vz_up_mps
        self.integ_mps2 = min(max(self.integ_mps2 + CLIMB_VEL_I * err * dt_s, -CLIMB_I_MAX), CLIMB_I_MAX)
        acc_up = CLIMB_VEL_P * err + self.integ_mps2
        thrust = hover_norm * (1.0 + acc_up / GRAVITY_MPS2) / max(cos_tilt, 0.5)
        return min(max(thrust, 0.0), 1.0)


class CopterFlightStack(FlightStack):
    """FlightStack with ArduCopter's commander, modes and spool logic. ``params`` is the internal (PX4-named)
    table of the controllers; ``copter_params`` ArduCopter's."""

    def __init__(self, airframe: Airframe, params: ParamTable, copter_params: ParamTable,
                 home_alt_amsl_m: float = 0.0) -> None:
        super().__init__(airframe, params, home_alt_amsl_m)
        self.cascade = None  # modes feed the position loop and the attitude loop one after the other
        self.copter_params = copter_params
        self.commander: CopterCommander = CopterCommander(copter_params)  # type: ignore[assignment]
        self.climb = ClimbRateController()
        self.spool_state = SHUT_DOWN
        self.spin_up_ratio = 0.0
        self.preflight = PreflightStatus()
        self.t_connected_s = 0.0  # the EKF delays count from here (the plant clock starts at the first connection)
        self._deferred_events: list[Any] = []
        self._pending_copter: list[tuple[int, str, tuple[Any, ...]]] = []
        self._ld_prev = ON_GROUND
        self._t_left_ground_s: float | None = None
        self._ready_prev: tuple[bool, bool] | None = None
        self.on_readiness: Any = None  # called with (ekf_ready, origin_set) when either changes

    # ---- inputs from the link -------------------------------------------------------------------------
    def attitude_target(self, msg: Any, t_now_us: int, delay_us: int) -> bool:
        """Only in GUIDED / GUIDED_NOGPS, as ArduCopter (``in_guided_mode``); a throttle-ignoring one re-inits
        guided (ArduCopter does so), attitude-ignoring rate targets are flown level (rates not modelled)."""
        c = self.commander
        if c.custom_mode not in cc.GUIDED_MODES:
            return False
        mask = int(msg.type_mask)
        if mask & THROTTLE_IGNORE:
            self._pending_copter.append((t_now_us + delay_us, "reinit", ()))
            return False
        if mask & ATTITUDE_IGNORE:
            q = wxyz_from_euler_zyx(0.0, 0.0, yaw_zyx_floats(*quat.floats(self.internals.q_sp_frd_ned, 4)))
        else:
            q = np.asarray(msg.q, dtype=float)
            q = q / np.linalg.norm(q)
        self._pending_copter.append((t_now_us + delay_us, "angle", (q, float(msg.thrust))))
        return True

    def position_target(self, msg: Any, t_now_us: int, delay_us: int) -> bool:
        target = decode_position_target(msg) if self.commander.custom_mode == cc.GUIDED else None
        if target is None:
            return False
        self._pending_copter.append((t_now_us + delay_us, "position", target))
        return True

    def command(self, cmd: int, p: tuple[float, ...], t_us: int, preflight: PreflightStatus) -> tuple[int, str]:
        """As FlightStack's, but a command's texts go out at the next tick, after its COMMAND_ACK (ArduPilot
        queues STATUSTEXT and sends it from its loop; the ACK goes at once)."""
        result = self._command(cmd, p, t_us * 1e-6, preflight)
        self._deferred_events.extend(self.commander.pop_events())
        return result

    def _command(self, cmd: int, p: tuple[float, ...], t_s: float, preflight: PreflightStatus) -> tuple[int, str]:
        c = self.commander
        self._refresh_readiness(t_s)
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                return mavlink.MAV_RESULT_UNSUPPORTED, ""
            out = c.arm(t_s, p[0] == 1.0, p[1] if math.isfinite(p[1]) else 0.0, preflight)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mavlink.MAV_RESULT_UNSUPPORTED, ""
            out = c.set_mode(t_s, int(p[1]))
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            out = c.takeoff(t_s, p[6])  # ArduCopter: param7 is the altitude above home in metres
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            out = c.set_mode(t_s, cc.LAND)
        elif cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            out = c.set_mode(t_s, cc.RTL)
        else:
            return mavlink.MAV_RESULT_UNSUPPORTED, ""
        return out.result, out.reason

    # ---- the 100 Hz loop ------------------------------------------------------------------------------
    def update(self, t_us: int, truth: VehicleState, on_ground: bool,
               state_floats: list[float] | None = None) -> np.ndarray:
        t_s = t_us * 1e-6
        c = self.commander
        if self._deferred_events:
            self.events.extend(self._deferred_events)
            self._deferred_events.clear()
        self._refresh_readiness(t_s)
        while self._pending_copter and self._pending_copter[0][0] <= t_us:
            _, kind, args = self._pending_copter.pop(0)
            if c.custom_mode not in cc.GUIDED_MODES:
                continue
            if kind == "angle":
                c.attitude_target(t_s, *args)
            elif kind == "position":
                c.position_target(t_s, *args)
            else:  # re-init guided: position hold (GUIDED) or level, zero climb (GUIDED_NOGPS)
                c._enter(c.custom_mode)
        pos, vel, q, omega = truth.pos_ned_m, truth.vel_ned_mps, truth.q_frd_ned, truth.omega_frd_radps
        state = truth_state_floats(truth)
        yaw_now = yaw_zyx_floats(*(state[6:10] if state is not None else quat.floats(q, 4)))
        thrust_for_ld = self.internals.thrust_sp_norm if c.armed else 0.0
        detected = self.land_detector.update(t_s, vel, thrust_for_ld, c.armed, on_ground)
        if detected != ON_GROUND or not on_ground:
            self._t_left_ground_s = None
        elif self._t_left_ground_s is None:
            self._t_left_ground_s = t_s
        if c.armed and not c.land_complete and detected == ON_GROUND and (
                self._ld_prev != ON_GROUND or t_s - (self._t_left_ground_s or t_s) > LAND_DETECT_S):
            # touchdown confirmed (the land detector's 1 s, as ArduCopter's), or a take-off that never left
            c.land_complete = True
        self._ld_prev = detected
        if c.land_complete or not c.armed:
            self.landed_state = ON_GROUND
        else:
            self.landed_state = detected if detected != ON_GROUND else mavlink.MAV_LANDED_STATE_TAKEOFF
        c.spool_idle = self.spool_state <= GROUND_IDLE
        snapshot = VehicleSnapshot.of_state(pos, vel, self.landed_state, float(yaw_now))
        self.events.extend(c.update(t_s, snapshot, self.preflight))

        source, q_sp, thrust, climb = self._mode_setpoint(truth, yaw_now)
        demand = source != "idle" and (not c.land_complete or self._wants_takeoff(source, thrust, climb, pos))
        self._update_spool(c, demand)
        internals = self.internals
        internals.source = source
        if self.spool_state != THROTTLE_UNLIMITED or not demand:
            self.position.reset(yaw_now)
            self.climb.reset()
            return self._idle_output(yaw_now)
        if c.land_complete:
            c.land_complete = False  # spooled up with a climb demand: taking off (ModeGuided::angle_control_run)
            self._t_left_ground_s = None
        if source == "climb":
            cos_tilt = 1.0 - 2.0 * (float(q[1]) ** 2 + float(q[2]) ** 2)
            hover = float(self.copter_params.get("MOT_THST_HOVER"))
            thrust = self.climb.update(climb, -float(pos[2]), -float(vel[2]), cos_tilt, hover, ATTITUDE_DT_S)
        out = self.attitude.update(q_sp, thrust, q, omega, ATTITUDE_DT_S, landed=False)
        internals.q_sp_frd_ned, internals.thrust_sp_norm = q_sp, thrust
        internals.rate_sp_frd_radps = out.rate_sp_frd_radps
        internals.torque_norm_frd = out.torque_norm_frd
        internals.motor_cmd = out.motor_cmd
        internals.saturated = out.saturated
        return out.motor_cmd

    def _mode_setpoint(self, truth: VehicleState, yaw_now: float) -> tuple[str, np.ndarray, float, float]:
        """(source, q_sp, thrust, climb rate m/s up): source 'idle', 'thrust' (q and thrust), 'climb' (q, climb rate
        through the vertical loop) or 'position' (q and thrust from the position loop)."""
        c = self.commander
        level = wxyz_from_euler_zyx(0.0, 0.0, c.hold_yaw_rad)
        if not c.armed:
            return "idle", level, 0.0, 0.0
        mode, hold = c.custom_mode, c.hold_position_ned_m
        if mode == cc.STABILIZE:  # no RC: throttle stick at minimum
            return "idle", level, 0.0, 0.0
        if mode in cc.GUIDED_MODES and c.guided_submode == "angle":
            a = c.angle
            if a.use_thrust:
                return "thrust", a.q_frd_ned, a.thrust_norm, a.thrust_norm
            return "climb", a.q_frd_ned, 0.0, a.climb_mps
        if mode == cc.GUIDED:
            if c.guided_submode == "position":
                pos_sp, vel_sp = c.guided_position_ned_m, c.guided_velocity_ned_mps
                yaw = c.guided_yaw_rad if math.isfinite(c.guided_yaw_rad) else c.hold_yaw_rad
                return self._position("position", truth, pos_sp, vel_sp, yaw)
            return self._position("position", truth, hold, _NAN3, c.hold_yaw_rad)
        if mode == cc.LOITER:  # pilot climb rate from a throttle stick at minimum: full descent
            dn = float(self.copter_params.get("PILOT_SPEED_DN")) or float(self.copter_params.get("PILOT_SPEED_UP"))
            return self._position("position", truth, np.array([hold[0], hold[1], np.nan]),
                                  np.array([np.nan, np.nan, dn / 100.0]), c.hold_yaw_rad)
        if mode == cc.BRAKE:
            return self._position("position", truth, hold, _NAN3, c.hold_yaw_rad)
        if mode == cc.LAND:
            return self._land(truth, hold)
        if mode == cc.RTL:
            return self._rtl(truth)
        return "idle", level, 0.0, 0.0

    def _land(self, truth: VehicleState, hold: np.ndarray) -> tuple[str, np.ndarray, float, float]:
        c = self.commander
        if self._t_s_now < c.land_pause_until_s:  # a failsafe's land-with-pause: hold where it began
            return self._position("position", truth, c.hold_position_ned_m, _NAN3, c.hold_yaw_rad)
        p = self.copter_params
        alt_m = -(float(truth.pos_ned_m[2]) - float(c.home_position_ned_m[2]))
        speed = float(p.get("LAND_SPEED"))
        if alt_m > float(p.get("LAND_ALT_LOW")) / 100.0:
            speed = float(p.get("LAND_SPEED_HIGH")) or float(p.get("WPNAV_SPEED_DN"))
        return self._position("position", truth, np.array([hold[0], hold[1], np.nan]),
                              np.array([np.nan, np.nan, speed / 100.0]), c.hold_yaw_rad)

    def _rtl(self, truth: VehicleState) -> tuple[str, np.ndarray, float, float]:
        c = self.commander
        home, pos = c.home_position_ned_m, truth.pos_ned_m
        z_rtl = home[2] - c.rtl_alt_m
        if c.rtl_stage == "climb":
            return self._position("position", truth, np.array([c.hold_position_ned_m[0], c.hold_position_ned_m[1],
                                  z_rtl]), _NAN3, c.hold_yaw_rad)
        if c.rtl_stage == "return":
            speed = float(self.copter_params.get("WPNAV_SPEED")) / 100.0
            d = np.array([home[0] - pos[0], home[1] - pos[1]])
            dist = float(np.hypot(*d))
            step = min(dist, 2.0)  # a carrot this far ahead on the way home, flown at WPNAV_SPEED
            carrot = pos[:2] + (d / dist * step if dist > 1e-6 else 0.0)
            vel = d / dist * min(speed, dist) if dist > 1e-6 else np.zeros(2)
            return self._position("position", truth, np.array([carrot[0], carrot[1], z_rtl]),
                                  np.array([vel[0], vel[1], np.nan]), c.hold_yaw_rad)
        if c.rtl_stage == "loiter":
            return self._position("position", truth, np.array([home[0], home[1], z_rtl]), _NAN3, c.hold_yaw_rad)
        return self._land(truth, np.array([home[0], home[1], z_rtl]))

    def _position(self, source: str, truth: VehicleState, pos_sp: np.ndarray, vel_sp: np.ndarray,
                  yaw: float) -> tuple[str, np.ndarray, float, float]:
        out = self.position.update(pos_sp, vel_sp, yaw, truth.pos_ned_m, truth.vel_ned_mps, ATTITUDE_DT_S,
                                   self.commander.land_complete)
        climb = -float(vel_sp[2]) if math.isfinite(vel_sp[2]) else -(float(pos_sp[2]) - float(truth.pos_ned_m[2]))
        return source, out.q_sp_frd_ned, out.thrust_norm, climb

    def _wants_takeoff(self, source: str, thrust: float, climb: float, pos: np.ndarray) -> bool:
        """On the ground, does the mode ask to leave it? Guided: positive thrust or climb (or a target above);
        LOITER (no stick), BRAKE, LAND, RTL, STABILIZE: no."""
        c = self.commander
        if c.custom_mode not in cc.GUIDED_MODES:
            return False
        if source == "thrust":
            return thrust > 0.0
        return climb > 0.05 if source == "position" else climb > 0.0

    def _update_spool(self, c: CopterCommander, demand: bool) -> None:
        """AP_MotorsMulticopter::output_logic, compactly: interlock off in the arming delay."""
        if not c.armed or c.in_arming_delay:
            self.spool_state, self.spin_up_ratio = SHUT_DOWN, 0.0
            return
        step = ATTITUDE_DT_S / max(float(self.copter_params.get("MOT_SPOOL_TIME")), 0.05)
        if self.spool_state == SHUT_DOWN:
            self.spool_state = GROUND_IDLE
        if self.spool_state == GROUND_IDLE:
            if demand:
                self.spin_up_ratio = min(1.0, self.spin_up_ratio + step)
                if self.spin_up_ratio >= 1.0:
                    self.spool_state = THROTTLE_UNLIMITED
            else:
                self.spin_up_ratio = 1.0 if self.spin_up_ratio >= 1.0 else self.spin_up_ratio + step
        elif not demand:
            self.spool_state = GROUND_IDLE  # landed and idle: back to ground idle

    # ---- readiness ----------------------------------------------------------------------------------------
    def _refresh_readiness(self, t_s: float) -> None:
        c, p = self.commander, self.copter_params
        since_s = t_s - self.t_connected_s
        c.ekf_ready = since_s >= float(p.get("SIM_EKF_READY_S")) - 1e-9
        c.origin_set = c.ekf_ready and since_s >= float(p.get("SIM_ORIGIN_S")) - 1e-9
        self._t_s_now = t_s
        ready = (c.ekf_ready, c.origin_set)
        if ready != self._ready_prev:
            if c.origin_set and self._ready_prev is not None and not self._ready_prev[1]:
                self.events.append(cc.Event(t_s, "ekf", "EKF3 IMU0 origin set"))
            self._ready_prev = ready
            if self.on_readiness is not None:
                self.on_readiness(*ready)

    _t_s_now = 0.0

"""The one way out to the autopilot: every setpoint is bounded (finite, tilt and thrust within limits), none
goes out after the autopilot restarted, and each one sent enters the EKF through the input model.

What answers a tick when nothing else did (``send_default``) is decided here too: it depends on what may be
streamed to a vehicle the companion does not control yet.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from companion.control.fallback import bound_setpoint
from companion.flight.context import Flight
from companion.flight.estimate import StateEstimate
from companion.flight.inputs import EkfInputModel
from companion.flight.outcome import Phase
from companion.flight.status import VehicleStatus
from companion.flight.ticks import TickSource
from companion.link.measurements import attitude_target_from_enu, velocity_target_from_enu


class Setpoints:
    def __init__(self, flight: Flight, status: VehicleStatus, estimate: StateEstimate, ticks: TickSource,
                 inputs: EkfInputModel) -> None:
        self.flight = flight
        self.status = status
        self.estimate = estimate
        self.ticks = ticks
        self.inputs = inputs
        self.last_cmd = (np.zeros(3), 0.0)  # att_cmd_rad, thrust_n actually sent
        self.bounded = 0  # setpoints bounded on the way out
        self._t_bounded_logged_s = -math.inf
        self.in_control = False  # the companion flies the vehicle (what may be streamed depends on it)
        self.last_velocity: tuple[np.ndarray, float] | None = None  # (ENU m/s, yaw) if the last one was a velocity

    def send(self, stamp_ms: int, att_cmd_rad: np.ndarray, thrust_norm: float, thrust_n: float, t_s: float) -> None:
        """The one way out: bounded (finite, tilt and thrust within limits), never after the autopilot restarted."""
        flight = self.flight
        if self.status.autopilot_restarted or flight.link.autopilot is None:
            return
        model, ekf = flight.model, self.estimate.ekf
        yaw_hold = float(ekf.att_rad[2]) if ekf.initialized else 0.0
        bounded = bound_setpoint(att_cmd_rad, thrust_norm, model.limits.max_tilt_rad, yaw_hold, model.hover_thrust)
        if bounded.clipped:
            self.bounded += 1
            if t_s - self._t_bounded_logged_s >= 1.0:  # counted always, logged at most once a second
                self._t_bounded_logged_s = t_s
                flight.event("setpoint", f"setpoint bounded on the way out ({self.bounded} so far): "
                                         f"{bounded.clipped}", logging.ERROR)
            att_cmd_rad, thrust_n = bounded.att_cmd_rad, model.thrust_norm_to_n(bounded.thrust_norm)
        q, thrust = attitude_target_from_enu(bounded.att_cmd_rad, bounded.thrust_norm)
        flight.link.send_attitude_target(stamp_ms, q, thrust)
        self.ticks.answered = True
        self.last_cmd = (np.asarray(att_cmd_rad, dtype=float), float(thrust_n))
        self.last_velocity = None
        self.inputs.feed(t_s, att_cmd_rad, thrust_n)

    def send_velocity(self, stamp_ms: int, vel_enu_mps: np.ndarray, yaw_enu_rad: float, t_s: float) -> None:
        """A velocity (and heading) for the autopilot's own velocity loop to fly (SET_POSITION_TARGET_LOCAL_NED):
        a non-finite one goes out as a stop at the held yaw, a faster one than the vehicle's limit is scaled back.
        The EKF is then driven by what the autopilot commands (its ATTITUDE_TARGET, else a model of its vertical
        velocity loop on the velocity sent: ``EkfInputModel.feed_autopilot_flown``)."""
        flight = self.flight
        if self.status.autopilot_restarted or flight.link.autopilot is None:
            return
        vel = np.asarray(vel_enu_mps, dtype=float).reshape(-1)
        ekf = self.estimate.ekf
        yaw_hold = float(ekf.att_rad[2]) if ekf.initialized else 0.0
        clipped = ""
        if vel.shape != (3,) or not np.all(np.isfinite(vel)):
            vel, clipped = np.zeros(3), "non-finite velocity: stop"
        if not math.isfinite(yaw_enu_rad):
            yaw_enu_rad, clipped = yaw_hold, clipped or "non-finite yaw: held"
        limit = flight.model.limits.max_speed_mps
        speed = float(np.linalg.norm(vel))
        if speed > limit:
            vel, clipped = vel * (limit / speed), f"speed {speed:.2f} m/s scaled to {limit:.2f}"
        if clipped:
            self.bounded += 1
            if t_s - self._t_bounded_logged_s >= 1.0:
                self._t_bounded_logged_s = t_s
                flight.event("setpoint", f"setpoint bounded on the way out ({self.bounded} so far): {clipped}",
                             logging.ERROR)
        vel_ned, yaw_ned = velocity_target_from_enu(vel, yaw_enu_rad)
        flight.link.send_velocity_target(stamp_ms, vel_ned, yaw_ned)
        self.ticks.answered = True
        self.last_velocity = (vel, float(yaw_enu_rad))
        self.inputs.feed_autopilot_flown(t_s, vel)

    def send_idle(self, stamp_ms: int) -> None:
        ekf = self.estimate.ekf
        yaw = float(ekf.att_rad[2]) if ekf.initialized else 0.0
        self.send(stamp_ms, np.array([0.0, 0.0, yaw]), 0.0, 0.0, stamp_ms * 1e-3)

    def send_safe(self, stamp_ms: int) -> None:
        att, thrust_n, thrust_norm = self.flight.safe.command()
        self.send(stamp_ms, att, thrust_norm, thrust_n, stamp_ms * 1e-3)

    def send_last(self, stamp_ms: int) -> None:
        """The last setpoint again; after velocity setpoints a stop at their heading (the mission's end)."""
        if self.last_velocity is not None:
            self.send_velocity(stamp_ms, np.zeros(3), self.last_velocity[1], stamp_ms * 1e-3)
            return
        att, thrust_n = self.last_cmd
        self.send(stamp_ms, att, self.flight.model.thrust_n_to_norm(thrust_n), thrust_n, stamp_ms * 1e-3)

    def send_default(self, stamp_ms: int) -> None:
        """What answers a tick when nothing else did: the safe hover if the vehicle may be flying on it
        (armed and airborne, in or possibly in Offboard), else idle (level, zero thrust).

        Not on an airborne vehicle the companion does not control yet, if the profile says setpoints are obeyed
        outside its offboard mode (ArduCopter's GUIDED: a safe hover streamed while preparing a takeover climbed
        0.99 -> 3.61 m in 1.1 s): nothing then, or in lockstep the tick's SYSTEM_TIME echo."""
        flight, status = self.flight, self.status
        if (flight.phase == Phase.PREARM and status.armed and status.airborne and not self.in_control
                and flight.profile is not None and not flight.profile.stream_before_control):
            self.ticks.release(stamp_ms)
            return
        if status.armed and (status.airborne or flight.phase == Phase.FLY):
            ekf = self.estimate.ekf
            if flight.phase == Phase.PREARM and ekf.initialized:
                flight.safe.yaw_rad = float(ekf.att_rad[2])  # taking over: hold the yaw the vehicle has
            self.send_safe(stamp_ms)
        else:
            self.send_idle(stamp_ms)

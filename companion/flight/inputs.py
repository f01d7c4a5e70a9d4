"""The EKF's input model: what enters eq. 1 for a setpoint sent, and when it acts on the vehicle.

The command is the input only when the vehicle does what it was told: airborne in the offboard mode, or lifting
off. The autopilot flying (Hold, Land, before a takeover) and the ground holding the vehicle up are modelled
instead, or the disturbance estimate would swallow the difference.
"""

from __future__ import annotations

import math

import numpy as np

from companion.flight.context import Flight
from companion.flight.estimate import StateEstimate
from companion.flight.status import VehicleStatus
from companion.flight.ticks import TickSource
from companion.model.vehicle_model import GRAVITY_MPS2


class EkfInputModel:
    def __init__(self, flight: Flight, status: VehicleStatus, estimate: StateEstimate, ticks: TickSource) -> None:
        self.flight = flight
        self.status = status
        self.estimate = estimate
        self.ticks = ticks

    def effect_time_s(self, t_s: float) -> float:
        """When a setpoint sent now for instant ``t_s`` acts on the vehicle: in real time after the uplink's
        delay (and the computation since ``t_s``); in lockstep at ``t_s`` (the plant applies it at the tick);
        its attitude then after the autopilot's own dead time (the vehicle model's ``attitude_delay_s``), so the
        EKF queues the command until then and the MPC plans from the state it will act on (a Smith predictor).
        The thrust after the model's ``thrust_delay_s`` instead when it has one (``effect_times_s``; identified:
        an attitude loop's own lag is not the thrust's), else the same dead time (a transport delay, as PX4
        SIH's)."""
        return self.ticks.arrival_time_s(t_s) + self.flight.model.attitude_delay_s

    def effect_times_s(self, t_s: float) -> tuple[float, float]:
        """``effect_time_s`` of the attitude and of the thrust of one setpoint, from one reading of the clock
        (two readings would split one command into two inputs microseconds apart)."""
        model = self.flight.model
        t_att = self.effect_time_s(t_s)
        thrust_dead_s = model.thrust_delay_s
        if thrust_dead_s is None:
            return t_att, t_att
        return t_att, t_att - model.attitude_delay_s + thrust_dead_s

    def produced_thrust_n(self, t_s: float, thrust_n: float) -> float:
        """The thrust the vehicle gives at ``t_s`` for a command of ``thrust_n``: none while disarmed or
        before its motors run (the profile's arming delay + spool-up after our arming), else the command."""
        if not self.status.armed or t_s < self.status.t_motors_ready_s:
            return 0.0
        return float(thrust_n)

    def feed(self, t_s: float, att_cmd_rad: np.ndarray, thrust_n: float) -> None:
        """The input for the setpoint just sent for instant ``t_s`` (as sent: bounded), into the EKF."""
        ekf, status, model = self.estimate.ekf, self.status, self.flight.model
        if not ekf.initialized:
            return
        latest_att = self.estimate.latest_att
        if status.airborne and not status.offboard and latest_att is not None:
            # The autopilot flies (Hold, Land, before a takeover): our setpoint is ignored, so eq. 1 is driven by
            # what the vehicle does, its measured attitude with the thrust that holds its height, so the
            # disturbance estimate does not absorb the difference.
            self._feed_measured(t_s)
        elif status.airborne or (self.produced_thrust_n(self.effect_time_s(t_s), thrust_n)
                                 > model.mass_kg * GRAVITY_MPS2 and status.lifting_off()):
            # eq. 1 gets the command when the vehicle does: a delayed uplink delays it (queued in the EKF)
            t_att_s, t_thrust_s = self.effect_times_s(t_s)
            ekf.set_input(t_att_s, np.asarray(att_cmd_rad, dtype=float), float(thrust_n), t_thrust_s)
        else:
            # On the ground the ground carries the weight: feed eq. 1 a hover input so the disturbance
            # estimate does not swallow the ground reaction. Also while more than the weight is commanded
            # but not produced (disarmed, ArduCopter's arming delay and spool-up: it ran the disturbance to
            # -9.9 N and reset the EKF) or not yet lifting the vehicle (measured climb, land detector).
            t_att_s, t_thrust_s = self.effect_times_s(t_s)
            ekf.set_input(t_att_s, np.array([0.0, 0.0, att_cmd_rad[2]]), model.mass_kg * GRAVITY_MPS2, t_thrust_s)

    def feed_autopilot_flown(self, t_s: float) -> None:
        """A velocity setpoint went out: the autopilot's own loops choose the attitude and the thrust, so eq. 1 is
        driven by what the vehicle does (as while the autopilot flies on its own), on the ground a hover input."""
        ekf = self.estimate.ekf
        if not ekf.initialized:
            return
        if self.status.airborne and self.estimate.latest_att is not None:
            self._feed_measured(t_s)
        else:
            t_att_s, t_thrust_s = self.effect_times_s(t_s)
            model = self.flight.model
            ekf.set_input(t_att_s, np.array([0.0, 0.0, float(ekf.att_rad[2])]), model.mass_kg * GRAVITY_MPS2,
                          t_thrust_s)

    def _feed_measured(self, t_s: float) -> None:
        """The measured attitude as the command (the first-order response then stays on it) and the thrust that
        holds the height at that tilt."""
        model, latest_att = self.flight.model, self.estimate.latest_att
        assert latest_att is not None
        att = latest_att.att_rad
        tilt_cos = max(math.cos(att[0]) * math.cos(att[1]), 0.5)
        self.estimate.ekf.set_input(t_s, att / model.gain, model.mass_kg * GRAVITY_MPS2 / tilt_cos)

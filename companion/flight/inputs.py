"""The EKF's input model: what enters eq. 1 for a setpoint sent, and when it acts on the vehicle.

The command is the input only when the vehicle does what it was told: airborne in the offboard mode, or lifting
off. The autopilot flying (Hold, Land, before a takeover) and the ground holding the vehicle up are modelled
instead, or the disturbance estimate would swallow the difference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from companion.flight.context import Flight
from companion.flight.estimate import StateEstimate
from companion.flight.status import VehicleStatus
from companion.flight.ticks import TickSource
from companion.link.measurements import AttitudeTargetMeasurement
from companion.model.vehicle_model import GRAVITY_MPS2

# An ATTITUDE_TARGET older than this is not what the autopilot commands now (streamed at 10 Hz or more: a few
# missed in a row), so eq. 1 falls back on the velocity-loop model below.
ATTITUDE_TARGET_MAX_AGE_S = 0.3
# Without ATTITUDE_TARGET (ArduCopter need not stream it) the autopilot's vertical velocity loop is modelled as
# PX4's: a P gain from climb-rate error to acceleration (MPC_Z_VEL_P_ACC, default 4.0 1/s), the acceleration
# bounded both ways by PX4's MPC_ACC_UP_MAX default (4 m/s^2). The integrator (the learnt hover thrust) is left
# to the EKF's disturbance, which models exactly that thrust-map error.
VELOCITY_LOOP_Z_GAIN_PER_S = 4.0
VELOCITY_LOOP_Z_ACC_LIMIT_MPS2 = 4.0
_MIN_TILT_COS = 0.5  # a tilt beyond 60 deg is no hover: the thrust that would hold the height is not asked for


def _tilt_cos(att_rad: np.ndarray) -> float:
    """cos(roll) cos(pitch): the share of the thrust that holds the weight, bounded below at 60 deg of tilt."""
    return max(math.cos(att_rad[0]) * math.cos(att_rad[1]), _MIN_TILT_COS)

AttitudeSource = Literal["attitude_target", "measured", "hover"]
ThrustSource = Literal["attitude_target", "velocity_loop", "hover"]


@dataclass(frozen=True, slots=True)
class AutopilotFlownInput:
    """eq. 1's input while the autopilot flies our velocity targets, and where each part came from (for the
    tests and the log: a thrust that is the autopilot's own is not one modelled)."""

    t_att_s: float
    att_cmd_rad: np.ndarray
    t_thrust_s: float
    thrust_n: float
    att_source: AttitudeSource
    thrust_source: ThrustSource
    target: AttitudeTargetMeasurement | None = None  # the ATTITUDE_TARGET used, if one was


class EkfInputModel:
    def __init__(self, flight: Flight, status: VehicleStatus, estimate: StateEstimate, ticks: TickSource) -> None:
        self.flight = flight
        self.status = status
        self.estimate = estimate
        self.ticks = ticks
        # feed_autopilot_flown: the ATTITUDE_TARGET already in the EKF (each goes in once, at its own stamp) and
        # the stamp of the last input it fed (so that inputs go in in order)
        self._target_fed: AttitudeTargetMeasurement | None = None
        self._t_flown_fed_s = -math.inf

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

    def feed_autopilot_flown(self, t_s: float, vel_cmd_enu_mps: np.ndarray) -> None:
        """A velocity setpoint (``vel_cmd_enu_mps``, as sent) went out for instant ``t_s``: the autopilot's own loops
        choose the attitude and the thrust, so eq. 1 gets theirs (``autopilot_flown_input``). An ATTITUDE_TARGET
        goes in once, at its own stamp (a later one re-filters from there: the EKF takes late inputs)."""
        chosen = self.autopilot_flown_input(t_s, vel_cmd_enu_mps)
        if chosen is None:
            return
        if chosen.target is not None:
            if chosen.target is self._target_fed:
                return  # in the EKF already, held until the next one
            self._target_fed = chosen.target
        self._t_flown_fed_s = chosen.t_att_s
        self.estimate.ekf.set_input(chosen.t_att_s, chosen.att_cmd_rad, chosen.thrust_n, chosen.t_thrust_s)

    def autopilot_flown_input(self, t_s: float, vel_cmd_enu_mps: np.ndarray) -> AutopilotFlownInput | None:
        """eq. 1's input for a velocity setpoint sent for ``t_s``; None before the EKF has started.

        Airborne: the autopilot's own setpoint, its last ATTITUDE_TARGET if within ``ATTITUDE_TARGET_MAX_AGE_S``
        (attitude over the model gain, as a command; thrust through the thrust map), stamped when it was the
        setpoint. Without one (or for a part its type_mask ignores) the measured attitude and a model of the
        vertical velocity loop: thrust = m (g + a_z) / cos(tilt), a_z = clip(K_z (v_cmd_z - v_z), +-a_lim). The
        thrust that merely holds the height would be wrong whenever the loop accelerates (the take-off climb:
        it rang the EKF's divergence gate). On the ground a hover input: the ground carries the weight."""
        ekf, model = self.estimate.ekf, self.flight.model
        if not ekf.initialized:
            return None
        latest_att = self.estimate.latest_att
        if not (self.status.airborne and latest_att is not None):
            t_att_s, t_thrust_s = self.effect_times_s(t_s)
            return AutopilotFlownInput(t_att_s, np.array([0.0, 0.0, float(ekf.att_rad[2])]), t_thrust_s,
                                       model.mass_kg * GRAVITY_MPS2, "hover", "hover")
        target = self.estimate.latest_att_target
        if target is not None and abs(t_s - target.t_s) > ATTITUDE_TARGET_MAX_AGE_S:
            target = None
        att = latest_att.att_rad if target is None or target.att_rad is None else target.att_rad
        att_source: AttitudeSource = "measured" if target is None or target.att_rad is None else "attitude_target"
        if target is not None and target.thrust_norm is not None:
            thrust_n, thrust_source = model.thrust_norm_to_n(target.thrust_norm), "attitude_target"
        else:
            thrust_n, thrust_source = self._velocity_loop_thrust_n(latest_att.att_rad, vel_cmd_enu_mps), "velocity_loop"
        if target is None:
            t_att_s = t_thrust_s = t_s
        else:
            # at the setpoint's own stamp, but not before the last input this fed (a modelled one at a later tick
            # would override it) nor past this tick (a clock that went back: the autopilot restarted); the
            # thrust's longer dead time (thrust_delay_s), if identified, is still to come
            t_att_s = max(target.t_s, min(self._t_flown_fed_s, t_s))
            extra_s = 0.0 if model.thrust_delay_s is None else max(model.thrust_delay_s - model.attitude_delay_s, 0.0)
            t_thrust_s = t_att_s + extra_s
        # the autopilot's setpoint is what our attitude command would be (the vehicle answers it with the model's
        # gain); a measured attitude is the response, so over the gain it is the command that holds it
        att_cmd = np.asarray(att, dtype=float) / (1.0 if att_source == "attitude_target" else model.gain)
        return AutopilotFlownInput(t_att_s, att_cmd, t_thrust_s, thrust_n, att_source, thrust_source, target)

    def _velocity_loop_thrust_n(self, att_rad: np.ndarray, vel_cmd_enu_mps: np.ndarray) -> float:
        """The thrust a P velocity loop on the vertical axis asks for: the climb-rate error to the command just
        sent as an acceleration (bounded), over the measured tilt."""
        model = self.flight.model
        vz_cmd = float(np.asarray(vel_cmd_enu_mps, dtype=float).reshape(-1)[2])
        vz_err = vz_cmd - float(self.estimate.ekf.vel_enu_mps[2])
        acc_z = VELOCITY_LOOP_Z_GAIN_PER_S * vz_err if math.isfinite(vz_err) else 0.0
        acc_z = min(max(acc_z, -VELOCITY_LOOP_Z_ACC_LIMIT_MPS2), VELOCITY_LOOP_Z_ACC_LIMIT_MPS2)
        return model.mass_kg * (GRAVITY_MPS2 + acc_z) / _tilt_cos(att_rad)

    def _feed_measured(self, t_s: float) -> None:
        """The measured attitude as the command (the first-order response then stays on it) and the thrust that
        holds the height at that tilt."""
        model, latest_att = self.flight.model, self.estimate.latest_att
        assert latest_att is not None
        att = latest_att.att_rad
        self.estimate.ekf.set_input(t_s, att / model.gain, model.mass_kg * GRAVITY_MPS2 / _tilt_cos(att))

"""The EKF and what it stands on: the position source's measurement model, the freshness and innovation
monitors, the latest measurements and the last sane disturbance. Restarts (a divergence, a cleared fault, a
rebooted autopilot) happen here, so that they all restart the same way.
"""

from __future__ import annotations

import logging

import numpy as np

from companion.estimation.ekf import DisturbanceEKF
from companion.estimation.health import Freshness
from companion.estimation.sources import Detection, measurement_model
from companion.flight.context import Flight
from companion.link.measurements import (
    AttitudeMeasurement,
    AttitudeTargetMeasurement,
    PositionMeasurement,
    VelocityMeasurement,
)


class StateEstimate:
    def __init__(self, flight: Flight) -> None:
        self.flight = flight
        mission = flight.mission
        estimation = mission.estimation
        # the position/velocity source's model; `auto` flies motion capture's until SourceDetector decides
        self.measurement = measurement_model("mocap" if estimation.source == "auto" else estimation.source,
                                             estimation, flight.model.measurement_noise)
        self.ekf = DisturbanceEKF(flight.model, self.measurement.ekf)
        self.freshness = Freshness(mission.faults.stale_after_s)
        self.innovations = self.measurement.monitor.monitor()
        self.latest_pos: PositionMeasurement | None = None
        self.latest_att: AttitudeMeasurement | None = None
        self.latest_vel: VelocityMeasurement | None = None
        # the autopilot's own attitude and thrust setpoint (ATTITUDE_TARGET): eq. 1's input on velocity targets
        self.latest_att_target: AttitudeTargetMeasurement | None = None
        self.sane_dist_enu_n = np.zeros(3)  # the disturbance last estimated while the filter was healthy
        self.ekf_resets = 0  # divergence resets and restarts after a fault

    def use_source(self, detection: Detection) -> None:
        """The position source decided (``estimation.source: auto``): its noise and its divergence tests."""
        flight = self.flight
        self.measurement = measurement_model(detection.source, flight.mission.estimation,
                                             flight.model.measurement_noise)
        self.ekf.retune(self.measurement.ekf)
        self.innovations = self.measurement.monitor.monitor()
        flight.event("estimation", f"position source: {detection.reason}; measurement model "
                                   f"{self.measurement.describe()}")

    def reset(self, why: str) -> bool:
        """Restart the EKF at the latest measurements with the last sane disturbance; False if there are none.

        The disturbance restarts at the last value seen while the filter was healthy (not zero): it is the
        slowest state to re-converge (seconds) and what it models (wind, mass and thrust-map error) does not
        change when the filter goes wrong, while zero would drop the vehicle by the weight error at once. It
        restarts with its initial uncertainty, so a wrong value is corrected as fast as a fresh start would.
        """
        pos, att = self.latest_pos, self.latest_att
        if pos is None or att is None:
            return False
        vel = None
        if self.latest_vel is not None and abs(self.latest_vel.t_s - pos.t_s) < 0.1:
            vel = self.latest_vel.vel_enu_mps
        self.ekf.reset(pos.t_s, pos.pos_enu_m, vel, att.att_rad, dist_enu_n=self.sane_dist_enu_n)
        self.innovations.clear()
        self.ekf_resets += 1
        self.flight.event("ekf", f"{why}: EKF reset #{self.ekf_resets} at {np.round(pos.pos_enu_m, 3).tolist()} m, "
                                 f"disturbance {np.round(self.sane_dist_enu_n, 3).tolist()} N", logging.WARNING)
        return True

    def restart(self) -> None:
        """The autopilot restarted: everything it said before is stale, the filter starts over uninitialised."""
        self.ekf = DisturbanceEKF(self.flight.model, self.measurement.ekf)
        self.freshness.reset()
        self.innovations.clear()
        self.latest_pos = self.latest_att = self.latest_vel = None
        self.latest_att_target = None

"""Measurements into the EKF as they arrive (eq. 2: position, velocity, attitude), with what is decided on the
way: the position source (``estimation.source: auto``), the companion's own injected faults
(``run --inject-fault``), the filter's start and its divergence tests. The autopilot's own setpoint
(ATTITUDE_TARGET) is kept beside them: eq. 1's input while it flies our velocity targets (``inputs``).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from companion.estimation.sources import SourceDetector
from companion.flight.context import Flight
from companion.flight.estimate import StateEstimate
from companion.flight.faults import FaultSupervisor
from companion.flight.outcome import Phase
from companion.flight.status import VehicleStatus
from companion.flight.ticks import TickSource
from companion.link.measurements import (
    AttitudeMeasurement,
    AttitudeTargetMeasurement,
    MeasurementDecoder,
    PositionMeasurement,
    VelocityMeasurement,
)
from companion.link.self_faults import SelfFaults


class MeasurementIntake:
    def __init__(self, flight: Flight, status: VehicleStatus, estimate: StateEstimate, faults: FaultSupervisor,
                 ticks: TickSource) -> None:
        self.flight = flight
        self.status = status
        self.estimate = estimate
        self.faults = faults
        self.ticks = ticks
        self.decoder = MeasurementDecoder()
        self.self_faults = SelfFaults(flight.opts.self_faults)
        self._detector: SourceDetector | None = None  # set at connect for `auto`, None once decided

    def start_detection(self) -> None:
        """At connect: `auto` watches the positions (or asks the profile), anything else is the mission's."""
        if self.flight.mission.estimation.source == "auto":
            self._detector = SourceDetector(self.flight.profile)
        else:
            self.flight.event("estimation", "position source set by the mission: "
                                            f"{self.estimate.measurement.describe()}")

    def reset(self) -> None:
        """The autopilot restarted: its message streams start over."""
        self.decoder.reset()

    def on_message(self, kind: str, msg: Any) -> None:
        if kind not in ("LOCAL_POSITION_NED", "ATTITUDE", "ATTITUDE_TARGET"):
            return  # the EKF's measurements (eq. 2: position, velocity, attitude) and the autopilot's setpoint
        offset_up_m = 0.0
        if self.self_faults:  # an injected fault (``--inject-fault``); the clock is read only when there is one
            mission_t_s = self._mission_time_s()
            if self.self_faults.drops(kind, mission_t_s):
                return  # the measurement never reached us
            offset_up_m = self.self_faults.position_offset_up_m(mission_t_s)
        try:
            measurements = self.decoder.decode(msg)
        except ValueError as exc:
            self.flight.event("measurement", f"rejected {kind}: {exc}", logging.WARNING)
            return
        for m in measurements:
            if offset_up_m and isinstance(m, PositionMeasurement):
                m = PositionMeasurement(m.t_s, m.pos_enu_m + np.array([0.0, 0.0, offset_up_m]))
            self.ingest(m)

    def _mission_time_s(self) -> float | None:
        """Seconds since the companion took control (None before): the clock of ``--inject-fault``."""
        flight = self.flight
        return self.ticks.now_s() - flight.t_fly0_s if flight.phase in (Phase.FLY, Phase.LAND) else None

    def ingest(self, m: Any) -> None:
        est, flight = self.estimate, self.flight
        if isinstance(m, PositionMeasurement):
            est.latest_pos = m
            est.freshness.note_position(m.t_s)
            self._detect_source(m)
            if not est.ekf.initialized:
                if est.latest_att is None:
                    return
                est.ekf.initialize(m.t_s, m.pos_enu_m, att_rad=est.latest_att.att_rad)
                est.innovations.clear()
                flight.event("ekf", f"EKF initialised at {np.round(m.pos_enu_m, 3).tolist()} m (ENU)")
                return
            result = est.ekf.update_position(m.t_s, m.pos_enu_m)
            if not (flight.phase == Phase.FLY and self.status.airborne):
                # The ground's reaction is outside eq. 1: lift-off and touch-down are not divergence.
                est.innovations.clear()
                return
            est.innovations.note(result.nis, result.reason, m.pos_enu_m)
            verdict = est.innovations.verdict()
            if not verdict.ok:
                self.faults.note_divergence(m.t_s, verdict.reason)
        elif isinstance(m, VelocityMeasurement):
            est.latest_vel = m
            if est.ekf.initialized:
                est.ekf.update_velocity(m.t_s, m.vel_enu_mps)
                pos = est.latest_pos
                if flight.phase == Phase.FLY and self.status.airborne and pos is not None and pos.t_s == m.t_s:
                    est.innovations.note_pair(m.t_s, pos.pos_enu_m, m.vel_enu_mps)  # one LOCAL_POSITION_NED
        elif isinstance(m, AttitudeMeasurement):
            est.latest_att = m
            est.freshness.note_attitude(m.t_s)
            if est.ekf.initialized:
                est.ekf.update_attitude(m.t_s, m.att_rad)
        elif isinstance(m, AttitudeTargetMeasurement):
            # not a measurement of eq. 2: the autopilot's own setpoint, eq. 1's input while it flies our
            # velocity targets (``EkfInputModel.feed_autopilot_flown``)
            est.latest_att_target = m

    def _detect_source(self, m: PositionMeasurement) -> None:
        """``estimation.source: auto``: positions on the ground until the detector can decide; airborne, armed
        or flying it decides at once on what it has (too little: the autopilot-estimate model, the safe side)."""
        detector = self._detector
        if detector is None:
            return
        on_ground = not self.status.armed and self.flight.phase in (Phase.CONNECT, Phase.PREARM)
        if on_ground:
            detector.note(m.t_s, m.pos_enu_m)
            if not detector.ready:
                return
        detection = detector.decide()
        self._detector = None
        self.estimate.use_source(detection)

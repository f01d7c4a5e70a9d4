"""What is done once, around the flight: connect (the autopilot's profile, its parameters and streams, the
hover thrust that calibrates the thrust map), place the mission and plan the recipe, and at the end restore
every parameter the companion wrote.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.control.fallback import SafeHover
from companion.flight.context import Flight
from companion.flight.estimate import StateEstimate
from companion.flight.intake import MeasurementIntake
from companion.flight.mission_clock import MissionClock
from companion.flight.selection import ControllerSelection
from companion.flight.status import VehicleStatus
from companion.flight.ticks import TickSource
from companion.link.autopilot import (
    HOVER_THRUST_WARN_FRACTION,
    ConfigureReport,
    ParamWrite,
    configure_autopilot,
    hover_thrust_disagreement,
    restore_params,
    select_profile,
)
from companion.link.connection import LinkEvent
from companion.mission.paths import ArcLengthPath, contouring_path
from companion.mission.reference import MissionReference, mission_reference
from flightcore.frames import ned_to_enu

HOME_POSITION_WAIT_S = 1.5  # an airborne takeover asks where the vehicle took off; without an answer: the origin
PARAM_RESTORE_TIMEOUT_S = 10.0


class AutopilotSetup:
    def __init__(self, flight: Flight, status: VehicleStatus, estimate: StateEstimate, ticks: TickSource,
                 intake: MeasurementIntake) -> None:
        self.flight = flight
        self.status = status
        self.estimate = estimate
        self.ticks = ticks
        self.intake = intake
        # the autopilot profile's parameters written (and restored at the end), its notes, its hover thrust
        self.config_report = ConfigureReport()

    async def connect(self, on_message: Callable[[Any], None], on_event: Callable[[LinkEvent], None]) -> None:
        """The first heartbeat chooses the profile; then the link is served and the autopilot configured."""
        flight = self.flight
        link, opts = flight.link, flight.opts
        info = await link.wait_heartbeat(opts.connect_timeout_s)
        flight.profile = select_profile(info, rates_hz=flight.mission.stream_rates_hz or None)
        self.intake.start_detection()
        self.status.adopt(info)  # what the vehicle is doing now (a companion restarted mid-flight: airborne)
        flight.event("connect", f"connected to {flight.profile.name} (system {info.system_id}) at {opts.url}")
        link.subscribe("*", on_message)
        link.on_event(on_event)
        self.status.readiness = flight.profile.readiness()
        # stream rates, ArduPilot's GUID_OPTIONS and GCS failsafe, the hover thrust: every write an event, each
        # recorded in self.config_report as it is made so that the end restores it even if this raises
        await configure_autopilot(link, flight.profile, companion_sysid=opts.source_system,
                                  report=self.config_report, on_write=self._on_param_write)
        for note in self.config_report.notes:
            flight.event("params", note, logging.WARNING)
        self.adopt_hover_thrust(self.config_report.hover_thrust)

    def adopt_hover_thrust(self, hover_thrust: float | None) -> None:
        """Calibrate the linear thrust map (``thrust_n = u m g / hover``) with the autopilot's hover thrust.

        The autopilot's value (PX4's MPC_THR_HOVER, ArduCopter's MOT_THST_HOVER, both learnt in flight by
        default) is what holds this vehicle up, battery, payload and motors included; the model's is what held
        the identified one. With the model's, a safe hover on ArduCopter (0.39) commanded 0.515 and climbed to
        6-8.5 m. The newtons stay the model's (mass, drag): an error there is the disturbance estimate's."""
        flight = self.flight
        name = flight.profile.hover_thrust_param
        model_hover = flight.model.hover_thrust
        if hover_thrust is None:
            flight.event("model", f"no {name} from the autopilot: the thrust map is the vehicle model's "
                                  f"(hover {model_hover:.3f})", logging.WARNING)
            return
        off = hover_thrust_disagreement(hover_thrust, model_hover)
        warn = off > HOVER_THRUST_WARN_FRACTION
        check = ": more than 10 %, check the model (mass, motors)" if warn else ""
        flight.event("model", f"{name} = {hover_thrust:.3f}, the vehicle model's hover_thrust {model_hover:.3f} "
                              f"({100 * off:.0f} % apart{check}): thrust map and safe hover from the autopilot's",
                     logging.WARNING if warn else logging.INFO)
        if hover_thrust == model_hover:
            return
        flight.model = flight.model.with_hover_thrust(hover_thrust)
        flight.selection = ControllerSelection(flight.mission, flight.model, flight.opts.lockstep)
        flight.safe = SafeHover(flight.model, flight.cfg.limits(flight.model))
        self.estimate.ekf.model = flight.model  # newtons in, newtons out: its dynamics do not change, the log's does

    def _on_param_write(self, write: ParamWrite) -> None:
        self.flight.event("params", f"parameter written: {write.describe()}; restored when the companion ends",
                          logging.WARNING)

    async def prepare_flight(self) -> None:
        """The reference from where the vehicle sits, and the recipe's plan: done before the setpoint stream
        starts, because the recipe measures solve times (seconds), in a worker thread so the link stays served."""
        flight = self.flight
        mission = flight.mission
        takeoff_enu_m = await self._takeoff_point_enu_m()
        ekf = self.estimate.ekf
        heading_rad = ekf.yaw_wrapped_rad  # no mission yaw: hold the heading it has (no turn on take-off)
        reference = flight.reference = mission_reference(mission, home_enu_m=ekf.pos_enu_m.copy(),
                                                         takeoff_enu_m=takeoff_enu_m, heading_rad=heading_rad)
        frame = "the autopilot's local frame" if mission.frame == "local" else (
            f"the take-off point {np.round(takeoff_enu_m, 3).tolist()} m (local ENU)")
        yaw = mission.trajectory.yaw_rad
        flight.event("mission", f"mission placed relative to {frame}, yaw " + (
            f"{yaw:.3f} rad (mission)" if yaw is not None else f"{heading_rad:.3f} rad (heading held)"))
        path = self._contouring(reference)
        plan = await asyncio.to_thread(flight.selection.plan_segments, reference.track_start_s, reference.duration_s,
                                       path)
        for seg in plan:
            flight.event("recipe", f"{seg.t0_s:6.1f}-{seg.t1_s:6.1f} s: {seg.controller} ({seg.reason})")
            if flight.runlog is not None:
                flight.runlog.recipe(self.ticks.now_s(), seg.details)

    def _contouring(self, reference: MissionReference) -> tuple[ArcLengthPath, float] | None:
        """For a contouring controller: the placed track's path and the distance to its end, and the mission
        clock that holds the reference in the track until the controller is done (else the identity clock)."""
        flight = self.flight
        flight.clock = MissionClock()
        kind = flight.selection.contouring_kind
        if kind is None:
            return None
        track = reference.pieces[reference.labels.index("track")]  # the trajectory as placed
        path, end_m = contouring_path(track)
        factor = flight.mission.controller.mpcc.time_limit_factor
        flight.clock = MissionClock.contouring(reference.track_start_s, reference.track_end_s, factor)
        flight.event("mission", f"{kind} follows the track's path: {end_m:.2f} m ({path.length_m:.2f} m a lap, "
                                f"{'closed' if path.closed else 'open'}); the track ends when it is done, at the "
                                f"latest {factor:g} x {reference.track_end_s - reference.track_start_s:.1f} s "
                                "after it starts")
        return path, end_m

    async def _takeoff_point_enu_m(self) -> np.ndarray:
        """The origin of the mission's positions (``frame: takeoff``; docs/missions.md, "Placement").

        On the ground (or armed, not yet airborne): where the vehicle stands. Taking over an airborne vehicle:
        where it took off, the autopilot's HOME_POSITION (PX4 sets it at arming, on the ground; asked for now,
        so that a mission flown by a previous companion keeps its place), else the local frame's origin (the
        ground level the autopilot's frame was started at; ArduPilot reports home at its origin)."""
        flight = self.flight
        if not (self.status.armed and self.status.airborne) or flight.mission.frame == "local":
            return self.estimate.ekf.pos_enu_m.copy()
        link = flight.link
        info = link.autopilot
        waiter = asyncio.ensure_future(link.recv_match(
            "HOME_POSITION", lambda m: info is None or m.get_srcSystem() == info.system_id,
            timeout_s=HOME_POSITION_WAIT_S))
        if info is not None:
            with contextlib.suppress(OSError):
                link.send_message(link.mav.command_long_encode(
                    info.system_id, info.component_id, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                    mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0))
        home = await waiter
        point = None if home is None else ned_to_enu(np.array([home.x, home.y, home.z], dtype=float))
        if point is None or not np.all(np.isfinite(point)):
            flight.event("mission", "no HOME_POSITION from the autopilot: the mission is placed relative to the "
                                    "local frame's origin", logging.WARNING)
            return np.zeros(3)
        return point

    async def restore_params(self) -> None:
        """Put back every parameter the companion wrote (normal end, fault end, Ctrl-C, a refusal), unless the
        vehicle is still armed: then it flies on them (GUIDED's thrust semantics, the GCS failsafe that lands it
        once the companion's heartbeat stops), and they stay, said in the log."""
        flight, status = self.flight, self.status
        writes = self.config_report.writes
        if not writes or not flight.link.is_open:
            return
        names = ", ".join(w.describe() for w in writes)
        if status.armed or status.link_lost:
            why = "the vehicle is still armed and flies on them" if status.armed else "the link is lost"
            flight.event("params", f"parameters not restored ({why}): {names}", logging.WARNING)
            return

        def restored(write: ParamWrite, echoed: float | None) -> None:
            if echoed is not None and math.isclose(echoed, write.old_value, abs_tol=1e-6):
                flight.event("params", f"parameter restored: {write.name} = {write.old_value:g}")
            else:
                flight.event("params", f"parameter NOT restored: {write.name} (wanted {write.old_value:g}, "
                                       f"autopilot says {echoed})", logging.ERROR)

        try:
            await asyncio.wait_for(restore_params(flight.link, flight.profile, self.config_report, restored),
                                   PARAM_RESTORE_TIMEOUT_S)
        except (TimeoutError, OSError) as exc:
            flight.event("params", f"parameters not restored ({type(exc).__name__}): {names}", logging.ERROR)

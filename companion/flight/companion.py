"""The companion's flight: connect, stream, arm, Offboard, take off, track, hold, land, disarm.

``Companion`` wires the loop's parts together and owns the phase. One asyncio task owns the control tick; the
tick source gives the instants (lockstep: the autopilot's tick markers, each answered, always, with one
setpoint or a release, so the plant's clock never falls back to its wall-clock timeout; real time: the wall
clock at the controller's rate). Measurements reach the EKF as they arrive (link -> status, estimate); each
tick then decides by phase (pre-arm sequence, mission, fault supervisor, landing), solves, sends, logs.

Started while the vehicle is already armed and airborne (a companion restarted after the previous one died),
the companion does not arm or take off: it streams a safe hover, switches to Offboard and flies the mission
from where the vehicle is. It does not take over a landing (autopilot in Land) below
``status.LAND_TAKEOVER_MIN_ALT_M``. The autopilot restarted (``TIME_RESET``): everything it said before is
stale; the EKF is discarded, no setpoint goes out again and the companion ends (a rebooted autopilot is on the
ground, disarmed: flying again is the operator's decision).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.control.fallback import SafeHover
from companion.control.types import MpcConfig
from companion.flight.context import CompanionOptions
from companion.flight.estimate import StateEstimate
from companion.flight.faults import LINK_GIVE_UP_S, FaultSupervisor
from companion.flight.inputs import EkfInputModel
from companion.flight.intake import MeasurementIntake
from companion.flight.log import CompanionLog
from companion.flight.mission_clock import MissionClock
from companion.flight.outcome import FlightEnd, FlightOutcome, Phase
from companion.flight.prearm import Prearm
from companion.flight.selection import ControllerSelection
from companion.flight.setpoints import Setpoints
from companion.flight.setup import AutopilotSetup
from companion.flight.status import VehicleStatus
from companion.flight.ticks import LockstepTicks, TickSource, WallClockTicks
from companion.flight.track import Tracker
from companion.link.autopilot import CommandSpec
from companion.link.connection import LinkEvent, LinkEventKind, MavlinkLink
from companion.mission.reference import MissionReference
from companion.mission.schema import Mission
from companion.model.vehicle_model import VehicleModel, load_vehicle_model
from flightcore.heap import frozen_heap

__all__ = ["Companion", "CompanionOptions", "FlightEnd", "FlightOutcome", "Phase", "install_stop_handlers",
           "run_companion"]

log = logging.getLogger("companion")

LANDING_TIMEOUT_S = 60.0


class Companion:
    def __init__(self, mission: Mission, opts: CompanionOptions) -> None:
        self.mission = mission
        self.opts = opts
        self.model: VehicleModel = load_vehicle_model(mission.vehicle_model_path())
        self.selection = ControllerSelection(mission, self.model, opts.lockstep)
        self.estimate = StateEstimate(self)
        self.link = MavlinkLink(opts.url, opts.source_system, opts.source_component, signing_key=opts.signing_key)
        self.runlog: CompanionLog | None = None
        self.phase = Phase.CONNECT
        self.profile: Any = None
        self.reference: MissionReference | None = None
        self.t_fly0_s = 0.0
        self.clock = MissionClock()  # the identity until the flight is planned (setup.prepare_flight)
        self.t_land_s = 0.0
        self.stop_requested = False
        self.tick_count = 0
        self.flight_end = FlightEnd.ERROR
        self.end_reason = ""
        self._taken_over = False  # the autopilot left Offboard mid-mission (pilot or failsafe)
        self.safe = SafeHover(self.model, self.cfg.limits(self.model))
        # the parts, each given the ones below it (the flight itself: ``context.Flight``)
        self.status = VehicleStatus(self, self.estimate)
        self.ticks: TickSource = (LockstepTicks if opts.lockstep else WallClockTicks)(self, self.status)
        self.inputs = EkfInputModel(self, self.status, self.estimate, self.ticks)
        self.setpoints = Setpoints(self, self.status, self.estimate, self.ticks, self.inputs)
        self.faults = FaultSupervisor(self, self.status, self.estimate, self.setpoints, self.ticks)
        self.intake = MeasurementIntake(self, self.status, self.estimate, self.faults, self.ticks)
        self.tracker = Tracker(self, self.status, self.estimate, self.ticks, self.inputs, self.setpoints)
        self.prearm = Prearm(self, self.status, self.estimate, self.faults, self.setpoints, self.ticks, self.tracker)
        self.setup = AutopilotSetup(self, self.status, self.estimate, self.ticks, self.intake)

    @property
    def cfg(self) -> MpcConfig:
        return self.selection.cfg

    def event(self, kind: str, message: str, level: int = logging.INFO) -> None:
        log.log(level, "%s", message)
        if self.runlog is not None:
            self.runlog.event(self.ticks.now_s(), kind, message, level)

    def request_stop(self) -> None:
        """Ctrl-C / SIGTERM: finish in a safe hold and landing, never abandon the vehicle."""
        if not self.stop_requested:
            self.stop_requested = True
            self.event("stop", "stop requested: holding and landing")

    def end(self, end: FlightEnd, *details: object) -> None:
        if self.phase != Phase.DONE:
            self.flight_end, self.end_reason = end, end.text(*details)
            self.phase = Phase.DONE

    async def command(self, spec: CommandSpec) -> int:
        try:
            result = await self.link.command_long(spec.command, spec.params)
        except (TimeoutError, OSError) as exc:
            self.event("command", f"{spec.description}: no answer ({exc})", logging.ERROR)
            return mavlink.MAV_RESULT_FAILED
        self.event("command", f"{spec.description}: MAV_RESULT {result}")
        return result

    # ---- lifecycle ------------------------------------------------------------------------------------
    async def run(self) -> FlightOutcome:
        if self.opts.log_path is not None:
            self.runlog = CompanionLog(self.opts.log_path, {"run": {
                "mission": self.mission.name, "controller": self.mission.controller.type,
                "seed": str(self.mission.seed), "lockstep": str(self.opts.lockstep), "url": self.opts.url}})
            if self.mission.source_path is not None:
                self.runlog.attach("mission.yaml", Path(self.mission.source_path).read_bytes(), "application/yaml")
            configs = "\n".join(f"{k}: {cfg!r}" for k, cfg in self.selection.configs.items())
            self.runlog.attach("mpc_config.txt", configs.encode(), "text/plain")
        try:
            async with self.link:
                try:
                    return await self._fly()
                finally:
                    await self.setup.restore_params()
        finally:
            if self.tracker.progress is not None:
                self.tracker.progress.close()
            if self.runlog is not None:
                self.runlog.close()

    async def _fly(self) -> FlightOutcome:
        await self.setup.connect(self._on_message, self._on_link_event)
        await self.ticks.tell_period()
        self.phase = Phase.PREARM
        await self.prearm.wait_for_state(wall_timeout_s=self.opts.ready_timeout_s)
        await self.setup.prepare_flight()
        with frozen_heap():
            await self.ticks.run(self._tick, self.setpoints.send_default)
        self.faults.cancel_background()
        end = self.flight_end
        return FlightOutcome(end.ok, self.end_reason, self.tick_count, self.tracker.deadline_misses,
                             dict(self.tracker.fallbacks), self.faults.count, self.estimate.ekf_resets, end)

    # ---- the link -------------------------------------------------------------------------------------
    def _on_message(self, msg: Any) -> None:
        kind = msg.get_type()
        if msg.get_srcComponent() != getattr(self.link.autopilot, "component_id", 1):
            return
        self.status.on_stamp(kind, msg)
        if self.runlog is not None and kind != "BAD_DATA":
            self.runlog.mavlink(self.ticks.now_s(), msg)
        if not (self.status.on_message(kind, msg) or self.ticks.on_message(kind, msg)):
            self.intake.on_message(kind, msg)

    def _on_link_event(self, ev: LinkEvent) -> None:
        self.status.on_link_event(ev)
        if ev.kind != LinkEventKind.TIME_RESET:
            return
        self.event("link", f"autopilot restarted ({ev.detail}): state is stale", logging.ERROR)
        self.estimate.restart()
        self.intake.reset()
        self.status.reset_stamps()
        self.ticks.reset()
        if self.phase in (Phase.FLY, Phase.LAND):
            self.status.autopilot_restarted = True  # nothing goes out again: no setpoint may rest on old state
            self.end(FlightEnd.AUTOPILOT_RESTARTED)
            self.ticks.wake()  # a lockstep loop waits for a tick that will never come

    # ---- the tick -------------------------------------------------------------------------------------
    async def _tick(self, t_s: float, stamp_ms: int, late_s: float) -> None:
        """One control instant. In lockstep it always ends with one setpoint answering the tick marker."""
        self.tick_count += 1
        self.ticks.begin(t_s)
        try:
            await self._decide(t_s, stamp_ms, late_s)
        finally:
            if self.ticks.answers_every_tick and not self.ticks.answered:
                self.setpoints.send_default(stamp_ms)

    async def _decide(self, t_s: float, stamp_ms: int, late_s: float) -> None:
        if self.phase == Phase.FLY:
            await self._fly_step(t_s, stamp_ms, late_s)
            return
        if self.status.link_lost:
            # Nothing we send would arrive. Wait a while for the link to come back, but a stop request, or a
            # link gone for good, ends the companion (the autopilot's failsafe has the vehicle).
            if self.stop_requested or time.monotonic() - self.status.link_lost_mono > LINK_GIVE_UP_S:
                self.end(FlightEnd.LINK_LOST)
            return
        if self.phase == Phase.PREARM:
            await self.prearm.step(t_s, stamp_ms)
        elif self.phase == Phase.LAND:
            self._land_step(t_s, stamp_ms)

    async def _fly_step(self, t_s: float, stamp_ms: int, late_s: float) -> None:
        if self.faults.active:
            await self.faults.step(t_s, stamp_ms)
            return
        if self.stop_requested:
            await self.hold_and_land(t_s, "stop requested")
            return
        verdict = self.faults.state_verdict(t_s)
        if verdict.ok:
            verdict = self.tracker.controller_verdict(t_s)
        if not verdict.ok:
            self.faults.enter(t_s, verdict.reason)
            await self.faults.step(t_s, stamp_ms)
            return
        if not self.status.offboard or not self.status.armed:
            # A pilot or a failsafe has the vehicle: stop flying, but watch it down (and keep a lockstep clock
            # ticking) rather than leave while it is in the air; never take it back.
            self.event("mode", "the autopilot left Offboard: the companion stops flying", logging.WARNING)
            self._taken_over = True
            self.phase, self.t_land_s = Phase.LAND, t_s
            self.ticks.release(stamp_ms)
            return
        assert self.reference is not None
        if self.clock.at(t_s - self.t_fly0_s) > self.reference.duration_s:
            if self.mission.land:
                self.event("land", "mission complete: landing")
                await self.command(self.profile.land_command())
                self.phase = Phase.LAND
                self.t_land_s = t_s
            else:
                self.end(FlightEnd.MISSION_COMPLETE)
            self.setpoints.send_last(stamp_ms)
            return
        await self.tracker.step(t_s, stamp_ms, late_s)

    def _land_step(self, t_s: float, stamp_ms: int) -> None:
        """Watch the vehicle down: the landing we commanded, a fault's, or the autopilot's own."""
        if self._taken_over:
            # Not a setpoint: a stream would keep the autopilot's offboard signal alive and cancel the
            # failsafe's landing. In lockstep the tick is answered all the same (SYSTEM_TIME echo).
            self.ticks.release(stamp_ms)
        else:
            self.setpoints.send_default(stamp_ms)  # keeps a lockstep plant ticking; ignored outside Offboard
        if not self.status.armed:
            self.event("land", "landed and disarmed")
            if self.stop_requested:
                self.end(FlightEnd.STOPPED_LANDED)
            elif self.faults.landing:
                self.end(FlightEnd.FAULT_LANDED, self.faults.reason)
            elif self._taken_over:
                self.end(FlightEnd.TAKEN_OVER_LANDED)
            else:
                self.end(FlightEnd.LANDED)
        elif t_s - self.t_land_s > LANDING_TIMEOUT_S:
            self.end(FlightEnd.TAKEN_OVER if self._taken_over else FlightEnd.LANDING_TIMEOUT)

    async def hold_and_land(self, t_s: float, why: str) -> None:
        """Hold, then Land (commands first, so in lockstep they act at this instant); the LAND phase follows."""
        await self.command(self.profile.hold_mode_command())
        result = await self.command(self.profile.land_command())
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self.status.offboard = False
        self.event("land", f"{why}: landing")
        self.phase = Phase.LAND
        self.t_land_s = t_s


def install_stop_handlers(companion: Companion) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, companion.request_stop)


async def run_companion(mission: Mission, opts: CompanionOptions) -> FlightOutcome:
    companion = Companion(mission, opts)
    install_stop_handlers(companion)
    try:
        return await companion.run()
    except TimeoutError as exc:
        print(f"companion: {exc}", file=sys.stderr)
        return FlightOutcome(False, str(exc))

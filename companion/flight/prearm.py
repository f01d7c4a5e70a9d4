"""Before the mission: wait until the autopilot is ready, then the profile's sequence, arming, the offboard
mode, the motors' start, or an airborne takeover without arming.

Readiness (docs/architecture.md, "Autopilot profiles"): ArduCopter sends no position until its EKF origin is
set (~42 s after the first connection) and refuses to arm for ~25 s after boot, so the wait is long and says
what it waits for (READY_TIMEOUT_S, ``run --ready-timeout``); arming refused while the pre-arm checks settle is
asked again until the same deadline.
"""

from __future__ import annotations

import asyncio
import logging
import math
import sys
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.flight.context import Flight
from companion.flight.estimate import StateEstimate
from companion.flight.faults import FaultSupervisor
from companion.flight.outcome import FlightEnd
from companion.flight.setpoints import Setpoints
from companion.flight.status import VehicleStatus, takeover_refusal
from companion.flight.ticks import TickSource
from companion.flight.track import Tracker

STREAM_BEFORE_OFFBOARD_S = 1.0  # PX4 wants the setpoint stream running before the switch
PREARM_STATE_WAIT_S = 10.0  # a state that does not become fresh by then ends the companion before take-off
READY_PROGRESS_S = 5.0  # a progress line (and an event when what is missing changes) this often while waiting
ARM_RETRY_S = 1.0


class Prearm:
    def __init__(self, flight: Flight, status: VehicleStatus, estimate: StateEstimate, faults: FaultSupervisor,
                 setpoints: Setpoints, ticks: TickSource, tracker: Tracker) -> None:
        self.flight = flight
        self.status = status
        self.estimate = estimate
        self.faults = faults
        self.setpoints = setpoints
        self.ticks = ticks
        self.tracker = tracker
        self._ready_deadline_mono = math.inf
        self._t_stream_start_s: float | None = None
        self._t_next_arm_s = -math.inf
        self._wait_logged = False
        self._bit_logged = False

    def not_ready(self) -> list[str]:
        """What the autopilot still lacks before the companion may arm (an armed vehicle: only a state)."""
        est = self.estimate
        have_pos = est.ekf.initialized or est.latest_pos is not None
        have_att = est.ekf.initialized or est.latest_att is not None
        readiness = self.status.readiness
        if self.status.armed:
            return readiness.missing(have_pos, have_att)[: int(not have_pos) + int(not have_att)]
        missing = readiness.missing(have_pos, have_att, prearm=not self.flight.profile.mode_before_arming)
        if have_pos and have_att and not est.ekf.initialized:
            missing.append("EKF not initialised")
        return missing

    async def wait_for_state(self, wall_timeout_s: float) -> None:
        """Wait (wall clock, ``--ready-timeout``) until the EKF runs and the autopilot reports itself ready:
        position and attitude, its EKF's flags (ArduPilot), SYS_STATUS's pre-arm bit. A progress line every
        READY_PROGRESS_S says what is missing; each change of it, and the autopilot's STATUSTEXT, is an event.
        The same deadline bounds the arming retries (``_commands``)."""
        flight = self.flight
        t0 = time.monotonic()
        self._ready_deadline_mono = t0 + wall_timeout_s
        last: list[str] | None = None
        next_line = t0 + READY_PROGRESS_S
        while True:
            self.status.note_ground()
            missing = self.not_ready()
            if not missing:
                break
            now = time.monotonic()
            if now > self._ready_deadline_mono:
                why = "; ".join(missing)
                what = ": cannot initialise the EKF" if not self.estimate.ekf.initialized else ""
                raise TimeoutError(f"the autopilot was not ready within {wall_timeout_s:g} s ({why}){what}")
            if missing != last:
                last = missing
                flight.event("ready", f"waiting for the autopilot: {'; '.join(missing)}")
            if now >= next_line:
                next_line += READY_PROGRESS_S
                if flight.opts.progress:
                    print(f"companion: waiting for {flight.profile.name} ({now - t0:3.0f} s of {wall_timeout_s:g} "
                          f"s): {'; '.join(missing)}", file=sys.stderr, flush=True)
            await asyncio.sleep(0.05)
        if last is not None:
            flight.event("ready", f"{flight.profile.name} ready after {time.monotonic() - t0:.1f} s")

    async def step(self, t_s: float, stamp_ms: int) -> None:
        """Commands go out before this tick's setpoint, so in lockstep they act at this very instant."""
        try:
            await self._commands(t_s, stamp_ms)
        finally:
            if not self.ticks.answered:  # an airborne takeover flew this tick already
                self.setpoints.send_default(stamp_ms)

    async def _commands(self, t_s: float, stamp_ms: int) -> None:
        """The profile's sequence: PX4 streams, arms, switches to OFFBOARD; ArduCopter switches to GUIDED, then
        arms (asked again while its pre-arm checks settle, until the readiness deadline). The take-off starts
        once the motors give thrust (the profile's arming delay + spool-up), so its reference is not run
        away from a vehicle still sitting on the ground."""
        flight, status, profile = self.flight, self.status, self.flight.profile
        if self._t_stream_start_s is None:
            self._t_stream_start_s = t_s
        if flight.stop_requested:
            if status.t_armed_s is not None and not status.airborne:
                await flight.command(profile.arm_command(False))  # we armed it, it never left the ground
            flight.end(FlightEnd.STOPPED_BEFORE_TAKEOFF)
            return
        if profile.stream_before_control and t_s - self._t_stream_start_s < STREAM_BEFORE_OFFBOARD_S:
            return
        if status.t_armed_s is not None and status.offboard:  # armed by us: waiting for the motors
            if t_s >= status.t_motors_ready_s:
                await self.tracker.begin(t_s, stamp_ms)
            return
        verdict = self.faults.state_verdict(t_s)
        if not verdict.ok:  # never arm, take off or take over on a state that is not fresh
            if not self._wait_logged:
                self._wait_logged = True
                flight.event("prearm", f"waiting for a fresh state before arming or taking over: {verdict.reason}",
                             logging.WARNING)
            if t_s - self._t_stream_start_s > STREAM_BEFORE_OFFBOARD_S + PREARM_STATE_WAIT_S:
                flight.end(FlightEnd.NO_FRESH_STATE, verdict.reason)
            return
        ekf = self.estimate.ekf
        alt_m = float(ekf.pos_enu_m[2]) if ekf.initialized else 0.0
        refusal = takeover_refusal(status.armed, alt_m, status.landing)
        if refusal:
            flight.event("takeover", refusal, logging.WARNING)
            flight.end(FlightEnd.NOT_TAKING_OVER)
            return
        if status.armed and status.airborne and status.t_armed_s is None:
            where = np.round(ekf.pos_enu_m, 2).tolist()
            flight.event("takeover", f"the vehicle is armed and airborne at {where} m "
                                     f"({profile.mode_name(flight.link.autopilot)}): taking over without arming or "
                                     "taking off, the mission starts from here")
        if not status.armed:
            status.note_ground()
            if profile.mode_before_arming and not status.offboard:
                spec = profile.offboard_mode_command()
                result = await flight.command(spec)
                if result != mavlink.MAV_RESULT_ACCEPTED:
                    flight.end(FlightEnd.OFFBOARD_REFUSED_BEFORE_ARMING, result, spec.description)
                    return
                status.offboard = True
            readiness = status.readiness
            if not readiness.prearm_ok and time.monotonic() < self._ready_deadline_mono:
                if not self._bit_logged:  # in the mode it arms in, its pre-arm checks are what is left
                    self._bit_logged = True
                    why = f": {readiness.last_prearm_text}" if readiness.last_prearm_text else ""
                    flight.event("prearm", f"waiting for the autopilot's pre-arm checks{why}", logging.WARNING)
                return
            if t_s < self._t_next_arm_s:
                return
            result = await flight.command(profile.arm_command(True))
            if result != mavlink.MAV_RESULT_ACCEPTED:
                why = f": {readiness.last_prearm_text}" if readiness.last_prearm_text else ""
                settling = result in (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_DENIED,
                                      mavlink.MAV_RESULT_FAILED)
                if settling and time.monotonic() < self._ready_deadline_mono:
                    self._t_next_arm_s = t_s + ARM_RETRY_S
                    flight.event("prearm", f"arming refused (MAV_RESULT {result}{why}): asking again in "
                                           f"{ARM_RETRY_S:g} s", logging.WARNING)
                    return
                flight.end(FlightEnd.ARMING_REFUSED, result, why)
                return
            status.armed = True
            status.t_armed_s = t_s
            status.t_motors_ready_s = t_s + profile.motor_start_delay_s
            if profile.motor_start_delay_s > 0.0:
                flight.event("arm", f"armed: the motors give thrust in {profile.motor_start_delay_s:.1f} s "
                                    "(arming delay + spool-up); the take-off starts then")
        if not status.offboard:
            result = await flight.command(profile.offboard_mode_command())
            if result != mavlink.MAV_RESULT_ACCEPTED:
                flight.end(FlightEnd.OFFBOARD_REFUSED, result)
                return
            status.offboard = True
        self.setpoints.in_control = True
        if t_s < status.t_motors_ready_s:
            return  # idle (level, no thrust) until the motors run: what the vehicle on the ground is doing
        await self.tracker.begin(t_s, stamp_ms)

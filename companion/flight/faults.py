"""The fault supervisor: it owns the fault state and every transition of it, all timed on the autopilot's clock
(docs/missions.md, ``faults``).

* Stale state (no position or attitude for ``stale_after_s``) or a lost link: the EKF is no longer trusted
  and no MPC setpoint goes out. For ``hold_s`` the companion holds the safe setpoint (level, held yaw, the
  thrust that hovered: ``control.fallback.SafeHover``), then commands the autopilot's Hold and stops flying
  the mission; if that command cannot get through the companion stops streaming (real time) and PX4's
  offboard-loss failsafe (COM_OF_LOSS_T) holds. The mission clock stops at the fault.
* EKF divergence (innovation tests, ``estimation.health.InnovationMonitor``): the EKF restarts at the
  latest measurements with the last sane disturbance estimate; counted and logged, the flight goes on.
* The fault clears (fresh measurements, link up, EKF restarted on them and healthy for
  ``RECOVER_CONFIRM_S``): with ``faults.resume`` the companion streams setpoints again, asks for Offboard and
  continues the mission from where its clock stopped. Without it the vehicle stays the autopilot's: Hold for
  ``HOLD_BEFORE_LAND_S`` (PX4's COM_FAIL_ACT_T default, what its own offboard-loss failsafe does), then Land
  (or, with ``land: false``, the companion ends and leaves it in Hold).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from enum import StrEnum

from pymavlink.dialects.v20 import common as mavlink

from companion.estimation.health import HealthVerdict, RecentEvents
from companion.flight.context import Flight
from companion.flight.estimate import StateEstimate
from companion.flight.outcome import FlightEnd, Phase
from companion.flight.setpoints import Setpoints
from companion.flight.status import VehicleStatus, takeover_refusal
from companion.flight.ticks import TickSource
from companion.link.autopilot import CommandSpec

LINK_GIVE_UP_S = 30.0  # a lost link that has not come back by then ends the companion (the vehicle is the
# autopilot's: its failsafe holds and lands it)
RECOVER_CONFIRM_S = 0.5  # a cleared fault must stay cleared this long before the companion re-engages
RESUME_STREAM_S = 0.5  # setpoints streamed before asking for Offboard again (PX4 wants > 2 Hz for 1 s... of
# which the stream kept up during the fault already counts)
# A fault that keeps coming back (a failing sensor, a starved CPU) is not flown through again and again: after
# this many resumes within the window the vehicle stays the autopilot's (Hold, then Land, as without `resume`).
MAX_DIVERGENCES_PER_WINDOW = 3  # EKF divergence resets this often: the state is not trusted (a fault)
DIVERGENCE_WINDOW_S = 10.0
MAX_RESUMES_PER_WINDOW = 3
RESUME_WINDOW_S = 60.0
HOLD_BEFORE_LAND_S = 5.0  # without `resume`: Hold this long, then Land (PX4's COM_FAIL_ACT_T default)
COMMAND_RETRY_S = 1.0  # a Hold that did not take is asked again this often


class FaultState(StrEnum):
    NONE = "none"
    SAFE_HOLD = "safe_hold"  # level, hover thrust, for hold_s: the EKF is not trusted
    HANDED_OVER = "handed_over"  # the autopilot flies (Hold commanded, or its failsafe)
    REENGAGE = "reengage"  # cleared and `resume`: streaming before asking for Offboard again


class FaultSupervisor:
    def __init__(self, flight: Flight, status: VehicleStatus, estimate: StateEstimate, setpoints: Setpoints,
                 ticks: TickSource) -> None:
        self.flight = flight
        self.status = status
        self.estimate = estimate
        self.setpoints = setpoints
        self.ticks = ticks
        self.state = FaultState.NONE
        self.reason = ""
        self.count = 0  # stale-state / link faults in flight
        self.ekf_trusted = True
        self.landing = False  # the vehicle is landing because of a fault (Land after Hold, or the autopilot's)
        self._t0_s = 0.0
        self._tau_paused_s = 0.0
        self._t_handover_s = 0.0
        self._t_last_hold_cmd_s = -math.inf
        self._t_healthy_since_s: float | None = None
        self._t_reengage_s = 0.0
        self._hold_taken = False  # the autopilot acknowledged our Hold (or is seen out of Offboard)
        self._offboard_task: asyncio.Task[int] | None = None
        self._hold_task: asyncio.Task[int] | None = None
        self._bg_tasks: set[asyncio.Task[int]] = set()
        self.resumes = RecentEvents(RESUME_WINDOW_S)
        self.divergences = RecentEvents(DIVERGENCE_WINDOW_S)
        self._resume_budget_logged = False

    @property
    def active(self) -> bool:
        return self.state is not FaultState.NONE

    def state_verdict(self, t_s: float) -> HealthVerdict:
        """Can a setpoint be based on the estimate now? (link, measurement age, EKF running)"""
        if self.status.link_lost:
            return HealthVerdict(False, "link lost")
        if not self.estimate.ekf.initialized:
            return HealthVerdict(False, "EKF not running")
        divergences = self.divergences.count(t_s)
        if divergences >= MAX_DIVERGENCES_PER_WINDOW:
            # Resets that do not hold: a measurement the filter keeps trusting is wrong (a stuck sensor), and
            # every restart inherits it. Not a state to fly a mission on.
            return HealthVerdict(False, f"EKF diverged {divergences} times within "
                                        f"{DIVERGENCE_WINDOW_S:g} s")
        return self.estimate.freshness.verdict(t_s)

    def note_divergence(self, t_s: float, reason: str) -> None:
        """The innovation tests failed: restart the EKF (if it is trusted at all) and count it."""
        if self.ekf_trusted and self.estimate.reset(f"EKF diverged ({reason})"):
            self.divergences.note(t_s)

    def enter(self, t_s: float, reason: str) -> None:
        flight = self.flight
        self.count += 1
        self.reason = reason
        self._t0_s = t_s
        self._tau_paused_s = t_s - flight.t_fly0_s
        self.ekf_trusted = False
        self._t_healthy_since_s = None
        self._hold_taken = False
        if self.status.link_lost and self.ticks.lost_link_is_silent:
            # Nothing we send arrives: the autopilot's offboard-loss failsafe is already flying it.
            self.state = FaultState.HANDED_OVER
            self._t_handover_s = t_s
            flight.event("fault", f"fault: {reason}: the autopilot's failsafe has the vehicle; mission paused at "
                                  f"{self._tau_paused_s:.2f} s", logging.ERROR)
            return
        self.state = FaultState.SAFE_HOLD
        yaw, thrust_n, _ = flight.safe.command()
        flight.event("fault", f"fault: {reason}: EKF not trusted; safe hover (level, yaw {yaw[2]:.2f} rad, "
                              f"{thrust_n:.2f} N) for {flight.mission.faults.hold_s:g} s; mission paused at "
                              f"{self._tau_paused_s:.2f} s", logging.ERROR)

    def command_in_background(self, spec: CommandSpec) -> asyncio.Task[int]:
        """A command whose answer must not hold up the ticks (in lockstep, the plant waits on our setpoint)."""
        task = asyncio.create_task(self.flight.command(spec))
        self._bg_tasks.add(task)
        task.add_done_callback(self._bg_tasks.discard)
        return task

    def cancel_background(self) -> None:
        for task in list(self._bg_tasks):
            task.cancel()

    async def step(self, t_s: float, stamp_ms: int) -> None:
        """One tick in a fault: safe hold, then handed over, then (with ``resume``) re-engaging."""
        flight, status = self.flight, self.status
        if flight.stop_requested:
            await flight.hold_and_land(t_s, f"stop requested during a fault ({self.reason})")
            return
        if status.link_lost and self.ticks.lost_link_is_silent:
            if time.monotonic() - status.link_lost_mono > LINK_GIVE_UP_S:
                flight.end(FlightEnd.LINK_LOST)
            return  # nothing arrives; sending on would only keep a half-broken link's offboard alive
        if not status.armed:
            flight.end(FlightEnd.FAULT_AUTOPILOT_LANDED, self.reason)
            return
        if self.state is FaultState.SAFE_HOLD:
            self.setpoints.send_safe(stamp_ms)
            if t_s - self._t0_s >= flight.mission.faults.hold_s:
                self.state = FaultState.HANDED_OVER
                self._t_handover_s = t_s
                flight.event("fault", f"handing over to the autopilot: Hold ({self.reason})", logging.ERROR)
                await self._ask_hold(t_s)
            return
        healthy = self._recovery_check(t_s)
        if self.state is FaultState.HANDED_OVER:
            await self._handed_over_step(t_s, stamp_ms, healthy)
            return
        # REENGAGE: the stream runs; then Offboard; when it is granted the mission goes on
        self.setpoints.send_safe(stamp_ms)
        if not healthy.ok:
            self.state, self._offboard_task = FaultState.HANDED_OVER, None
            flight.event("fault", f"re-engagement abandoned: {healthy.reason}", logging.WARNING)
            return
        if self._offboard_task is None and t_s - self._t_reengage_s >= RESUME_STREAM_S:
            self._offboard_task = self.command_in_background(flight.profile.offboard_mode_command())
            await asyncio.sleep(0)  # the command leaves before this tick's setpoint
        elif self._offboard_task is not None and self._offboard_task.done():
            result = self._offboard_task.result()
            self._offboard_task = None
            if result == mavlink.MAV_RESULT_ACCEPTED:
                self._resume(t_s)
            else:
                self._t_reengage_s = t_s  # stream on and ask again

    async def _ask_hold(self, t_s: float) -> None:
        self._t_last_hold_cmd_s = t_s
        if self._hold_task is not None and not self._hold_task.done():
            return  # still retrying the last one
        task = self._hold_task = self.command_in_background(self.flight.profile.hold_mode_command())

        def taken(done: asyncio.Task[int]) -> None:
            if not done.cancelled() and done.result() == mavlink.MAV_RESULT_ACCEPTED:
                self._hold_taken = True
                self.status.offboard = False

        task.add_done_callback(taken)
        await asyncio.sleep(0)  # the command leaves before this tick's setpoint

    async def _handed_over_step(self, t_s: float, stamp_ms: int, healthy: HealthVerdict) -> None:
        flight, status = self.flight, self.status
        faults = flight.mission.faults
        if status.offboard and not self._hold_taken:
            # Hold did not take (yet). Real time: stop streaming, PX4's offboard-loss failsafe holds within
            # COM_OF_LOSS_T. Lockstep: every tick must be answered; answer with the safe hover and ask again.
            if self.ticks.answers_every_tick:
                self.setpoints.send_safe(stamp_ms)
            if t_s - self._t_last_hold_cmd_s >= COMMAND_RETRY_S:
                await self._ask_hold(t_s)
            return
        self.setpoints.send_safe(stamp_ms)  # ignored in Hold; keeps the stream alive for a re-engagement
        if status.landing:
            pos = self.estimate.latest_pos
            alt = float(pos.pos_enu_m[2]) if pos is not None else 0.0
            if not faults.resume or takeover_refusal(True, alt, True):
                flight.event("fault", "the autopilot is landing: the companion follows the landing")
                self.landing = True
                flight.phase, flight.t_land_s = Phase.LAND, t_s
                return
        if faults.resume and self.resumes.count(t_s) >= MAX_RESUMES_PER_WINDOW:
            if not self._resume_budget_logged:
                self._resume_budget_logged = True
                flight.event("fault", f"{MAX_RESUMES_PER_WINDOW} resumes within {RESUME_WINDOW_S:g} s: the faults "
                                      "keep coming back, no more resumes", logging.ERROR)
        elif faults.resume:
            since = self._t_healthy_since_s
            if healthy.ok and since is not None and t_s - since >= RECOVER_CONFIRM_S:
                self.state = FaultState.REENGAGE
                self._t_reengage_s = t_s
                flight.event("fault", f"fault cleared for {RECOVER_CONFIRM_S:g} s: re-engaging Offboard")
            return
        if t_s - self._t_handover_s >= HOLD_BEFORE_LAND_S:
            if not flight.mission.land:
                flight.end(FlightEnd.FAULT_LEFT_IN_HOLD, self.reason)
                return
            flight.event("fault", f"no resume: landing after {HOLD_BEFORE_LAND_S:g} s of Hold")
            self.command_in_background(flight.profile.land_command())
            await asyncio.sleep(0)
            self.landing = True
            flight.phase, flight.t_land_s = Phase.LAND, t_s

    def _recovery_check(self, t_s: float) -> HealthVerdict:
        """Fresh measurements and a link: restart the EKF on them once, then it must stay healthy."""
        verdict = self.state_verdict(t_s) if not self.status.link_lost else HealthVerdict(False, "link lost")
        if verdict.ok and not self.ekf_trusted and self.estimate.reset(f"fault cleared ({self.reason})"):
            self.ekf_trusted = True
            self._t_healthy_since_s = t_s
        if verdict.ok and self.ekf_trusted:
            verdict = self.estimate.innovations.verdict()
        if not verdict.ok:
            self._t_healthy_since_s = None
            self.ekf_trusted = False
        elif self._t_healthy_since_s is None:
            self._t_healthy_since_s = t_s
        return verdict

    def _resume(self, t_s: float) -> None:
        flight = self.flight
        self.resumes.note(t_s)
        self.status.offboard = True
        self.state = FaultState.NONE
        flight.t_fly0_s = t_s - self._tau_paused_s  # the mission clock continues from the fault
        flight.selection.chain.reset()  # no plan from before the fault is replayed
        flight.event("fault", f"Offboard again: mission resumed at {self._tau_paused_s:.2f} s after "
                              f"{t_s - self._t0_s:.2f} s ({self.reason})", logging.WARNING)

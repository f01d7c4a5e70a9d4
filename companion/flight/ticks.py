"""Where the control instants come from: the autopilot's lockstep tick markers, or the wall clock.

One object per mode, so that the loop asks it instead of testing ``lockstep`` wherever the two differ: the
autopilot's clock, when a setpoint reaches the vehicle, whether every tick must be answered (lockstep: the
plant's clock waits on our setpoint), what a lost link means, and the loop of ticks itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import statistics
import time
from abc import ABC, abstractmethod
from collections.abc import Awaitable, Callable, Collection
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.estimation.clock import SYNC_PERIOD_S
from companion.flight.context import Flight
from companion.flight.outcome import FlightEnd, Phase
from companion.flight.status import VehicleStatus

LOCKSTEP_TICK_TIMEOUT_S = 10.0
LOCKSTEP_TICK_POLL_S = 0.25
LOCKSTEP_DEAD_AFTER_S = 2.0
CLOCK_LOG_PERIOD_S = 1.0  # /companion/clock this often (companion's clock) in real time

Tick = Callable[[float, int, float], Awaitable[None]]  # (t_s, stamp_ms, late_s)


class TickSource(ABC):
    """What both modes share: whether this tick has been answered yet (a setpoint, or a lockstep release)."""

    answers_every_tick = False  # every tick must be answered (lockstep: the plant waits on our setpoint)
    lost_link_is_silent = True  # a lost link carries nothing we send (real time; in lockstep the plant's does)

    def __init__(self, flight: Flight, status: VehicleStatus) -> None:
        self.flight = flight
        self.status = status
        self.answered = False

    def begin(self, t_s: float) -> None:
        self.answered = False

    @abstractmethod
    def now_s(self) -> float:
        """The autopilot's clock."""

    @abstractmethod
    def arrival_time_s(self, t_s: float) -> float:
        """When a setpoint sent now for instant ``t_s`` reaches the vehicle (before the autopilot's dead time)."""

    @abstractmethod
    def planning_delay_s(self, solve_times_s: Collection[float]) -> float:
        """How far past the tick's instant the setpoint will leave (the solve), to plan for."""

    @abstractmethod
    def release(self, stamp_ms: int) -> None:
        """Answer the tick without a setpoint."""

    @abstractmethod
    async def tell_period(self) -> None:
        """Tell the autopilot the controller's period (its tick period in lockstep)."""

    @abstractmethod
    def on_message(self, kind: str, msg: Any) -> bool:
        """A tick marker (lockstep); True if ``msg`` was one."""

    @abstractmethod
    def wake(self) -> None:
        """Wake a loop waiting for a tick that will never come (the autopilot restarted)."""

    @abstractmethod
    def reset(self) -> None:
        """The autopilot restarted: its clock starts again."""

    @abstractmethod
    async def run(self, tick: Tick, opening: Callable[[int], None]) -> None:
        """Call ``tick`` at every control instant until the flight is done (``opening``: a setpoint before the
        first, for a clock that starts on one)."""


class LockstepTicks(TickSource):
    """The autopilot's clock is sim time: it ticks on SYSTEM_TIME markers stamped with the control instant and
    waits for each to be answered, with the setpoint stamped with it (docs/architecture.md, "Lockstep")."""

    answers_every_tick = True
    lost_link_is_silent = False

    def __init__(self, flight: Flight, status: VehicleStatus) -> None:
        super().__init__(flight, status)
        self._queue: asyncio.Queue[int] = asyncio.Queue()
        self._last_tick_ms = -1

    def begin(self, t_s: float) -> None:
        """The heartbeat goes out on sim time, inside the tick: a seeded link fault drops the same datagrams on
        any machine."""
        self.answered = False
        self.flight.link.beat_at(t_s)

    def now_s(self) -> float:
        return self.status.latest_stamp_ms * 1e-3

    def arrival_time_s(self, t_s: float) -> float:
        return t_s  # the plant applies it at the tick

    def planning_delay_s(self, solve_times_s: Collection[float]) -> float:
        return 0.0  # the plant waits for the solve

    def release(self, stamp_ms: int) -> None:
        """Release a lockstep instant without a setpoint: the tick's SYSTEM_TIME echoed."""
        link = self.flight.link
        link.send_message(link.mav.system_time_encode(int(time.time() * 1e6), int(stamp_ms)))
        self.answered = True

    async def tell_period(self) -> None:
        await self.flight.link.param_set("SIM_LKS_PER_US", round(1e6 / self.flight.cfg.rate_hz),
                                         mavlink.MAV_PARAM_TYPE_INT32)

    def on_message(self, kind: str, msg: Any) -> bool:
        if kind != "SYSTEM_TIME":
            return False
        self._queue.put_nowait(int(msg.time_boot_ms))
        return True

    def wake(self) -> None:
        self._queue.put_nowait(-1)

    def reset(self) -> None:
        self._last_tick_ms = -1

    async def run(self, tick: Tick, opening: Callable[[int], None]) -> None:
        flight = self.flight
        opening(0)  # the first setpoint starts the plant's clock (a safe hover if airborne)
        while flight.phase != Phase.DONE:
            try:
                stamp_ms = await self._next_marker()
                if flight.phase == Phase.DONE:
                    return
            except TimeoutError:
                flight.event("link", "no lockstep tick from the autopilot", logging.ERROR)
                flight.end(FlightEnd.AUTOPILOT_STOPPED_TICKING)
                return
            while not self._queue.empty():  # markers that queued up meanwhile: only the newest is waited on
                stamp_ms = max(stamp_ms, self._queue.get_nowait())
            if stamp_ms <= self._last_tick_ms:
                continue
            self._last_tick_ms = stamp_ms
            self.status.latest_stamp_ms = max(self.status.latest_stamp_ms, stamp_ms)
            await tick(stamp_ms * 1e-3, stamp_ms, 0.0)

    async def _next_marker(self) -> int:
        """The next lockstep marker; TimeoutError after LOCKSTEP_TICK_TIMEOUT_S of wall time, or sooner
        (LOCKSTEP_DEAD_AFTER_S) when the link is lost too: no heartbeat either, the plant and its clock are gone.
        (A link fault drops heartbeats but not markers: those keep coming.)"""
        waited_s = 0.0
        queue = self._queue
        while True:
            try:
                # a timeout scope, not wait_for: no task wrapped around the get, once per tick
                async with asyncio.timeout(LOCKSTEP_TICK_POLL_S):
                    return await queue.get()
            except TimeoutError:
                waited_s += LOCKSTEP_TICK_POLL_S
                if waited_s >= LOCKSTEP_TICK_TIMEOUT_S or (self.status.link_lost
                                                           and waited_s >= LOCKSTEP_DEAD_AFTER_S):
                    raise


class WallClockTicks(TickSource):
    """Real time: ticks at the controller's rate on the companion's clock; the autopilot's clock is
    ``PlantClock``'s model of it, kept up by a TIMESYNC request every SYNC_PERIOD_S."""

    def __init__(self, flight: Flight, status: VehicleStatus) -> None:
        super().__init__(flight, status)
        self._t_sync_mono = -math.inf
        self._t_clock_log_mono = -math.inf
        self._clock_rate_logged = False
        self._clock_reanchors_logged = 0

    def now_s(self) -> float:
        """``PlantClock``'s estimate (TIMESYNC round trips, never behind the newest stamp plus the wall since: a
        delayed link does not delay the clock); the newest stamp before there is one."""
        status = self.status
        if status.latest_stamp_mono == 0.0:
            return status.latest_stamp_ms * 1e-3
        return status.clock.now_s(time.monotonic())

    def arrival_time_s(self, t_s: float) -> float:
        """After the uplink's delay (and the computation since ``t_s``)."""
        if self.status.latest_stamp_mono == 0.0:
            return t_s
        return max(t_s, self.now_s()) + self.status.clock.uplink_delay_s()

    def planning_delay_s(self, solve_times_s: Collection[float]) -> float:
        return statistics.median(solve_times_s) if solve_times_s else 0.0

    def release(self, stamp_ms: int) -> None:
        pass  # the wall clock waits for no one

    async def tell_period(self) -> None:
        pass  # the autopilot runs on its own clock

    def on_message(self, kind: str, msg: Any) -> bool:
        return False  # no markers: SYSTEM_TIME is only a stamp

    def wake(self) -> None:
        pass  # the loop sleeps on the wall clock, it wakes by itself

    def reset(self) -> None:
        pass  # the clock model is the status's (reset there)

    async def run(self, tick: Tick, opening: Callable[[int], None]) -> None:
        flight = self.flight
        period = 1.0 / flight.cfg.rate_hz
        next_tick = time.monotonic()
        while flight.phase != Phase.DONE:
            now = time.monotonic()
            if now < next_tick:
                await asyncio.sleep(next_tick - now)
            else:  # behind schedule: still let the reader drain what arrived, or late ticks starve the EKF
                await asyncio.sleep(0)
            late = time.monotonic() - next_tick
            next_tick += period
            if late > period:  # a whole period lost: count it, then catch up without bursting
                next_tick = time.monotonic() + period
            self._sync_clock()
            t_s = self.now_s()
            await tick(t_s, int(t_s * 1e3), late)

    def _sync_clock(self) -> None:
        """A TIMESYNC request every SYNC_PERIOD_S (the answers feed the status's clock)."""
        mono = time.monotonic()
        link = self.flight.link
        if mono - self._t_sync_mono < SYNC_PERIOD_S or link.autopilot is None:
            return
        self._t_sync_mono = mono
        with contextlib.suppress(OSError):
            link.send_message(link.mav.timesync_encode(0, self.status.clock.request(mono)))
        self._log_clock(mono)

    def _log_clock(self, mono: float) -> None:
        """The clock model in the log: an event when the rate is first measured and at each restart of its
        window, ``/companion/clock`` once a second."""
        clock, flight = self.status.clock, self.flight
        if clock.rate_measured and not self._clock_rate_logged:
            self._clock_rate_logged = True
            st = clock.status(mono)
            flight.event("clock", f"autopilot clock synced: rate {st.rate:.4f} of the companion's, offset "
                                  f"{st.offset_s:.3f} s, shortest round trip {1e3 * st.rtt_min_s:.1f} ms, uplink "
                                  f"{1e3 * st.uplink_delay_s:.1f} ms")
        if clock.reanchors > self._clock_reanchors_logged:
            self._clock_reanchors_logged = clock.reanchors
            flight.event("clock", f"autopilot clock jumped or left the sane rate band: its model restarts "
                                  f"(#{clock.reanchors}, rate kept {clock.rate:.4f})", logging.WARNING)
        if flight.runlog is not None and mono - self._t_clock_log_mono >= CLOCK_LOG_PERIOD_S and clock.synced:
            self._t_clock_log_mono = mono
            flight.runlog.clock(self.now_s(), clock.status(mono))

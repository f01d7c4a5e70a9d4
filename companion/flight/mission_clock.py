"""The mission clock: the flight's time (tau, s since the mission started) -> the reference's time.

A time-based controller flies the reference at the flight's own time: the map is the identity. A contouring
controller (MPCC) flies the track's path at its own pace, and its track ends when it says so
(``ContouringState.done``), earlier or later than the trajectory's own duration. So while it flies, the
reference's time does not pass the track's end: it is held just inside it, where the reference is still in the
track phase and the selection still wants the contouring kind. Once the MPCC is done (or, if it never is, once
tau passes ``track_start + time_limit_factor x the track's duration``) the reference's time jumps to the track's
end and runs on from there, so the end hold and the landing follow as for any mission.

Everything that reads mission time for the reference (the mission's end, the reference window, its log, the
controller selection) goes through ``at`` / ``times``; for a mission without contouring they return their
argument itself, so nothing changes there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrackEnd:
    """How and when a contouring track ended: ``reason`` "done" (the MPCC reached the path's end and slowed
    down) or "time limit"; ``tau_s`` the flight time then, ``flown_s`` the time since the track started."""

    reason: str
    tau_s: float
    flown_s: float


class MissionClock:
    """tau -> reference time: the identity (``MissionClock()``), or a contouring track's clock (``contouring``)."""

    def __init__(self) -> None:
        self.track_start_s = math.inf
        self.track_end_s = math.inf
        self.time_limit_s = math.inf  # flight time at which an unfinished contouring track is ended
        self.ended: TrackEnd | None = None
        self._hold_s: float | None = None  # None: the identity
        self._offset_s = 0.0  # after the end: reference time = tau - offset

    @classmethod
    def contouring(cls, track_start_s: float, track_end_s: float, time_limit_factor: float) -> MissionClock:
        """The clock of a mission whose track (``[track_start_s, track_end_s)`` of the reference) a contouring
        controller flies, ended after ``time_limit_factor`` times the track's duration at the latest."""
        if not (math.isfinite(track_start_s) and math.isfinite(track_end_s) and track_end_s > track_start_s):
            raise ValueError(f"track span must be finite and non-empty, got [{track_start_s}, {track_end_s}]")
        if not (math.isfinite(time_limit_factor) and time_limit_factor >= 1.0):
            raise ValueError(f"time_limit_factor must be >= 1, got {time_limit_factor}")
        clock = cls()
        clock.track_start_s, clock.track_end_s = float(track_start_s), float(track_end_s)
        clock.time_limit_s = track_start_s + time_limit_factor * (track_end_s - track_start_s)
        clock._hold_s = math.nextafter(clock.track_end_s, -math.inf)  # still the track: its last instant
        return clock

    @property
    def holds(self) -> bool:
        """True while the reference's time may be held at the track's end (contouring, not ended yet)."""
        return self._hold_s is not None and self.ended is None

    def at(self, tau_s: float) -> float:
        """The reference's time at flight time ``tau_s``."""
        if self._hold_s is None:
            return tau_s
        if self.ended is not None:
            return tau_s - self._offset_s
        return min(tau_s, self._hold_s)

    def times(self, tau_s: np.ndarray) -> np.ndarray:
        """``at`` for each of ``tau_s`` (a horizon's instants; ascending in, ascending or equal out)."""
        if self._hold_s is None:
            return tau_s
        if self.ended is not None:
            return tau_s - self._offset_s
        return np.minimum(tau_s, self._hold_s)

    def note(self, tau_s: float, done: bool) -> TrackEnd | None:
        """After a contouring tick at flight time ``tau_s``: end the track if the controller is ``done`` or the
        time limit is past (from the next instant on the reference runs from the track's end). Returns the end
        when this tick ended it, else None."""
        if not self.holds:
            return None
        if not done and tau_s <= self.time_limit_s:
            return None
        self.ended = TrackEnd("done" if done else "time limit", float(tau_s), float(tau_s - self.track_start_s))
        self._offset_s = tau_s - self.track_end_s
        return self.ended

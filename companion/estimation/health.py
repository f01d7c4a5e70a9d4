"""Is the companion's state fit to fly on? Staleness of the measurements and EKF divergence by innovation tests.

Two independent checks, both on the autopilot's clock (message stamps), never on the companion's wall clock,
so lockstep and real time behave the same:

* **Stale state**: no position (or attitude) measurement for longer than ``stale_after_s``. Dead reckoning on
  eq. 1 drifts quadratically with the disturbance error, so past a fraction of a second the estimate is a
  guess and no setpoint may be based on it.
* **Divergence**: the filter disagrees with its sensors for a sustained time, tested on the position
  innovations (the sensor that pins the state down): the mean normalised innovation squared (NIS) of the
  accepted updates over a sliding window above ``mean_nis_bound`` (for a consistent filter the NIS of a
  3-vector is chi-square with 3 dof, mean 3; the mean of 20 samples exceeds 6.0 with p < 1e-5), or
  ``max_gated`` position measurements in a row refused by the EKF's gate. Either means the state (not one
  outlier) is wrong: the app resets the EKF. Measured in lockstep flights against the plant, airborne, the
  largest window mean was 2.0 (hover), 2.4 (Lissajous (2) in 1.2 m/s wind), 2.5 (Lissajous (4)); on the
  ground, touch-down and lift-off push it far higher (the ground's reaction is not in eq. 1), so the app
  tests only in the air.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

STALE_AFTER_S = 0.5  # default bound on measurement age (mission `faults.stale_after_s` overrides)
NIS_WINDOW = 20  # position updates in the divergence window (0.4 s at the plant's 50 Hz mocap)
MEAN_NIS_BOUND = 6.0  # mean NIS (3 dof) over the window that means divergence, not noise
MAX_GATED = 10  # consecutive gated-out positions that mean divergence (the EKF's own block re-init is at 25)


@dataclass(frozen=True)
class HealthVerdict:
    """``ok`` or the first reason it is not, for the event log."""

    ok: bool
    reason: str = ""


class InnovationMonitor:
    """Divergence test on the position innovations the EKF reports (``UpdateResult.nis``, ``reason``)."""

    def __init__(self, window: int = NIS_WINDOW, mean_nis_bound: float = MEAN_NIS_BOUND,
                 max_gated: int = MAX_GATED) -> None:  # fmt: skip
        if window < 1 or max_gated < 1:
            raise ValueError("window and max_gated must be >= 1")
        if not (math.isfinite(mean_nis_bound) and mean_nis_bound > 0.0):
            raise ValueError(f"mean_nis_bound must be > 0, got {mean_nis_bound!r}")
        self.mean_nis_bound = float(mean_nis_bound)
        self.max_gated = int(max_gated)
        self._nis: deque[float] = deque(maxlen=int(window))
        self._gated_in_row = 0

    def clear(self) -> None:
        """After a reset: the new filter starts with a clean record."""
        self._nis.clear()
        self._gated_in_row = 0

    def note(self, nis: float, reason: str) -> None:
        """One position update's outcome. Results without a NIS (late-dropped, initialised) do not count."""
        if reason == "reset":  # the EKF re-initialised its position block itself: its record restarts
            self.clear()
            return
        if not (math.isfinite(nis) and nis >= 0.0):
            return
        if reason == "gated":  # a refused outlier: it counts towards the streak, not the mean (one is no proof)
            self._gated_in_row += 1
            return
        self._nis.append(float(nis))
        self._gated_in_row = 0

    @property
    def mean_nis(self) -> float:
        return float(np.mean(self._nis)) if self._nis else 0.0

    def verdict(self) -> HealthVerdict:
        if self._gated_in_row >= self.max_gated:
            return HealthVerdict(False, f"{self._gated_in_row} position measurements in a row outside the gate")
        if len(self._nis) == self._nis.maxlen and self.mean_nis > self.mean_nis_bound:
            return HealthVerdict(False, f"mean position NIS {self.mean_nis:.1f} over the last {len(self._nis)} "
                                        f"updates (bound {self.mean_nis_bound:g})")  # fmt: skip
        return HealthVerdict(True)


class Freshness:
    """Age of the newest position and attitude measurement on the autopilot's clock."""

    def __init__(self, stale_after_s: float = STALE_AFTER_S) -> None:
        if not (math.isfinite(stale_after_s) and stale_after_s > 0.0):
            raise ValueError(f"stale_after_s must be > 0, got {stale_after_s!r}")
        self.stale_after_s = float(stale_after_s)
        self.t_pos_s: float | None = None
        self.t_att_s: float | None = None

    def reset(self) -> None:
        """The autopilot restarted: nothing heard so far counts."""
        self.t_pos_s = self.t_att_s = None

    def note_position(self, t_s: float) -> None:
        if math.isfinite(t_s):
            self.t_pos_s = t_s if self.t_pos_s is None else max(self.t_pos_s, t_s)

    def note_attitude(self, t_s: float) -> None:
        if math.isfinite(t_s):
            self.t_att_s = t_s if self.t_att_s is None else max(self.t_att_s, t_s)

    def verdict(self, now_s: float) -> HealthVerdict:
        for name, t in (("position", self.t_pos_s), ("attitude", self.t_att_s)):
            if t is None:
                return HealthVerdict(False, f"no {name} measurement yet")
            age = now_s - t
            if age > self.stale_after_s:
                return HealthVerdict(False, f"no {name} measurement for {age:.2f} s (bound {self.stale_after_s:g} s)")
        return HealthVerdict(True)


class RecentEvents:
    """How often something happened within the last ``window_s`` (s, on the caller's clock): a budget of
    resumes, of divergence resets."""

    def __init__(self, window_s: float) -> None:
        self.window_s = float(window_s)
        self._times: deque[float] = deque()

    def note(self, t_s: float) -> None:
        self._times.append(t_s)

    def count(self, t_s: float) -> int:
        while self._times and t_s - self._times[0] > self.window_s:
            self._times.popleft()
        return len(self._times)

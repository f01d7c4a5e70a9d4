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
* **Frozen sensor**: ``max_frozen`` position measurements in a row with the very same value. No real sensor
  or estimator repeats a float 3-vector exactly while flying, and in a hover a stuck position gives no
  innovation at all, so the NIS tests alone would never see it.
* **Velocity against position** (the autopilot-estimate source, ``sources.py``): over the last
  ``consistency_window_s`` the measured position's displacement less the measured velocity's integral, as a
  rate, above ``max_departure_mps`` on an axis. Model-free: with the loose noise that source needs, a biased
  velocity, a position drifting away from its velocity or stuck while the velocity says it moves is absorbed by
  the filter without one NIS standing out, but the measurements' own departure does not average out (a healthy
  PX4 estimate departs by 5-14 cm/s rms sample to sample, a few cm/s over seconds). Off by default (mocap).

Every bound is a parameter: each position/velocity source has its own (``sources.MeasurementModel``).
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
MAX_FROZEN = 25  # identical positions in a row that mean a stuck sensor (0.5 s at 50 Hz)


@dataclass(frozen=True)
class HealthVerdict:
    """``ok`` or the first reason it is not, for the event log."""

    ok: bool
    reason: str = ""


class InnovationMonitor:
    """Divergence tests on the innovations the EKF reports (``UpdateResult.nis``, ``reason``, ``innovation``)."""

    def __init__(self, window: int = NIS_WINDOW, mean_nis_bound: float = MEAN_NIS_BOUND,
                 max_gated: int = MAX_GATED, max_frozen: int = MAX_FROZEN, consistency_window_s: float = 0.0,
                 max_departure_mps: float = math.inf) -> None:
        if window < 1 or max_gated < 1 or max_frozen < 0 or not consistency_window_s >= 0.0:
            raise ValueError("window and max_gated must be >= 1, max_frozen and consistency_window_s >= 0")
        if not (math.isfinite(mean_nis_bound) and mean_nis_bound > 0.0):
            raise ValueError(f"mean_nis_bound must be > 0, got {mean_nis_bound!r}")
        if not max_departure_mps > 0.0:
            raise ValueError(f"max_departure_mps must be > 0, got {max_departure_mps!r}")
        self.mean_nis_bound = float(mean_nis_bound)
        self.max_gated = int(max_gated)
        self.max_frozen = int(max_frozen)
        self.consistency_window_s = float(consistency_window_s)
        self.max_departure_mps = float(max_departure_mps)
        self._nis: deque[float] = deque(maxlen=int(window))
        self._pv: deque[tuple[float, np.ndarray, np.ndarray]] = deque()  # (t_s, pos_m, vel_mps) measured
        self._consistency_test = consistency_window_s > 0.0 and math.isfinite(max_departure_mps)
        self._gated_in_row = 0
        self._last_pos: tuple[float, ...] | None = None
        self._frozen_in_row = 0

    def clear(self) -> None:
        """After a reset: the new filter starts with a clean record."""
        self._nis.clear()
        self._pv.clear()
        self._gated_in_row = 0
        self._last_pos = None
        self._frozen_in_row = 0

    def note(self, nis: float, reason: str, pos: np.ndarray | None = None) -> None:
        """One position update's outcome (and the measured position, for the frozen test). Results without a NIS
        (late-dropped, initialised) do not count."""
        if reason == "reset":  # the EKF re-initialised its position block itself: its record restarts
            self.clear()
            return
        if pos is not None and self.max_frozen:
            key = tuple(float(v) for v in pos)
            self._frozen_in_row = self._frozen_in_row + 1 if key == self._last_pos else 0
            self._last_pos = key
        if not (math.isfinite(nis) and nis >= 0.0):
            return
        if reason == "gated":  # a refused outlier: it counts towards the streak, not the mean (one is no proof)
            self._gated_in_row += 1
            return
        self._nis.append(float(nis))
        self._gated_in_row = 0

    def note_pair(self, t_s: float, pos_m: np.ndarray, vel_mps: np.ndarray) -> None:
        """A position and a velocity measured together (LOCAL_POSITION_NED), for the consistency test. A
        velocity that is unknown (not finite) or a stamp that goes back restarts the window."""
        if not self._consistency_test:
            return
        pos, vel = np.asarray(pos_m, dtype=float), np.asarray(vel_mps, dtype=float)
        if not (math.isfinite(t_s) and np.isfinite(pos).all() and np.isfinite(vel).all()):
            self._pv.clear()
            return
        if self._pv and t_s <= self._pv[-1][0]:
            if t_s < self._pv[-1][0]:
                self._pv.clear()
            else:
                return
        self._pv.append((float(t_s), pos, vel))
        while len(self._pv) > 2 and t_s - self._pv[1][0] >= self.consistency_window_s:
            self._pv.popleft()

    @property
    def departure_mps(self) -> np.ndarray:
        """Over the window: (position displacement - integral of velocity) / its length, per axis (zeros before)."""
        if len(self._pv) < 2:
            return np.zeros(3)
        t = np.array([e[0] for e in self._pv])
        pos = np.array([e[1] for e in self._pv])
        vel = np.array([e[2] for e in self._pv])
        span = t[-1] - t[0]
        integral = np.sum(0.5 * (vel[1:] + vel[:-1]) * np.diff(t)[:, None], axis=0)
        return (pos[-1] - pos[0] - integral) / span

    @property
    def mean_nis(self) -> float:
        return float(np.mean(self._nis)) if self._nis else 0.0

    def verdict(self) -> HealthVerdict:
        if self._gated_in_row >= self.max_gated:
            return HealthVerdict(False, f"{self._gated_in_row} position measurements in a row outside the gate")
        if len(self._nis) == self._nis.maxlen and self.mean_nis > self.mean_nis_bound:
            return HealthVerdict(False, f"mean position NIS {self.mean_nis:.1f} over the last {len(self._nis)} "
                                        f"updates (bound {self.mean_nis_bound:g})")
        if self.max_frozen and self._frozen_in_row >= self.max_frozen:
            return HealthVerdict(False, f"position frozen: {self._frozen_in_row + 1} identical measurements in a row")
        if self._consistency_test and len(self._pv) > 2 and \
                self._pv[-1][0] - self._pv[0][0] >= self.consistency_window_s:
            departure = self.departure_mps
            if float(np.max(np.abs(departure))) > self.max_departure_mps:
                return HealthVerdict(False, f"position departs from the integral of velocity by "
                                            f"{np.round(departure, 2).tolist()} m/s over {self.consistency_window_s:g}"
                                            f" s (bound {self.max_departure_mps:g} m/s)")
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

"""The autopilot's clock as seen from the companion in real time: TIMESYNC round trips plus message stamps.

Every measurement is stamped on the autopilot's boot clock, and every setpoint acts on the vehicle when it
arrives there, so the companion needs "what time is it on the autopilot, now" and "when will a setpoint I
send now arrive". Neither is the newest stamp received: a message stamped ``t`` arrives ``t + age + link
delay``, and with a delayed link (radio, a loaded network, the plant's ``latency`` fault) that offset is tens
of milliseconds, invisible from the stamps alone. Flying a moving reference on a clock that lags by the
downlink delay, and assuming a setpoint acts when it is computed while it acts an uplink delay later,
doubles the loop delay the MPC and the EKF do not know about (27 ms + jitter each way was enough to make the
vertical loop oscillate and the EKF diverge in real time).

The two clocks need not run at the same rate either: PX4's lockstep SITL runs at 0.85-0.993 of wall time
(its simulator sets the pace), a simulation may run faster, a crystal drifts by parts per million. A clock
model that assumes rate 1 runs ahead of a slow autopilot without bound (3.7 s after 24 s on PX4 SITL: the
stale-state check tripped and every command entered the EKF late). So the model is
``autopilot = offset + rate * companion``, both fitted, as NTP, PTP and PX4's timesync do:

* The companion sends ``TIMESYNC(tc1=0, ts1=its clock)``, the autopilot answers ``tc1 = its clock`` echoing
  ``ts1``. The answer was made between sending and receiving, so it is a sample of the autopilot's clock at
  the round trip's midpoint within ``+- rtt / 2`` (exact on a symmetric link).
* Over a sliding window (5 s) the line through these samples is a weighted least-squares fit, each sample
  weighted by how little its round trip exceeds the window's shortest (queuing and jitter only add delay, so
  short round trips are the good samples). The rate is measured once the samples span ``MIN_RATE_SPAN_S``;
  until then the last measured rate (1 at first) is assumed. The window lets a drifting rate be followed.
* A rate outside ``RATE_BAND`` (0.2-5) is no clock, and an answer that the fit says cannot have been made
  during its round trip means the autopilot's clock was re-anchored (jumped): either restarts the window at
  the newest answer, keeping the last sane rate, and is counted (``reanchors``).
* Causal bounds keep a wrong fit (asymmetric link, a rate still being learnt) from being worse than the
  facts, now rate-aware: the autopilot's clock is at least a recent stamp plus ``rate x`` the time since it
  arrived, and between the newest answer's ``tc1`` plus ``rate x`` the time since it arrived and since its
  request left. With rate 1 assumed, the first bound alone ran ahead of a slow clock: it is what made the
  estimate lead PX4 SITL by seconds.

The uplink delay (a setpoint's travel time) is then measured by every answer: ``tc1`` less the request's send
time on the autopilot's clock; its median over the last few answers follows a link that slows down or
recovers within a second, while the clock model stays put. How a round trip splits between the two
directions cannot be known without a shared clock: the fit assumes a symmetric link at its best samples, as
PX4's timesync does.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

SYNC_PERIOD_S = 0.1  # TIMESYNC requests this often (PX4 answers within its MAVLink loop)
SYNC_WINDOW_S = 5.0  # samples in the fit: follows a drifting rate, and a re-anchored clock at once
MAX_RTT_S = 1.0  # answers slower than this say nothing useful (and may be stale echoes)
MAX_OUTSTANDING = 64  # requests remembered for matching answers
UPLINK_SAMPLES = 8  # answers in the uplink delay's median (0.8 s at SYNC_PERIOD_S)
MIN_RATE_SPAN_S = 1.0  # samples spanning this long measure the rate (10 answers at SYNC_PERIOD_S)
MIN_RATE_SAMPLES = 5
RATE_BAND = (0.2, 5.0)  # autopilot seconds per companion second that are a clock, not a fault
WEIGHT_FLOOR_S = 0.001  # round trips within this of the window's shortest weigh the same (loopback jitter)
REANCHOR_TOLERANCE_S = 0.05  # an answer this far outside its round trip (on the fit) is a clock that jumped
STAMP_BOUND_MAX_AGE_S = 0.5  # a stamp bound is extrapolated at most this long (a rate error grows with it)
STAMP_BOUND_PRIOR_AGE_S = 0.1  # ... and this long while the rate is only assumed (1 before it is measured)
RATE_TOLERANCE = 0.01  # a measured rate's error allowed for when telling a jump from the model's drift


@dataclass(frozen=True, slots=True)
class SyncSample:
    """One round trip on the companion's clock (s): sent, received, and the autopilot's answer (its clock, s)."""

    t_send_s: float
    t_recv_s: float
    plant_s: float

    @property
    def rtt_s(self) -> float:
        return self.t_recv_s - self.t_send_s

    @property
    def t_mid_s(self) -> float:
        return 0.5 * (self.t_send_s + self.t_recv_s)

    @property
    def offset_s(self) -> float:
        """Autopilot clock - companion clock, if the round trip was symmetric (within +- rtt / 2)."""
        return self.plant_s - self.t_mid_s


@dataclass(frozen=True, slots=True)
class ClockFit:
    """``autopilot_s = plant_ref_s + rate * (companion_s - t_ref_s)``; ``rate_measured`` once the window spans
    ``MIN_RATE_SPAN_S`` (else ``rate`` is the last measured one, or 1)."""

    t_ref_s: float
    plant_ref_s: float
    rate: float
    rate_measured: bool
    rtt_min_s: float
    samples: int

    def at(self, t_s: float) -> float:
        return self.plant_ref_s + self.rate * (t_s - self.t_ref_s)

    def inverse(self, plant_s: float) -> float:
        """The companion time at which the autopilot's clock reads ``plant_s``."""
        return self.t_ref_s + (plant_s - self.plant_ref_s) / self.rate


def fit_clock(samples: list[SyncSample], prior_rate: float = 1.0) -> ClockFit:
    """Weighted least-squares line of the answers against their round trips' midpoints.

    A sample's error is at most half its round trip, and the part of a round trip above the shortest one is
    queuing on one side: weights ``1 / (floor^2 + ((rtt - rtt_min) / 2)^2)``. With too short a span the
    slope is not measured and ``prior_rate`` is used, the offset still fitted.
    """
    t_mid = np.array([s.t_mid_s for s in samples])
    plant = np.array([s.plant_s for s in samples])
    rtt = np.array([s.rtt_s for s in samples])
    rtt_min = float(rtt.min())
    w = 1.0 / (WEIGHT_FLOOR_S**2 + np.square(0.5 * (rtt - rtt_min)))
    w /= w.sum()
    t_ref = float(w @ t_mid)
    plant_ref = float(w @ plant)
    dt = t_mid - t_ref
    span = float(t_mid.max() - t_mid.min())
    sxx = float(w @ np.square(dt))
    if len(samples) >= MIN_RATE_SAMPLES and span >= MIN_RATE_SPAN_S and sxx > 0.0:
        rate = float(w @ (dt * (plant - plant_ref))) / sxx
        return ClockFit(t_ref, plant_ref, rate, True, rtt_min, len(samples))
    return ClockFit(t_ref, plant_ref, prior_rate, False, rtt_min, len(samples))


@dataclass(frozen=True, slots=True)
class ClockStatus:
    """What the log says about the clock (``/companion/clock``): the model and how it was measured."""

    synced: bool
    rate: float  # autopilot seconds per companion second (1.0 until measured)
    rate_measured: bool
    offset_s: float  # autopilot clock - companion clock at the time asked (s): grows as (rate - 1) x time
    rtt_min_s: float
    uplink_delay_s: float
    samples: int
    answers: int
    rejected: int
    reanchors: int


class PlantClock:
    """Estimate of the autopilot's boot clock (s) on the companion's monotonic clock (s): offset and rate.

    ``on_stamp`` with every stamped message, ``request`` / ``on_answer`` for TIMESYNC, ``now_s`` to read.
    All times are passed in (no clock is read here), so the estimate is testable with exact delays.
    """

    def __init__(self, window_s: float = SYNC_WINDOW_S, max_rtt_s: float = MAX_RTT_S) -> None:
        if not (math.isfinite(window_s) and window_s > 0.0 and math.isfinite(max_rtt_s) and max_rtt_s > 0.0):
            raise ValueError(f"window_s and max_rtt_s must be finite and > 0, got {window_s!r}, {max_rtt_s!r}")
        self.window_s = float(window_s)
        self.max_rtt_s = float(max_rtt_s)
        self._samples: deque[SyncSample] = deque()
        self._fit: ClockFit | None = None
        self._outstanding: dict[int, float] = {}  # ts1 (ns) -> companion send time (s)
        self._stamp_bound: tuple[float, float] | None = None  # (plant stamp s, companion time received s)
        self._sane_rate = 1.0  # the last rate measured inside RATE_BAND (the prior for a fresh window)
        self.answers = 0
        self.rejected = 0  # unmatched, too slow or acausal answers
        self.reanchors = 0  # windows restarted: a clock that jumped, or a rate outside RATE_BAND

    def reset(self) -> None:
        """The autopilot restarted: its clock starts again, nothing learnt about it holds (its rate may)."""
        self._samples.clear()
        self._fit = None
        self._outstanding.clear()
        self._stamp_bound = None

    # ---- inputs -------------------------------------------------------------------------------------------
    def on_stamp(self, stamp_s: float, t_recv_s: float) -> None:
        """A message stamped ``stamp_s`` (autopilot clock) arrived at ``t_recv_s``: plant now >= stamp + rate x since.

        The tightest recent bound is kept; one older than ``STAMP_BOUND_MAX_AGE_S`` gives way to the newest
        stamp, so an error in the rate is never extrapolated far."""
        if not (math.isfinite(stamp_s) and math.isfinite(t_recv_s)):
            return
        bound, rate = self._stamp_bound, self.rate
        max_age_s = STAMP_BOUND_MAX_AGE_S if self.rate_measured else STAMP_BOUND_PRIOR_AGE_S
        if (bound is None or t_recv_s - bound[1] > max_age_s
                or stamp_s - rate * t_recv_s > bound[0] - rate * bound[1]):
            self._stamp_bound = (stamp_s, t_recv_s)

    def request(self, t_send_s: float) -> int:
        """The ``ts1`` (ns) of a TIMESYNC request sent at ``t_send_s``; remembered to match its answer."""
        ts1_ns = round(t_send_s * 1e9)
        self._outstanding[ts1_ns] = t_send_s
        while len(self._outstanding) > MAX_OUTSTANDING:
            del self._outstanding[next(iter(self._outstanding))]
        return ts1_ns

    def on_answer(self, tc1_ns: int, ts1_ns: int, t_recv_s: float) -> bool:
        """A TIMESYNC answer (``tc1`` = autopilot clock ns, ``ts1`` echoed). False if not ours or useless."""
        t_send_s = self._outstanding.pop(int(ts1_ns), None)
        if t_send_s is None:
            return False  # someone else's exchange, a duplicate, or one we forgot
        rtt_s = t_recv_s - t_send_s
        if not (0.0 <= rtt_s <= self.max_rtt_s) or tc1_ns <= 0:
            self.rejected += 1
            return False
        sample = SyncSample(t_send_s, t_recv_s, tc1_ns * 1e-9)
        fit = self._fit
        if fit is not None and fit.rate_measured:
            # made during its round trip, on the model; the tolerance grows with the extrapolation
            tolerance_s = REANCHOR_TOLERANCE_S + RATE_TOLERANCE * abs(t_recv_s - fit.t_ref_s)
            if not fit.at(t_send_s) - tolerance_s <= sample.plant_s <= fit.at(t_recv_s) + tolerance_s:
                self._reanchor()  # the autopilot's clock jumped: what came before describes another clock
        self._samples.append(sample)
        self.answers += 1
        self._expire(t_recv_s)
        self._refit()
        return True

    # ---- the model ----------------------------------------------------------------------------------------
    def _reanchor(self) -> None:
        self._samples.clear()
        self._fit = None
        self._stamp_bound = None
        self.reanchors += 1

    def _refit(self) -> None:
        fit = fit_clock(list(self._samples), self._sane_rate)
        lo, hi = RATE_BAND
        if fit.rate_measured and not lo <= fit.rate <= hi:
            newest = self._samples[-1]  # not a clock: start again from the newest answer, at the last sane rate
            self._reanchor()
            self._samples.append(newest)
            fit = fit_clock([newest], self._sane_rate)
        elif fit.rate_measured:
            self._sane_rate = fit.rate
        self._fit = fit

    def _expire(self, t_s: float) -> None:
        expired = False
        while len(self._samples) > 1 and t_s - self._samples[0].t_recv_s > self.window_s:
            self._samples.popleft()
            expired = True
        if expired:
            self._refit()

    def best(self) -> SyncSample | None:
        """The shortest round trip in the window (None before the first answer)."""
        return min(self._samples, key=lambda s: s.rtt_s) if self._samples else None

    def fit(self) -> ClockFit | None:
        """The current clock model (None before the first answer)."""
        return self._fit

    @property
    def synced(self) -> bool:
        return bool(self._samples)

    @property
    def rate(self) -> float:
        """Autopilot seconds per companion second: measured, else the last measured, else 1."""
        return self._fit.rate if self._fit is not None else self._sane_rate

    @property
    def rate_measured(self) -> bool:
        return self._fit is not None and self._fit.rate_measured

    def now_s(self, t_s: float) -> float:
        """The autopilot's clock at companion time ``t_s`` (0.0 before anything was heard)."""
        self._expire(t_s)
        rate, fit, bound = self.rate, self._fit, self._stamp_bound
        lower = -math.inf
        if bound is not None:
            lower = bound[0] + rate * (t_s - bound[1])
        if fit is None or not self._samples:
            return lower if math.isfinite(lower) else 0.0
        max_age_s = STAMP_BOUND_MAX_AGE_S if fit.rate_measured else STAMP_BOUND_PRIOR_AGE_S
        if bound is not None and t_s - bound[1] > max_age_s:
            lower = -math.inf  # no stamp for a while: the answers know better than an old stamp extrapolated
        newest = self._samples[-1]
        # The newest answer was made while its request was on the way: a clock that jumped is caught at once,
        # and a fit still learning its rate cannot wander further than that round trip.
        earliest = newest.plant_s + rate * (t_s - newest.t_recv_s)
        latest = newest.plant_s + rate * (t_s - newest.t_send_s)
        return max(min(max(fit.at(t_s), earliest), latest), lower)

    def uplink_delay_s(self) -> float:
        """Expected travel time of a message to the autopilot now, on the autopilot's clock: the median of the
        last answers' (0 unsynced)."""
        fit = self._fit
        if fit is None or not self._samples:
            return 0.0
        recent = list(self._samples)[-UPLINK_SAMPLES:]
        # each request's travel: answered at plant_s, i.e. at fit.inverse(plant_s) on the companion's clock
        trips = sorted(min(max(fit.inverse(s.plant_s) - s.t_send_s, 0.0), s.rtt_s) for s in recent)
        n = len(trips)
        median = trips[n // 2] if n % 2 else 0.5 * (trips[n // 2 - 1] + trips[n // 2])
        return fit.rate * median

    def status(self, t_s: float) -> ClockStatus:
        """The model at companion time ``t_s``, for the log."""
        fit = self._fit
        return ClockStatus(
            synced=self.synced, rate=self.rate, rate_measured=self.rate_measured,
            offset_s=self.now_s(t_s) - t_s if (fit is not None or self._stamp_bound is not None) else 0.0,
            rtt_min_s=fit.rtt_min_s if fit is not None else math.nan, uplink_delay_s=self.uplink_delay_s(),
            samples=len(self._samples), answers=self.answers, rejected=self.rejected, reanchors=self.reanchors,
        )

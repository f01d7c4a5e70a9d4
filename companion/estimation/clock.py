"""The autopilot's clock as seen from the companion in real time: TIMESYNC round trips plus message stamps.

Every measurement is stamped on the autopilot's boot clock, and every setpoint acts on the vehicle when it
arrives there, so the companion needs "what time is it on the autopilot, now" and "when will a setpoint I
send now arrive". Neither is the newest stamp received: a message stamped ``t`` arrives ``t + age + link
delay``, and with a delayed link (radio, a loaded network, the plant's ``latency`` fault) that offset is tens
of milliseconds, invisible from the stamps alone. Flying a moving reference on a clock that lags by the
downlink delay, and assuming a setpoint acts when it is computed while it acts an uplink delay later,
doubles the loop delay the MPC and the EKF do not know about (27 ms + jitter each way was enough to make the
vertical loop oscillate and the EKF diverge in real time).

The estimate is NTP's / PX4's timesync: the companion sends ``TIMESYNC(tc1=0, ts1=its clock)``, the autopilot
answers ``tc1 = its clock`` echoing ``ts1``. The answer was made between sending and receiving, so
``offset = tc1 - (ts1 + t_recv) / 2`` within ``+- rtt / 2`` (exact when the link is symmetric). The clocks'
offset does not depend on the link delay, so the sample with the shortest round trip within a sliding
window is the best one (queuing and jitter only add delay); the window lets a re-anchored or drifting clock
be followed. Two hard bounds from causality keep a wrong estimate (asymmetric link, no TIMESYNC answers at
all) from being worse than the stamps: the autopilot's clock is at least the newest stamp plus the time
since it arrived, and at least ``tc1`` plus the time since that answer arrived.

The uplink delay (a setpoint's travel time) is then measured by every answer: ``tc1`` less the request's send
time on the autopilot's clock; its median over the last few answers follows a link that slows down or
recovers within a second, while the offset stays put. How a round trip splits between the two directions
cannot be known without a shared clock: the offset assumes a symmetric link at its best sample, as PX4's
timesync does.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

SYNC_PERIOD_S = 0.1  # TIMESYNC requests this often (PX4 answers within its MAVLink loop)
SYNC_WINDOW_S = 5.0  # best round trip over this long: follows a re-anchored clock within seconds
MAX_RTT_S = 1.0  # answers slower than this say nothing useful (and may be stale echoes)
MAX_OUTSTANDING = 64  # requests remembered for matching answers
UPLINK_SAMPLES = 8  # answers in the uplink delay's median (0.8 s at SYNC_PERIOD_S)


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
    def offset_s(self) -> float:
        """Autopilot clock - companion clock, if the round trip was symmetric (within +- rtt / 2)."""
        return self.plant_s - 0.5 * (self.t_send_s + self.t_recv_s)


class PlantClock:
    """Estimate of the autopilot's boot clock (s) on the companion's monotonic clock (s).

    ``on_stamp`` with every stamped message, ``request`` / ``on_answer`` for TIMESYNC, ``now_s`` to read.
    All times are passed in (no clock is read here), so the estimate is testable with exact delays.
    """

    def __init__(self, window_s: float = SYNC_WINDOW_S, max_rtt_s: float = MAX_RTT_S) -> None:
        if not (math.isfinite(window_s) and window_s > 0.0 and math.isfinite(max_rtt_s) and max_rtt_s > 0.0):
            raise ValueError(f"window_s and max_rtt_s must be finite and > 0, got {window_s!r}, {max_rtt_s!r}")
        self.window_s = float(window_s)
        self.max_rtt_s = float(max_rtt_s)
        self._samples: deque[SyncSample] = deque()
        self._best: SyncSample | None = None  # min rtt of _samples, kept as they change (read every message)
        self._outstanding: dict[int, float] = {}  # ts1 (ns) -> companion send time (s)
        self._stamp_bound: tuple[float, float] | None = None  # (plant stamp s, companion time received s)
        self.answers = 0
        self.rejected = 0  # unmatched, too slow or acausal answers

    def reset(self) -> None:
        """The autopilot restarted: its clock starts again, nothing learnt about it holds."""
        self._samples.clear()
        self._best = None
        self._outstanding.clear()
        self._stamp_bound = None

    # ---- inputs -------------------------------------------------------------------------------------------
    def on_stamp(self, stamp_s: float, t_recv_s: float) -> None:
        """A message stamped ``stamp_s`` (autopilot clock) arrived at ``t_recv_s``: plant now >= stamp + since."""
        if not (math.isfinite(stamp_s) and math.isfinite(t_recv_s)):
            return
        bound = self._stamp_bound
        if bound is None or stamp_s - t_recv_s > bound[0] - bound[1]:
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
        self._samples.append(sample)
        if self._best is None or sample.rtt_s < self._best.rtt_s:
            self._best = sample
        self.answers += 1
        self._expire(t_recv_s)
        return True

    # ---- the estimate -------------------------------------------------------------------------------------
    def _expire(self, t_s: float) -> None:
        while len(self._samples) > 1 and t_s - self._samples[0].t_recv_s > self.window_s:
            if self._samples.popleft() is self._best:
                self._best = min(self._samples, key=lambda s: s.rtt_s)

    def best(self) -> SyncSample | None:
        """The shortest round trip in the window (None before the first answer)."""
        return self._best

    @property
    def synced(self) -> bool:
        return bool(self._samples)

    def now_s(self, t_s: float) -> float:
        """The autopilot's clock at companion time ``t_s`` (0.0 before anything was heard)."""
        self._expire(t_s)
        lower = -math.inf
        if self._stamp_bound is not None:
            lower = self._stamp_bound[0] + (t_s - self._stamp_bound[1])
        best = self.best()
        if best is None:
            return lower if math.isfinite(lower) else 0.0
        newest = self._samples[-1]
        # The newest answer's tc1 was made before it arrived: a clock that jumped ahead is caught at once.
        lower = max(lower, newest.offset_s - 0.5 * newest.rtt_s + t_s)
        return max(best.offset_s + t_s, lower)

    def uplink_delay_s(self) -> float:
        """Expected travel time of a message to the autopilot now: the median of the last answers' (0 unsynced)."""
        best = self.best()
        if best is None:
            return 0.0
        recent = list(self._samples)[-UPLINK_SAMPLES:]
        # each request's travel: answered at plant_s, sent at t_send_s (+ offset on the autopilot's clock)
        trips = sorted(min(max(s.plant_s - (s.t_send_s + best.offset_s), 0.0), s.rtt_s) for s in recent)
        n = len(trips)
        return trips[n // 2] if n % 2 else 0.5 * (trips[n // 2 - 1] + trips[n // 2])

"""The companion's clock model against an autopilot clock that runs at another rate than the companion's.

PX4's lockstep SITL runs at 0.85-0.993 of wall time; the old model (offset only, "at least the newest stamp
plus the time since") ran ahead of such a clock without bound (3.7 s after 24 s on PX4 SITL). Simulated pairs
of clocks with exact link delays: autopilot = OFFSET + rate x companion, so every figure is checked against
the truth. No wall clock is read.
"""

from __future__ import annotations

import random

import pytest

from companion.estimation.clock import RATE_BAND, SYNC_PERIOD_S, PlantClock

OFFSET_S = 3458.0  # PX4's boot clock after an hour up


class Autopilot:
    """An autopilot clock at ``rate`` of the companion's, with a link of given delays each way."""

    def __init__(self, rate: float, offset_s: float = OFFSET_S) -> None:
        self.rate, self.offset_s = rate, offset_s

    def at(self, t_s: float) -> float:
        return self.offset_s + self.rate * t_s

    def exchange(self, clock: PlantClock, t_send_s: float, up_s: float, down_s: float) -> float:
        ts1 = clock.request(t_send_s)
        tc1_ns = round(self.at(t_send_s + up_s) * 1e9)
        t_recv_s = t_send_s + up_s + down_s
        assert clock.on_answer(tc1_ns, ts1, t_recv_s)
        return t_recv_s

    def telemetry(self, clock: PlantClock, t_sample_s: float, down_s: float) -> None:
        clock.on_stamp(self.at(t_sample_s), t_sample_s + down_s)


def _fly(ap: Autopilot, clock: PlantClock, duration_s: float, rng: random.Random | None = None,
         delay_s: float = 0.0005, jitter_s: float = 0.0) -> list[float]:
    """TIMESYNC at 10 Hz and telemetry at 50 Hz for ``duration_s``; the estimate's error (s) at every 20 ms."""
    errors, t, t_next_sync = [], 0.0, 0.0
    while t < duration_s:
        if t >= t_next_sync:
            up = delay_s + (jitter_s * rng.random() if rng else 0.0)
            down = delay_s + (jitter_s * rng.random() if rng else 0.0)
            ap.exchange(clock, t, up, down)
            t_next_sync = t + SYNC_PERIOD_S
        ap.telemetry(clock, t - 0.004, down_s=delay_s + (jitter_s * rng.random() if rng else 0.0))
        t += 0.02
        errors.append(clock.now_s(t) - ap.at(t))
    return errors


@pytest.mark.parametrize("rate", [0.85, 0.993, 1.1])
def test_a_clock_at_another_rate_is_followed_and_its_rate_measured(rate: float) -> None:
    """24 s at the rates measured on PX4 SITL (and a fast one): the estimate stays within a millisecond of the
    autopilot's clock, never seconds ahead (the old model led a 0.85 clock by 3.6 s here), and the rate is
    measured to 1e-4."""
    ap, clock = Autopilot(rate), PlantClock()
    errors = _fly(ap, clock, 24.0)
    assert max(abs(e) for e in errors[75:]) < 1e-3  # once the first 1.5 s measured the rate
    assert max(abs(e) for e in errors) < 0.02
    assert clock.rate_measured and clock.rate == pytest.approx(rate, abs=1e-4)
    assert clock.uplink_delay_s() == pytest.approx(rate * 0.0005, abs=1e-5)  # on the autopilot's clock
    status = clock.status(24.0)
    assert status.rate == clock.rate and status.synced and status.reanchors == 0


@pytest.mark.parametrize("rate", [0.85, 1.1])
def test_jitter_on_a_clock_at_another_rate(rate: float) -> None:
    """27 ms + U(0, 10 ms) each way, as the plant's latency fault: within 3 ms (the jitter's asymmetry)."""
    ap, clock = Autopilot(rate), PlantClock()
    errors = _fly(ap, clock, 20.0, rng=random.Random(4), delay_s=0.027, jitter_s=0.010)
    assert max(abs(e) for e in errors[100:]) < 0.003
    assert clock.rate == pytest.approx(rate, abs=2e-3)


def test_without_timesync_the_stamps_do_not_run_ahead_of_a_slow_clock() -> None:
    """No TIMESYNC answers at all (an autopilot that does not answer): the stamp bound alone, rate 1 assumed
    and so extrapolated at most STAMP_BOUND_PRIOR_AGE_S, leads a 0.85 clock by no more than that times 0.15
    instead of growing."""
    ap, clock = Autopilot(0.85), PlantClock()
    worst = 0.0
    t = 0.0
    while t < 24.0:
        ap.telemetry(clock, t, down_s=0.001)
        t += 0.02
        worst = max(worst, clock.now_s(t) - ap.at(t))
    assert worst < (0.1 + 0.02) * 0.15 + 0.002  # a bound is replaced at the first stamp past the age


def test_a_rate_change_is_followed_within_the_window() -> None:
    """The simulator slows down from 0.993 to 0.85 of wall time at once (load): the newest answer bounds the
    estimate (within the rate error times the time since that answer), and the rate follows within the 5 s
    window."""
    clock = PlantClock()
    ap = Autopilot(0.993)
    _fly(ap, clock, 10.0)
    ap2 = Autopilot(0.85, offset_s=ap.at(10.0) - 0.85 * 10.0)  # continuous at t = 10 s
    t, worst, settled = 10.0, 0.0, 0.0
    t_next = 10.0
    while t < 20.0:
        if t >= t_next:
            ap2.exchange(clock, t, 0.0005, 0.0005)
            t_next = t + SYNC_PERIOD_S
        t += 0.02
        error = abs(clock.now_s(t) - ap2.at(t))
        worst = max(worst, error)
        settled = max(settled, error) if t > 16.0 else 0.0
    assert worst < 0.035  # a 14 % rate step, over the ~0.2 s between two answers at most
    assert settled < 0.002
    assert clock.rate == pytest.approx(0.85, abs=1e-3)
    assert clock.reanchors <= 1  # the old line may no longer explain an answer: the window restarts, no harm


def test_a_reanchored_clock_restarts_the_window_and_keeps_the_rate() -> None:
    """The autopilot's clock jumps back by 2 s (re-anchored, not rebooted): the old samples describe another
    clock, the window restarts at once (a jump ahead is the test_plant_clock case), the rate is kept."""
    ap, clock = Autopilot(0.9), PlantClock()
    _fly(ap, clock, 6.0)
    ap.offset_s -= 2.0
    errors = _fly_from(ap, clock, 6.0, 9.0)
    assert clock.reanchors == 1
    assert max(abs(e) for e in errors[5:]) < 0.002
    assert clock.rate == pytest.approx(0.9, abs=1e-3)


def _fly_from(ap: Autopilot, clock: PlantClock, t0_s: float, t1_s: float) -> list[float]:
    errors, t, t_next = [], t0_s, t0_s
    while t < t1_s:
        if t >= t_next:
            ap.exchange(clock, t, 0.0005, 0.0005)
            t_next = t + SYNC_PERIOD_S
        ap.telemetry(clock, t - 0.004, down_s=0.0005)
        t += 0.02
        errors.append(clock.now_s(t) - ap.at(t))
    return errors


def test_a_rate_outside_the_sane_band_is_not_believed() -> None:
    """Answers that would make the autopilot's clock run at 10x (garbage, or a clock stepping each answer): the
    fit's rate is outside RATE_BAND, the window restarts and the last sane rate is kept."""
    clock = PlantClock()
    ap = Autopilot(1.0)
    _fly(ap, clock, 3.0)
    assert clock.rate == pytest.approx(1.0, abs=1e-4)
    t = 3.0
    for k in range(20):  # each answer 49 ms ahead of the last one's line, within the re-anchor tolerance
        ts1 = clock.request(t)
        assert clock.on_answer(round((ap.at(t) + 0.049 * (k + 1)) * 1e9), ts1, t + 0.001)
        t += SYNC_PERIOD_S
        assert RATE_BAND[0] <= clock.rate <= RATE_BAND[1]
    assert clock.reanchors >= 1


def test_the_old_stamp_bound_ran_ahead_of_a_slow_clock() -> None:
    """What the issue measured, as a regression guard on the model: with rate 1 assumed (what the companion
    did), a 0.85 clock is led by seconds after 24 s; the rate-aware model does not."""
    ap = Autopilot(0.85)
    bound = (ap.at(0.0), 0.0)  # the old bound kept max(stamp - t_recv): the first stamp, for a slow clock
    lead_old = bound[0] + (24.0 - bound[1]) - ap.at(24.0)
    assert lead_old == pytest.approx(3.6)
    clock = PlantClock()
    _fly(ap, clock, 24.0)
    assert abs(clock.now_s(24.0) - ap.at(24.0)) < 1e-3

"""The companion's estimate of the autopilot's clock (companion/estimation/clock.py) with exact link delays.

A simulated pair of clocks (autopilot = companion + offset) and a link that delays each direction by a known
amount, so every figure is checked against the truth: the offset, the "now" the controller flies on, and the
uplink delay a setpoint sent now will have. No wall clock is read: the numbers are exact, not timed.
"""

from __future__ import annotations

import random

import pytest

from companion.estimation.clock import SYNC_PERIOD_S, PlantClock

OFFSET_S = 123.456  # autopilot clock - companion clock


def _exchange(clock: PlantClock, t_send_s: float, up_s: float, down_s: float) -> float:
    """One TIMESYNC round trip over a link of the given delays; returns the companion time it ended."""
    ts1 = clock.request(t_send_s)
    tc1_ns = round((t_send_s + up_s + OFFSET_S) * 1e9)  # answered on arrival, on the autopilot's clock
    t_recv_s = t_send_s + up_s + down_s
    assert clock.on_answer(tc1_ns, ts1, t_recv_s)
    return t_recv_s


def _telemetry(clock: PlantClock, t_sample_s: float, down_s: float) -> None:
    """A message sampled at companion time ``t_sample_s`` (stamped on the autopilot clock) arriving late."""
    clock.on_stamp(t_sample_s + OFFSET_S, t_sample_s + down_s)


def test_stamps_alone_lag_by_the_downlink_delay() -> None:
    """Without TIMESYNC answers the clock is the newest stamp plus the time since: a delayed link delays it
    (this is what the companion flew on before, and why 27 ms + jitter of latency made it diverge)."""
    clock = PlantClock()
    assert clock.now_s(5.0) == 0.0  # nothing heard yet
    _telemetry(clock, 10.0, down_s=0.030)
    assert not clock.synced
    assert clock.now_s(10.050) - OFFSET_S == pytest.approx(10.020)  # 30 ms behind the truth (10.050)
    assert clock.uplink_delay_s() == 0.0


def test_symmetric_delayed_link_gives_the_true_clock_and_uplink_delay() -> None:
    clock = PlantClock()
    t = 0.0
    for _ in range(20):
        t = _exchange(clock, t, up_s=0.027, down_s=0.027) + SYNC_PERIOD_S
        _telemetry(clock, t - 0.040, down_s=0.027)
    assert clock.synced
    assert clock.now_s(t) - OFFSET_S == pytest.approx(t, abs=1e-6)
    assert clock.uplink_delay_s() == pytest.approx(0.027, abs=1e-6)


def test_jitter_the_best_round_trip_wins_and_the_uplink_is_the_median() -> None:
    rng = random.Random(1)
    clock = PlantClock()
    t = 0.0
    ups = []
    for _ in range(50):  # latency 27 ms + U(0, 10 ms) each way, as the plant's fault
        up, down = 0.027 + 0.010 * rng.random(), 0.027 + 0.010 * rng.random()
        ups.append(up)
        t = _exchange(clock, t, up, down) + SYNC_PERIOD_S
    err_s = clock.now_s(t) - OFFSET_S - t
    assert abs(err_s) < 0.003  # the jitter is +-5 ms of asymmetry per sample; the best sample is close
    assert 0.027 <= clock.uplink_delay_s() <= 0.037
    assert clock.uplink_delay_s() == pytest.approx(sorted(ups[-8:])[4], abs=0.004)


def test_the_offset_holds_when_a_fast_link_slows_down() -> None:
    """The clocks' offset is the clocks', not the link's: a link that becomes slow leaves "now" right at once,
    while the uplink delay follows the slow link within the median's few answers."""
    clock = PlantClock()
    t = 0.0
    for _ in range(20):
        t = _exchange(clock, t, 0.0005, 0.0005) + SYNC_PERIOD_S
    for _ in range(8):
        t = _exchange(clock, t, 0.030, 0.030) + SYNC_PERIOD_S
        _telemetry(clock, t - 0.035, down_s=0.030)
    assert clock.now_s(t) - OFFSET_S == pytest.approx(t, abs=1e-3)
    assert clock.uplink_delay_s() == pytest.approx(0.030, abs=1e-3)


def test_asymmetric_link_never_behind_the_stamps() -> None:
    """Only the downlink delayed: the symmetric assumption puts the clock 20 ms early, but a stamp that
    arrived says the autopilot's clock is at least there: the estimate is never behind the stamps."""
    clock = PlantClock()
    t = 0.0
    for _ in range(10):
        t = _exchange(clock, t, up_s=0.0, down_s=0.040) + SYNC_PERIOD_S
    truth = t
    naive = clock.best().offset_s + truth - OFFSET_S
    assert naive == pytest.approx(truth - 0.020, abs=1e-6)
    _telemetry(clock, truth - 0.004, down_s=0.002)  # a message sampled 4 ms ago, on the way 2 ms
    assert clock.now_s(truth) - OFFSET_S == pytest.approx(truth - 0.002, abs=1e-6)  # its stamp + 2 ms


def test_answers_that_are_not_ours_or_absurd_are_ignored() -> None:
    clock = PlantClock(max_rtt_s=0.5)
    assert not clock.on_answer(5_000_000_000, 42, 1.0)  # never asked: another peer's exchange
    ts1 = clock.request(1.0)
    assert not clock.on_answer(5_000_000_000, ts1, 2.0)  # round trip 1 s > 0.5 s
    ts1 = clock.request(3.0)
    assert not clock.on_answer(0, ts1, 3.01)  # tc1 = 0 is a request, not an answer
    assert not clock.synced and clock.rejected == 2
    ts1 = clock.request(4.0)
    assert clock.on_answer(round((4.005 + OFFSET_S) * 1e9), ts1, 4.010)
    assert not clock.on_answer(round((4.005 + OFFSET_S) * 1e9), ts1, 4.010)  # a duplicate
    clock.reset()
    assert not clock.synced and clock.now_s(10.0) == 0.0
    with pytest.raises(ValueError):
        PlantClock(window_s=0.0)


def test_old_samples_expire_and_a_clock_that_jumps_ahead_is_followed() -> None:
    """The autopilot's clock jumps ahead by 0.2 s (re-anchored): the newest answer bounds "now" from below at
    once, and the window forgets the old best sample."""
    clock = PlantClock(window_s=1.0)
    t = 0.0
    for _ in range(10):
        t = _exchange(clock, t, 0.001, 0.001) + SYNC_PERIOD_S
    jump_s = 0.2
    ts1 = clock.request(t)
    assert clock.on_answer(round((t + 0.001 + OFFSET_S + jump_s) * 1e9), ts1, t + 0.002)
    assert clock.now_s(t + 0.002) - OFFSET_S - jump_s == pytest.approx(t + 0.002, abs=0.002)

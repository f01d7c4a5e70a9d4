"""Seed 003's metrics: the fixed 20 Hz grid whatever the controller's rate, and the flight time's completion."""

from __future__ import annotations

import numpy as np
import pytest

from mpcflight.analysis.seed003 import ARRIVE_M, Seed003Collector, completion_time_s


@pytest.mark.parametrize(("rate_hz", "expected"), [(20, 41), (40, 41), (50, 41), (100, 41), (30, 41)])
def test_the_grid_takes_about_20_samples_a_second_at_any_rate(rate_hz: int, expected: int) -> None:
    c = Seed003Collector()
    for t in np.arange(0, round(2.0 * rate_hz) + 1) / rate_hz:  # 2 s of ticks
        c.track(float(t), np.array([0.0, 0.03, 0.04]), np.zeros(3), np.zeros(3), np.array([0.2, 0.0, 0.0]))
    m = c.result()
    assert m is not None
    assert abs(m.samples - expected) <= 1
    assert m.global_error_m == pytest.approx(0.05 * m.samples)
    assert m.step_error_m == pytest.approx(0.05)
    assert m.velocity_error_mps == pytest.approx(0.2)
    assert m.velocity_error_sum_mps == pytest.approx(0.2 * m.samples)


def test_non_finite_positions_and_missing_velocities_are_left_out() -> None:
    c = Seed003Collector()
    c.track(0.0, np.array([np.nan, 0.0, 0.0]), np.zeros(3), np.zeros(3), None)
    assert c.result() is None
    c.track(0.05, np.array([0.1, 0.0, 0.0]), np.zeros(3), np.full(3, np.nan), np.zeros(3))
    m = c.result()
    assert m is not None and m.samples == 1 and m.velocity_error_mps is None and m.velocity_error_sum_mps is None


def test_completion_is_the_first_arrival_after_the_last_gate_interpolated_to_the_ball() -> None:
    t = np.arange(0.0, 10.0, 0.1)
    x = np.clip(1.0 - 0.2 * np.abs(t - 5.0), 0.0, None)  # at the end point (x = 1) at t = 5 s, away otherwise
    pos = np.column_stack([x, np.zeros_like(t), np.zeros_like(t)])
    end = np.array([1.0, 0.0, 0.0])
    done = completion_time_s(t, pos, end, after_s=0.0)
    assert done == pytest.approx(5.0 - ARRIVE_M / 0.2)  # entering the ball, not reaching its centre
    assert completion_time_s(t, pos, end, after_s=6.5) is None  # left the ball before the last gate: never
    assert completion_time_s(t, pos, end, after_s=4.5) == pytest.approx(4.5)  # already inside at the last gate

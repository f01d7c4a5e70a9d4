"""Yaw commanding outside the MPC and the heading-free rotation of eq. 3."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control.yaw import YawCommander, hf_from_world, world_from_hf
from flightcore.frames import matrix_from_euler_zyx

angles = st.floats(min_value=-0.6, max_value=0.6, allow_nan=False)
yaws = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(angles, angles, yaws)
def test_eq3_round_trip_and_norm(roll_hf: float, pitch_hf: float, yaw: float) -> None:
    roll, pitch = world_from_hf(roll_hf, pitch_hf, yaw)
    back = hf_from_world(roll, pitch, yaw)
    assert back == pytest.approx((roll_hf, pitch_hf), abs=1e-12)
    # a rotation: the commanded tilt magnitude is the same in both frames
    assert math.hypot(roll, pitch) == pytest.approx(math.hypot(roll_hf, pitch_hf), abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(min_value=-0.02, max_value=0.02, allow_nan=False),
    st.floats(min_value=-0.02, max_value=0.02, allow_nan=False),
    yaws,
)
def test_eq3_gives_the_heading_free_thrust_direction(roll_hf: float, pitch_hf: float, yaw: float) -> None:
    """The heading-free angles tilt thrust as roll/pitch would at yaw 0 (small-angle model of eq. 6)."""
    roll, pitch = world_from_hf(roll_hf, pitch_hf, yaw)
    body_z_world = matrix_from_euler_zyx(roll, pitch, yaw)[:, 2]
    body_z_hf = matrix_from_euler_zyx(roll_hf, pitch_hf, 0.0)[:, 2]
    # second-order small: |angle| <= 0.02 rad -> error well below 1e-3
    assert body_z_world[:2] == pytest.approx(body_z_hf[:2], abs=1e-3)
    # and to first order body_z = [pitch_hf, -roll_hf] (positive pitch accelerates to +x, roll to -y)
    assert body_z_world[:2] == pytest.approx([pitch_hf, -roll_hf], abs=1e-3)


def test_eq3_at_quarter_turn() -> None:
    """Nose north (yaw +90 deg ENU): tilting thrust east (hf pitch) is a pure positive roll (right wing down)."""
    roll, pitch = world_from_hf(0.0, 0.1, math.pi / 2)
    assert (roll, pitch) == pytest.approx((0.1, 0.0), abs=1e-12)
    body_z = matrix_from_euler_zyx(roll, pitch, math.pi / 2)[:, 2]
    assert body_z == pytest.approx([math.sin(0.1), 0.0, math.cos(0.1)], abs=1e-12)


def test_yaw_holds_initial_heading_without_reference() -> None:
    cmd = YawCommander(max_rate_radps=1.0, dt_s=0.025)
    assert cmd.update(0.7) == pytest.approx(0.7)
    for yaw_now in (0.9, 0.2, -1.0):  # the vehicle drifting does not move the held command
        assert cmd.update(yaw_now) == pytest.approx(0.7)


def test_yaw_rate_limited_towards_reference() -> None:
    dt, rate = 0.025, 1.0
    cmd = YawCommander(max_rate_radps=rate, dt_s=dt)
    cmd.update(0.0)
    values = [cmd.update(0.0, 1.0) for _ in range(60)]
    steps = np.diff([0.0, *values])
    assert np.all(steps <= rate * dt + 1e-12)
    assert values[0] == pytest.approx(rate * dt)
    assert values[-1] == pytest.approx(1.0)  # 1 rad at 1 rad/s takes 40 ticks of 25 ms; then it stays


def test_yaw_turns_the_short_way_across_pi_and_stays_continuous() -> None:
    dt = 0.025
    cmd = YawCommander(max_rate_radps=2.0, dt_s=dt)
    cmd.update(3.0)
    values = [cmd.update(3.0, -3.0) for _ in range(20)]
    # -3.0 is 0.283 rad ahead through +pi, not 6 rad back
    assert np.all(np.diff([3.0, *values]) >= 0.0)
    assert values[-1] == pytest.approx(2.0 * math.pi - 3.0)
    assert np.max(np.abs(np.diff(values))) <= 2.0 * dt + 1e-12  # no wrap jump


@pytest.mark.parametrize(("rate", "dt"), [(0.0, 0.025), (1.0, 0.0), (float("nan"), 0.025)])
def test_yaw_commander_rejects_bad_settings(rate: float, dt: float) -> None:
    with pytest.raises(ValueError, match=r"max_rate_radps|dt_s"):
        YawCommander(rate, dt)


def test_yaw_commander_rejects_nan_first_yaw() -> None:
    with pytest.raises(ValueError, match="yaw_now_rad"):
        YawCommander(1.0, 0.025).update(float("nan"))

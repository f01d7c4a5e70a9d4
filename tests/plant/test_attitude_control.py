"""Attitude cascade closed on the real Multirotor: roll step, yaw step, rate limits, anti-windup, bad input.

The vehicle is the plant's 6-DOF model of plant/airframes/default_quad.yaml; the loop runs at 100 Hz with the
tuned defaults. Thresholds are behaviour a pilot expects (settles, little overshoot), not recorded outputs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from flightcore.frames import (
    euler_zyx_from_wxyz,
    rotation_to_wxyz,
    wrap_pi,
    wxyz_from_euler_zyx,
    wxyz_to_rotation,
)
from plant.autopilot import quat
from plant.autopilot.attitude_control import ATTITUDE_DEFAULTS, AttitudeController
from plant.dynamics.airframe import load_airframe
from plant.dynamics.multirotor import Multirotor

AF = load_airframe("default_quad")
DT = 0.01


def hovering_vehicle() -> Multirotor:
    vehicle = Multirotor(AF, pos_ned_m=(0.0, 0.0, -30.0))
    state = vehicle.state
    state.rotor_speed_radps[:] = math.sqrt(AF.hover_thrust_norm) * AF.rotor_speed_max_radps
    vehicle.set_state(state)
    return vehicle


def fly(
    controller: AttitudeController,
    euler_sp: Callable[[float], tuple[float, float, float]],
    duration_s: float,
    vehicle: Multirotor | None = None,
) -> dict[str, np.ndarray]:
    """Fly the cascade; thrust keeps the vertical force of hover at the current tilt."""
    vehicle = vehicle or hovering_vehicle()
    t, euler, omega, rate_sp, motors = [], [], [], [], []
    for k in range(round(duration_s / DT)):
        s = vehicle.state
        roll, pitch, _ = euler_zyx_from_wxyz(s.q_frd_ned)
        thrust = AF.hover_thrust_norm / max(math.cos(roll) * math.cos(pitch), 0.5)
        out = controller.update(wxyz_from_euler_zyx(*euler_sp(k * DT)), thrust, s.q_frd_ned, s.omega_frd_radps, DT)
        vehicle.step(out.motor_cmd, DT)
        t.append((k + 1) * DT)
        euler.append(euler_zyx_from_wxyz(vehicle.state.q_frd_ned))
        omega.append(vehicle.state.omega_frd_radps)
        rate_sp.append(out.rate_sp_frd_radps)
        motors.append(out.motor_cmd)
    return {
        "t": np.array(t),
        "euler": np.array(euler),
        "omega": np.array(omega),
        "rate_sp": np.array(rate_sp),
        "motors": np.array(motors),
        "vehicle": vehicle,
    }


@pytest.fixture()
def controller() -> AttitudeController:
    return AttitudeController(ATTITUDE_DEFAULTS, AF)


def test_roll_step_settles_with_small_overshoot(controller: AttitudeController) -> None:
    step = math.radians(10.0)
    log = fly(controller, lambda t: (step if t >= 0.2 else 0.0, 0.0, 0.0), 2.0)
    roll = log["euler"][:, 0]
    after = log["t"] >= 0.2
    t_after = log["t"][after] - 0.2
    r = roll[after] / step
    assert r.max() < 1.08, "overshoot above 8 %"
    # Roughly first order with a time constant of 0.1-0.2 s: 63 % reached by 0.25 s, within 3 % after 0.7 s.
    t63 = t_after[np.argmax(r >= 0.632)]
    assert 0.05 < t63 < 0.25
    assert np.all(np.abs(r[t_after >= 0.7] - 1.0) < 0.03)
    # Pitch and yaw barely disturbed.
    assert np.max(np.abs(log["euler"][:, 1:])) < math.radians(1.0)


def test_tracks_a_yaw_step_and_keeps_level(controller: AttitudeController) -> None:
    step = math.radians(30.0)
    log = fly(controller, lambda t: (0.0, 0.0, step if t >= 0.2 else 0.0), 3.5)
    yaw = log["euler"][:, 2]
    assert yaw.max() < step * 1.1
    assert np.all(np.abs(yaw[log["t"] >= 2.5] - step) < math.radians(1.0))
    assert np.max(np.abs(log["euler"][:, :2])) < math.radians(1.5)


def test_yaw_is_deprioritised_against_tilt(controller: AttitudeController) -> None:
    """With MC_YAW_WEIGHT < 1 a combined tilt + heading error asks for tilt first (reduced attitude)."""
    q = np.array([1.0, 0.0, 0.0, 0.0])
    q_sp = wxyz_from_euler_zyx(math.radians(5.0), 0.0, math.radians(5.0))
    rate = controller.attitude_rate_setpoint(q_sp, q)
    roll_only = controller.attitude_rate_setpoint(wxyz_from_euler_zyx(math.radians(5.0), 0.0, 0.0), q)
    yaw_only = controller.attitude_rate_setpoint(wxyz_from_euler_zyx(0.0, 0.0, math.radians(5.0)), q)
    assert rate[0] == pytest.approx(roll_only[0], rel=0.05)
    # Small errors: MC_YAW_P is the yaw gain (the weight's scaling is compensated), as in PX4.
    assert yaw_only[2] == pytest.approx(ATTITUDE_DEFAULTS["MC_YAW_P"] * math.radians(5.0), rel=0.01)
    full = AttitudeController({**ATTITUDE_DEFAULTS, "MC_YAW_WEIGHT": 1.0}, AF)
    assert full.attitude_rate_setpoint(q_sp, q)[2] > 0.0


def test_rate_limits_are_honoured() -> None:
    limit_dps = 60.0
    params = {**ATTITUDE_DEFAULTS, "MC_ROLLRATE_MAX": limit_dps, "MC_YAWRATE_MAX": 30.0}
    controller = AttitudeController(params, AF)
    log = fly(controller, lambda t: (math.radians(40.0), 0.0, math.radians(60.0)), 1.5)
    rate_sp = np.degrees(log["rate_sp"])
    assert np.max(np.abs(rate_sp[:, 0])) <= limit_dps + 1e-9
    assert np.max(np.abs(rate_sp[:, 2])) <= 30.0 + 1e-9
    # The vehicle follows the limited rate: the roll rate stays close to it (the rate loop's overshoot).
    assert np.max(np.abs(np.degrees(log["omega"][:, 0]))) < limit_dps * 1.15
    assert np.max(np.abs(rate_sp[:, 0])) == pytest.approx(limit_dps)
    # Rate-only mode clips as well.
    out = controller.update_rates(np.array([10.0, -10.0, 10.0]), 0.5, np.zeros(3), DT)
    np.testing.assert_allclose(np.degrees(out.rate_sp_frd_radps), [limit_dps, -220.0, 30.0])


def test_integrator_does_not_wind_into_saturation() -> None:
    """A rate error the mixer cannot meet stops the integrator; an achievable one keeps integrating."""
    saturating = AttitudeController({**ATTITUDE_DEFAULTS, "MC_ROLLRATE_P": 0.5, "MC_ROLLRATE_I": 2.0}, AF)
    achievable = AttitudeController({**ATTITUDE_DEFAULTS, "MC_ROLLRATE_P": 0.01, "MC_ROLLRATE_I": 2.0}, AF)
    rate_sp = np.array([math.radians(200.0), 0.0, 0.0])
    for c in (saturating, achievable):
        for _ in range(20):
            out = c.update_rates(rate_sp, 0.6, np.zeros(3), DT)
    assert out is not None
    sat_out = saturating.update_rates(rate_sp, 0.6, np.zeros(3), DT)
    assert sat_out.saturated and sat_out.mixer.sat_positive_frd[0]
    assert saturating.rate_int[0] == pytest.approx(2.0 * math.radians(200.0) * DT * _fade(200.0), rel=1e-6)
    assert achievable.rate_int[0] == pytest.approx(min(0.3, 21 * 2.0 * math.radians(200.0) * DT * _fade(200.0)))


def _fade(err_dps: float) -> float:
    """PX4's I-term fade for a rate error, 1 - (err / 400 deg/s)^2."""
    return 1.0 - (err_dps / 400.0) ** 2


def test_nan_setpoint_is_safe_and_counted(controller: AttitudeController) -> None:
    vehicle = hovering_vehicle()
    bad = np.array([np.nan, 0.0, 0.0, 0.0])
    for k in range(200):
        s = vehicle.state
        q_sp = bad if k % 2 == 0 else wxyz_from_euler_zyx(0.0, 0.0, 0.0)
        thrust = float("nan") if k % 3 == 0 else AF.hover_thrust_norm
        out = controller.update(q_sp, thrust, s.q_frd_ned, s.omega_frd_radps, DT)
        assert np.all(np.isfinite(out.motor_cmd)) and np.all(np.isfinite(out.torque_norm_frd))
        vehicle.step(out.motor_cmd, DT)
    s = vehicle.state
    assert np.max(np.abs(euler_zyx_from_wxyz(s.q_frd_ned)[:2])) < math.radians(0.5)
    assert abs(s.pos_ned_m[2] + 30.0) < 0.05  # the held thrust kept it hovering
    assert controller.nonfinite_count == 100 + 67


@pytest.mark.parametrize(
    ("q", "omega"),
    [
        (np.array([np.nan, 0.0, 0.0, 0.0]), np.zeros(3)),
        (np.array([1.0, 0.0, 0.0, 0.0]), np.array([np.inf, 0.0, 0.0])),
        (np.zeros(4), np.zeros(3)),
    ],
    ids=["nan-attitude", "inf-gyro", "zero-quaternion"],
)
def test_bad_measurement_gives_zero_torque(controller: AttitudeController, q: np.ndarray, omega: np.ndarray) -> None:
    out = controller.update(np.array([1.0, 0.0, 0.0, 0.0]), 0.5, q, omega, DT)
    np.testing.assert_array_equal(out.torque_norm_frd, 0.0)
    np.testing.assert_allclose(out.motor_cmd, math.sqrt(0.5))
    assert controller.nonfinite_count == 1


@pytest.mark.parametrize(
    ("name", "value", "match"),
    [
        ("MC_ROLLRATE_MAX", 0.0, "MC_ROLLRATE_MAX"),
        ("MC_ROLL_P", float("nan"), "MC_ROLL_P"),
        ("MC_YAW_WEIGHT", 1.5, "MC_YAW_WEIGHT"),
        ("MC_PITCHRATE_I", "fast", "MC_PITCHRATE_I"),
    ],
)
def test_bad_parameters_name_the_parameter(name: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        AttitudeController({**ATTITUDE_DEFAULTS, name: value}, AF)  # type: ignore[dict-item]


_angles = st.floats(-math.pi, math.pi)


@settings(max_examples=100, deadline=None)
@given(a=st.tuples(_angles, _angles, _angles), b=st.tuples(_angles, _angles, _angles))
def test_quaternion_helpers_agree_with_scipy(a: tuple, b: tuple) -> None:
    """The loop's hand-written quaternion operations (kept for speed) against scipy's Rotation."""
    qa, qb = wxyz_from_euler_zyx(*a), wxyz_from_euler_zyx(*b)
    ra, rb = wxyz_to_rotation(qa), wxyz_to_rotation(qb)
    prod = quat.mul(qa, qb)
    np.testing.assert_allclose(wxyz_to_rotation(prod).as_matrix(), (ra * rb).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(quat.body_z(qa), ra.as_matrix()[:, 2], atol=1e-12)
    np.testing.assert_allclose(quat.from_matrix(ra.as_matrix()), rotation_to_wxyz(ra), atol=1e-9)
    assert abs(wrap_pi(quat.yaw_rad(qa) - ra.as_euler("ZYX")[0])) < 1e-9
    u, v = quat.body_z(qa), quat.body_z(qb)
    tilt = quat.from_two_vectors(u, v)
    if tilt is not None:
        np.testing.assert_allclose(wxyz_to_rotation(tilt).apply(u), v, atol=1e-9)
        # Shortest arc: the angle is that between the vectors.
        angle = Rotation.from_matrix(wxyz_to_rotation(tilt).as_matrix()).magnitude()
        assert angle == pytest.approx(math.acos(np.clip(u @ v, -1.0, 1.0)), abs=1e-6)

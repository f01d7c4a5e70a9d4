"""Position control closed on the real Multirotor + attitude cascade: Hold, Land, Takeoff; thrust/tilt laws.

Flights use plant/airframes/default_quad.yaml at 100 Hz with the tuned defaults (still air, true state).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightcore.frames import euler_zyx_from_wxyz, wxyz_to_rotation
from plant.autopilot.attitude_control import ATTITUDE_DEFAULTS, AttitudeController
from plant.autopilot.position_control import (
    POSITION_DEFAULTS,
    PositionController,
    attitude_from_thrust,
    hold_setpoint,
    land_setpoint,
    takeoff_setpoint,
)
from plant.dynamics.airframe import GRAVITY_MPS2, load_airframe
from plant.dynamics.multirotor import Multirotor

AF = load_airframe("default_quad")
DT = 0.01


def vehicle_at(pos_ned_m: tuple[float, float, float], hovering: bool) -> Multirotor:
    vehicle = Multirotor(AF, pos_ned_m=pos_ned_m)
    if hovering:
        state = vehicle.state
        state.rotor_speed_radps[:] = math.sqrt(AF.hover_thrust_norm) * AF.rotor_speed_max_radps
        vehicle.set_state(state)
    return vehicle


def fly(vehicle: Multirotor, params: dict, setpoint, duration_s: float) -> dict[str, np.ndarray]:
    """``setpoint(state) -> (pos_sp, vel_sp, vel_max_up or None)``; returns the logged truth and thrust."""
    pos_ctl = PositionController(params)
    att_ctl = AttitudeController(ATTITUDE_DEFAULTS, AF)
    log: dict[str, list] = {"t": [], "pos": [], "vel": [], "thrust": [], "tilt": []}
    for k in range(round(duration_s / DT)):
        s = vehicle.state
        pos_sp, vel_sp, up = setpoint(s)
        q_sp, thrust = pos_ctl.update(pos_sp, vel_sp, 0.0, s.pos_ned_m, s.vel_ned_mps, DT, vel_max_up_mps=up)
        landed = vehicle.on_ground and thrust <= params.get("MPC_THR_MIN", POSITION_DEFAULTS["MPC_THR_MIN"])
        out = att_ctl.update(q_sp, thrust, s.q_frd_ned, s.omega_frd_radps, DT, landed=landed)
        vehicle.step(out.motor_cmd, DT)
        s = vehicle.state
        roll, pitch, _ = euler_zyx_from_wxyz(s.q_frd_ned)
        log["t"].append((k + 1) * DT)
        log["pos"].append(s.pos_ned_m)
        log["vel"].append(s.vel_ned_mps)
        log["thrust"].append(thrust)
        log["tilt"].append(math.acos(math.cos(roll) * math.cos(pitch)))
    return {k: np.array(v) for k, v in log.items()}


def test_hover_hold_at_2m_with_wrong_hover_thrust_and_offset() -> None:
    """A 10 % wrong MPC_THR_HOVER and a 0.5 m offset: the velocity integrator and P loop bring it home."""
    params = {**POSITION_DEFAULTS, "MPC_THR_HOVER": 0.9 * AF.hover_thrust_norm}
    hold = np.array([0.0, 0.0, -2.0])
    vehicle = vehicle_at((0.4, -0.3, -2.0), hovering=True)
    log = fly(vehicle, params, lambda s: (*hold_setpoint(hold), None), 12.0)
    err = np.linalg.norm(log["pos"] - hold, axis=1)
    assert np.all(err[log["t"] >= 7.0] < 0.03), f"max error after 7 s: {err[log['t'] >= 7.0].max():.3f} m"
    assert np.max(log["pos"][:, 2]) < -1.8  # never sagged more than 20 cm while the integrator learned
    # The thrust it settled on is the true hover thrust, m g / max thrust, not the parameter.
    assert np.mean(log["thrust"][-100:]) == pytest.approx(AF.hover_thrust_norm, rel=0.01)


def test_hold_still_air_stays_within_a_centimetre() -> None:
    hold = np.array([1.0, 2.0, -2.0])
    vehicle = vehicle_at(tuple(hold), hovering=True)
    log = fly(vehicle, dict(POSITION_DEFAULTS), lambda s: (*hold_setpoint(hold), None), 4.0)
    assert np.max(np.linalg.norm(log["pos"] - hold, axis=1)) < 0.01


def test_land_descends_at_land_speed_and_touches_down_gently() -> None:
    params = dict(POSITION_DEFAULTS)
    hold = np.array([0.5, -0.5, -2.0])
    vehicle = vehicle_at(tuple(hold), hovering=True)
    log = fly(vehicle, params, lambda s: (*land_setpoint(hold, params), None), 9.0)
    mid = (log["pos"][:, 2] > -1.5) & (log["pos"][:, 2] < -0.5)
    assert mid.sum() > 50
    np.testing.assert_allclose(log["vel"][mid, 2], params["MPC_LAND_SPEED"], atol=0.1)
    assert vehicle.on_ground
    assert 0.0 < vehicle.max_touchdown_speed_mps < 1.0
    # Horizontal position held during the descent.
    assert np.max(np.linalg.norm(log["pos"][:, :2] - hold[:2], axis=1)) < 0.05
    # On the ground the velocity integrator drives the thrust down to MPC_THR_MIN, where it stops.
    assert log["thrust"][-1] == pytest.approx(params["MPC_THR_MIN"], abs=1e-6)


def test_takeoff_climbs_at_takeoff_speed_to_target() -> None:
    params = dict(POSITION_DEFAULTS)
    target = np.array([0.0, 0.0, -2.5])
    vehicle = vehicle_at((0.0, 0.0, 0.0), hovering=False)
    log = fly(vehicle, params, lambda s: takeoff_setpoint(target, params), 7.0)
    climb = -log["vel"][:, 2]
    tko = params["MPC_TKO_SPEED"]
    assert climb.max() == pytest.approx(tko, rel=0.1)
    assert np.min(log["pos"][:, 2]) > target[2] - 0.1  # overshoot under 10 cm
    assert np.all(np.abs(log["pos"][log["t"] >= 5.0, 2] - target[2]) < 0.03)
    assert not vehicle.on_ground


def test_velocity_control_on_nan_position_axes() -> None:
    """PX4 trajectory semantics: NaN position = velocity control on that axis (here 1 m/s north, climb)."""
    params = dict(POSITION_DEFAULTS)
    vehicle = vehicle_at((0.0, 0.0, -5.0), hovering=True)
    pos_sp = np.array([np.nan, 0.0, np.nan])
    vel_sp = np.array([1.0, np.nan, -0.5])
    log = fly(vehicle, params, lambda s: (pos_sp, vel_sp, None), 5.0)
    late = log["t"] >= 3.5
    np.testing.assert_allclose(log["vel"][late, 0], 1.0, atol=0.05)
    np.testing.assert_allclose(log["vel"][late, 2], -0.5, atol=0.05)
    assert np.max(np.abs(log["pos"][:, 1])) < 0.02


def test_thrust_vector_points_the_body_and_keeps_heading() -> None:
    thrust_ned = np.array([0.2, -0.1, -0.6])
    for yaw in (0.0, 1.0, -2.5):
        q = attitude_from_thrust(thrust_ned, yaw)
        rot = wxyz_to_rotation(q)
        # Thrust acts along body -z.
        np.testing.assert_allclose(
            rot.apply([0.0, 0.0, -1.0]), thrust_ned / np.linalg.norm(thrust_ned), atol=1e-12
        )
        # Body x lies in the vertical plane of the commanded heading.
        x_b = rot.apply([1.0, 0.0, 0.0])
        assert math.atan2(x_b[1], x_b[0]) == pytest.approx(yaw, abs=1e-9)


def test_tilt_limit_and_thrust_limits() -> None:
    params = {**POSITION_DEFAULTS, "MPC_TILTMAX_AIR": 30.0}
    pc = PositionController(params)
    far_level = np.array([100.0, 50.0, 0.0])
    q, thrust = pc.update(far_level, np.full(3, np.nan), 0.0, np.zeros(3), np.zeros(3), DT)
    body_z = wxyz_to_rotation(q).apply([0.0, 0.0, 1.0])
    assert math.degrees(math.acos(body_z[2])) == pytest.approx(30.0, abs=1e-6)
    # Level flight at the tilt limit: the vertical thrust still holds the weight.
    assert thrust * math.cos(math.radians(30.0)) == pytest.approx(params["MPC_THR_HOVER"], rel=1e-6)
    # Vertical priority: climbing hard too, the vertical thrust keeps sqrt(max^2 - margin^2) and the
    # horizontal gets only the margin.
    pc.reset()
    q, thrust = pc.update(
        np.array([100.0, 50.0, -20.0]), np.full(3, np.nan), 0.0, np.zeros(3), np.zeros(3), DT
    )
    assert thrust == pytest.approx(params["MPC_THR_MAX"])
    vertical = float(-pc.thrust_sp_ned[2])
    margin = params["MPC_THR_XY_MARG"]
    assert vertical == pytest.approx(math.sqrt(params["MPC_THR_MAX"] ** 2 - margin**2), rel=1e-6)
    assert np.linalg.norm(pc.thrust_sp_ned[:2]) == pytest.approx(margin, rel=1e-6)
    # Braking a fast climb never drops below MPC_THR_MIN.
    pc.reset()
    climbing_fast = np.array([0.0, 0.0, -5.0])
    _, thrust = pc.update(np.zeros(3), np.full(3, np.nan), 0.0, np.zeros(3), climbing_fast, DT)
    assert thrust == pytest.approx(params["MPC_THR_MIN"])


def test_hover_thrust_from_acceleration_map() -> None:
    """Zero error gives exactly MPC_THR_HOVER; 1 m/s^2 up asks for hover * (1 + 1/g) (linear thrust map)."""
    params = {**POSITION_DEFAULTS, "MPC_Z_VEL_I_ACC": 0.0}
    pc = PositionController(params)
    _, thrust = pc.update(np.zeros(3), np.full(3, np.nan), 0.0, np.zeros(3), np.zeros(3), DT)
    assert thrust == pytest.approx(params["MPC_THR_HOVER"])
    pc.reset()
    vel_p = params["MPC_Z_VEL_P_ACC"]
    _, thrust = pc.update(
        np.full(3, np.nan), np.array([np.nan, np.nan, -1.0 / vel_p]), 0.0, np.zeros(3), np.zeros(3), DT
    )
    assert thrust == pytest.approx(params["MPC_THR_HOVER"] * (1.0 + 1.0 / GRAVITY_MPS2))


def test_bad_measurement_gives_level_hover_and_is_counted() -> None:
    pc = PositionController(POSITION_DEFAULTS)
    q, thrust = pc.update(np.zeros(3), np.full(3, np.nan), 0.5, np.array([np.nan, 0, 0]), np.zeros(3), DT)
    assert thrust == pytest.approx(POSITION_DEFAULTS["MPC_THR_HOVER"])
    roll, pitch, yaw = euler_zyx_from_wxyz(q)
    assert abs(roll) < 1e-12 and abs(pitch) < 1e-12 and yaw == pytest.approx(0.5)
    assert pc.nonfinite_count == 1


def test_bad_inputs_name_the_field() -> None:
    pc = PositionController(POSITION_DEFAULTS)
    with pytest.raises(ValueError, match="pos_sp_ned_m"):
        pc.update(np.array([np.inf, 0, 0]), np.full(3, np.nan), 0.0, np.zeros(3), np.zeros(3), DT)
    with pytest.raises(ValueError, match="vel_ned_mps"):
        pc.update(np.zeros(3), np.full(3, np.nan), 0.0, np.zeros(3), np.zeros(2), DT)
    with pytest.raises(ValueError, match="MPC_THR_MIN"):
        PositionController({**POSITION_DEFAULTS, "MPC_THR_MIN": 0.8})
    with pytest.raises(ValueError, match="MPC_TILTMAX_AIR"):
        PositionController({**POSITION_DEFAULTS, "MPC_TILTMAX_AIR": 95.0})

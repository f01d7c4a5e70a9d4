"""The fused position -> attitude call gives the separate calls' numbers bit for bit, in isolation and in flight."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightcore.frames import wxyz_from_euler_zyx
from plant.autopilot.attitude_control import AttitudeController
from plant.autopilot.cascade import PositionAttitudeCascade
from plant.autopilot.commander import PreflightStatus
from plant.autopilot.flight_stack import FlightStack
from plant.autopilot.params import ParamTable
from plant.autopilot.position_control import PositionController
from plant.dynamics.airframe import load_airframe
from plant.dynamics.multirotor import Multirotor

DT_S = 0.01


def _pair(airframe_name: str = "default_quad") -> tuple[PositionController, AttitudeController]:
    airframe = load_airframe(airframe_name)
    params = ParamTable()
    params.set("MPC_THR_HOVER", round(airframe.hover_thrust_norm, 4))
    return PositionController(params.as_mapping()), AttitudeController(params.as_mapping(), airframe)


def _random_inputs(rng: np.random.Generator) -> tuple:
    pos_sp = rng.normal(0.0, 3.0, 3)
    vel_sp = rng.normal(0.0, 1.0, 3)
    pos_sp[rng.random(3) < 0.2] = np.nan  # velocity control on some axes
    vel_sp[rng.random(3) < 0.4] = np.nan  # no feed-forward on some
    yaw_sp = math.nan if rng.random() < 0.2 else float(rng.uniform(-math.pi, math.pi))
    pos, vel = rng.normal(0.0, 3.0, 3), rng.normal(0.0, 1.5, 3)
    q = wxyz_from_euler_zyx(*rng.normal(0.0, 0.3, 2), float(rng.uniform(-math.pi, math.pi)))
    omega = rng.normal(0.0, 0.5, 3)
    landed = bool(rng.random() < 0.1)
    climb = None if rng.random() < 0.5 else float(rng.uniform(0.5, 3.0))
    return pos_sp, vel_sp, yaw_sp, pos, vel, q, omega, landed, climb


@pytest.mark.parametrize("airframe", ["default_quad", "hexa_x"])
def test_fused_step_equals_the_separate_steps_bit_for_bit(airframe: str) -> None:
    sep_pos, sep_att = _pair(airframe)
    fused_pos, fused_att = _pair(airframe)
    cascade = PositionAttitudeCascade(fused_pos, fused_att)
    rng = np.random.default_rng(11)
    for step in range(400):
        pos_sp, vel_sp, yaw_sp, pos, vel, q, omega, landed, climb = _random_inputs(rng)
        if step % 97 == 5:  # a bad measurement now and then: both count it and command safely
            vel = np.array([math.nan, 0.0, 0.0])
        p_out = sep_pos.update(pos_sp, vel_sp, yaw_sp, pos, vel, DT_S, landed, climb)
        a_out = sep_att.update(p_out.q_sp_frd_ned, p_out.thrust_norm, q, omega, DT_S, landed=landed)
        fp_out, fa_out = cascade.update(pos_sp, vel_sp, yaw_sp, pos, vel, q, omega, DT_S, landed, climb)
        assert fp_out.q_sp_frd_ned.tobytes() == p_out.q_sp_frd_ned.tobytes(), step
        assert fp_out.thrust_norm == p_out.thrust_norm or (math.isnan(fp_out.thrust_norm)
                                                           and math.isnan(p_out.thrust_norm)), step
        for name in ("rate_sp_frd_radps", "torque_norm_frd", "motor_cmd", "mixer_outputs"):
            assert getattr(fa_out, name).tobytes() == getattr(a_out, name).tobytes(), (step, name)
        assert (fa_out.saturated, fa_out.thrust_norm) == (a_out.saturated, a_out.thrust_norm), step
        assert fused_pos.buffers[1].tobytes() == sep_pos.buffers[1].tobytes(), step  # position state
        assert fused_att.buffers[1].tobytes() == sep_att.buffers[1].tobytes(), step  # attitude state
    assert (fused_pos.nonfinite_count, fused_att.nonfinite_count) == (sep_pos.nonfinite_count,
                                                                      sep_att.nonfinite_count)
    assert fused_pos.nonfinite_count > 0


def test_an_infinite_setpoint_raises_and_leaves_both_states_alone() -> None:
    pos, att = _pair()
    cascade = PositionAttitudeCascade(pos, att)
    q, zeros = np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)
    cascade.update(np.array([0.0, 0.0, -1.0]), np.full(3, np.nan), 0.0, zeros, zeros, q, zeros, DT_S)
    states = (pos.buffers[1].copy(), att.buffers[1].copy())
    with pytest.raises(ValueError, match="infinite"):
        cascade.update(np.array([math.inf, 0.0, -1.0]), np.full(3, np.nan), 0.0, zeros, zeros, q, zeros, DT_S)
    assert pos.buffers[1].tobytes() == states[0].tobytes() and att.buffers[1].tobytes() == states[1].tobytes()


def _fly(stack: FlightStack, seconds: float) -> list[bytes]:
    """Arm, take off and hold in closed loop with the physics; the motor commands of every tick."""
    airframe = stack.airframe
    vehicle = Multirotor(airframe, None)
    ok = PreflightStatus(sensors_healthy=True, q_frd_ned=vehicle.state.q_frd_ned, battery_ok=True)
    assert stack.command(400, (1, 0, 0, 0, 0, 0, 0), 0, ok)[0] == 0
    assert stack.command(22, (0, 0, 0, 0, math.nan, math.nan, math.nan), 0, ok)[0] == 0
    motors, sources = [], set()
    for k in range(round(seconds / DT_S)):
        cmd = stack.update(k * 10_000, vehicle.state, vehicle.on_ground)
        motors.append(np.asarray(cmd).tobytes() + stack.internals.q_sp_frd_ned.tobytes())
        sources.add(stack.internals.source)
        vehicle.step(cmd, DT_S)
    assert -vehicle.state.pos_ned_m[2] > 1.0 and {"takeoff", "hold"} <= sources  # it took off and holds
    return motors


def test_a_flight_with_the_fused_call_is_the_flight_without_it() -> None:
    airframe = load_airframe("default_quad")

    def stack() -> FlightStack:
        params = ParamTable()
        params.set("MPC_THR_HOVER", round(airframe.hover_thrust_norm, 4))
        return FlightStack(airframe, params)

    fused, separate = stack(), stack()
    separate.cascade = None
    assert _fly(fused, 6.0) == _fly(separate, 6.0)

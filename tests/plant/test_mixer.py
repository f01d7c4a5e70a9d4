"""Mixer: PX4 quad X differential signs, collective map, saturation priorities, hover on the real plant.

Expected values are derived here from the airframe file (geometry, k_f, k_m, omega_max) and PX4's
published quad X motor layout (1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW),
not from the mixer.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant.autopilot.mixer import Mixer
from plant.dynamics.airframe import GRAVITY_MPS2, load_airframe, parse_airframe
from plant.dynamics.multirotor import Multirotor, VehicleState

AF = load_airframe("default_quad")

# Sign of each motor's change for a positive torque about body FRD x (roll right), y (nose up), z (yaw
# right): roll right lifts the left side (motors 2, 3), nose up the front (1, 3), yaw right speeds CCW (1, 2).
ROLL_SIGNS = np.array([-1, 1, 1, -1])
PITCH_SIGNS = np.array([1, -1, 1, -1])
YAW_SIGNS = np.array([1, 1, -1, -1])


@pytest.fixture()
def mixer() -> Mixer:
    return Mixer(AF, idle_thrust_frac=0.0)


@pytest.mark.parametrize(
    ("axis", "signs"), [(0, ROLL_SIGNS), (1, PITCH_SIGNS), (2, YAW_SIGNS)], ids=["roll", "pitch", "yaw"]
)
def test_pure_torque_gives_px4_quad_x_differential(mixer: Mixer, axis: int, signs: np.ndarray) -> None:
    torque = np.zeros(3)
    torque[axis] = 0.2
    out = mixer.mix(0.5, torque)
    np.testing.assert_array_equal(np.sign(out.rotor_thrust_frac - 0.5), signs)
    assert not out.saturated
    # The collective is untouched by a pure torque.
    assert np.mean(out.rotor_thrust_frac) == pytest.approx(0.5, abs=1e-12)


def test_torque_scale_matches_geometry(mixer: Mixer) -> None:
    """PX4 normalisation: roll/pitch 1.0 = +-1/sqrt(2) per rotor, yaw 1.0 = +-1 per rotor."""
    rotor_max_n = AF.thrust_coeff_n_per_radps2 * AF.rotor_speed_max_radps**2
    lever_m = abs(AF.rotors[0].position_frd_m[0])  # x = y offset of every rotor of the file's quad X
    assert np.allclose(np.abs(AF.rotor_positions_frd_m[:, :2]), lever_m)
    roll_nm = 4 * lever_m * rotor_max_n / math.sqrt(2.0)
    yaw_nm = 4 * AF.torque_coeff_nm_per_radps2 / AF.thrust_coeff_n_per_radps2 * rotor_max_n
    np.testing.assert_allclose(mixer.torque_scale_nm, [roll_nm, roll_nm, yaw_nm], rtol=1e-9)
    # And what a request really produces through the plant's own allocation matrix.
    request = np.array([0.1, -0.15, 0.2])
    out = mixer.mix(0.5, request)
    wrench = AF.allocation_matrix() @ (out.rotor_thrust_frac * rotor_max_n)  # [T, Mx, My, Mz]
    np.testing.assert_allclose(wrench[1:], request * [roll_nm, roll_nm, yaw_nm], rtol=1e-9, atol=1e-12)
    assert wrench[0] == pytest.approx(0.5 * AF.max_thrust_n, rel=1e-12)


@pytest.mark.parametrize("thrust", [0.0, 0.1, 0.605, 0.9, 1.0])
def test_collective_only_gives_equal_commands(mixer: Mixer, thrust: float) -> None:
    out = mixer.mix(thrust, np.zeros(3))
    np.testing.assert_allclose(out.rotor_thrust_frac, thrust, atol=1e-12)
    # Rotor thrust ~ speed^2 and speed = u * omega_max, so u = sqrt(f).
    np.testing.assert_allclose(out.motor_cmd, math.sqrt(thrust), atol=1e-12)
    assert not out.saturated


def test_idle_floor_is_kept() -> None:
    m = Mixer(AF, idle_thrust_frac=0.05)
    out = m.mix(0.0, np.zeros(3))
    np.testing.assert_allclose(out.rotor_thrust_frac, 0.05)
    assert out.saturated  # less thrust than idle was asked for
    default = Mixer(AF)  # None: the airframe's idle speed
    expected = (AF.rotor_speed_min_radps / AF.rotor_speed_max_radps) ** 2
    assert default.idle_thrust_frac == pytest.approx(expected)


def test_saturation_at_high_thrust_keeps_roll_and_lowers_collective(mixer: Mixer) -> None:
    out = mixer.mix(0.95, np.array([0.4, 0.0, 0.0]))
    assert out.saturated
    assert np.all(out.rotor_thrust_frac <= 1.0) and np.all(out.rotor_thrust_frac >= 0.0)
    assert out.torque_achieved_norm_frd[0] == pytest.approx(0.4, abs=1e-9)
    assert out.thrust_achieved_norm < 0.95


def test_saturation_at_low_thrust_keeps_pitch_and_raises_collective(mixer: Mixer) -> None:
    out = mixer.mix(0.05, np.array([0.0, -0.3, 0.0]))
    assert np.all(out.rotor_thrust_frac >= 0.0)
    assert out.torque_achieved_norm_frd[1] == pytest.approx(-0.3, abs=1e-9)
    assert out.thrust_achieved_norm > 0.05


def test_yaw_gives_way_to_roll_and_pitch(mixer: Mixer) -> None:
    request = np.array([0.3, 0.2, 1.0])
    out = mixer.mix(0.6, request)
    np.testing.assert_allclose(out.torque_achieved_norm_frd[:2], request[:2], atol=1e-9)
    assert 0.0 < out.torque_achieved_norm_frd[2] < 1.0
    assert out.sat_positive_frd.tolist() == [False, False, True]
    assert out.saturated


def test_roll_pitch_too_large_for_the_range_is_scaled_not_clipped(mixer: Mixer) -> None:
    request = np.array([1.0, 1.0, 0.0])  # spread 2 * 1.414 > 1: cannot be produced
    out = mixer.mix(0.5, request)
    ach = out.torque_achieved_norm_frd
    assert ach[0] == pytest.approx(ach[1])  # direction of the roll/pitch request kept
    assert 0.0 < ach[0] < 1.0
    assert out.sat_positive_frd[:2].all()


@settings(max_examples=200, deadline=None)
@given(
    thrust=st.floats(-0.5, 1.5),
    torque=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
    idle=st.floats(0.0, 0.2),
)
def test_outputs_always_within_range(thrust: float, torque: list[float], idle: float) -> None:
    m = Mixer(AF, idle_thrust_frac=idle)
    out = m.mix(thrust, np.array(torque))
    assert np.all(np.isfinite(out.motor_cmd))
    assert np.all(out.rotor_thrust_frac >= idle - 1e-12) and np.all(out.rotor_thrust_frac <= 1.0 + 1e-12)
    assert np.all(out.motor_cmd >= 0.0) and np.all(out.motor_cmd <= 1.0)
    # Roll/pitch are kept exactly whenever their differential alone fits the output range.
    rp_frac = np.abs(ROLL_SIGNS * torque[0] + PITCH_SIGNS * torque[1]) / math.sqrt(2.0)
    if 2 * rp_frac.max() <= (1.0 - idle) - 1e-9:
        np.testing.assert_allclose(out.torque_achieved_norm_frd[:2], torque[:2], atol=1e-9)


def test_non_finite_input_is_a_clear_error(mixer: Mixer) -> None:
    with pytest.raises(ValueError, match="torque_norm_frd"):
        mixer.mix(0.5, np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="thrust_norm"):
        mixer.mix(float("inf"), np.zeros(3))


def test_airframe_without_yaw_authority_is_rejected() -> None:
    data = AF.model_dump()
    data["torque_coeff_nm_per_radps2"] = 0.0
    with pytest.raises(ValueError, match=r"airframe\.rotors"):
        Mixer(parse_airframe(data))


def test_hover_thrust_hovers_the_real_multirotor() -> None:
    """thrust_norm = m g / max_thrust_n through the mixer holds the real vehicle still in the air."""
    out = Mixer(AF).mix(AF.hover_thrust_norm, np.zeros(3))
    vehicle = Multirotor(AF, pos_ned_m=(0.0, 0.0, -10.0))
    vehicle.set_state(
        VehicleState(
            np.array([0.0, 0.0, -10.0]),
            np.zeros(3),
            np.array([1.0, 0.0, 0.0, 0.0]),
            np.zeros(3),
            out.motor_cmd * AF.rotor_speed_max_radps,  # the plant's rotor speed setpoint for these commands
        )
    )
    vehicle.step(out.motor_cmd, 2.0)
    state = vehicle.state
    assert abs(state.pos_ned_m[2] + 10.0) < 0.01
    assert np.all(np.abs(state.vel_ned_mps) < 0.01)
    assert np.sum(vehicle.rotor_thrust_n) == pytest.approx(AF.mass_kg * GRAVITY_MPS2, rel=1e-3)

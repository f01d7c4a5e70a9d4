"""The one state layout module: sizes, names and slices, and that the EKF, eq. 1 and the MPCs really use them."""

from __future__ import annotations

from dataclasses import fields

import casadi as ca
import numpy as np
import pytest

from companion.control.linear_model import HoverLinearModel
from companion.control.nmpc_model import PredictionModel, stage_expr
from companion.estimation.ekf import DisturbanceEKF, _kernels
from companion.model import symbolic
from companion.model.state_layout import (
    EKF_STATE,
    MODEL_INPUT,
    MODEL_STATE,
    MPC_INPUT,
    MPC_STATE,
    StateLayout,
    VectorLayout,
)
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel, dynamics_enu

LAYOUTS = {"ekf": EKF_STATE, "model": MODEL_STATE, "mpc": MPC_STATE, "model_input": MODEL_INPUT,
           "mpc_input": MPC_INPUT}


def _model() -> VehicleModel:
    """Unequal axes, so a swapped index cannot pass."""
    return VehicleModel.model_validate({
        "name": "layout_quad", "mass_kg": 1.5, "hover_thrust": 0.55, "drag_lin_n_per_mps": (0.3, 0.35, 0.5),
        "roll": {"tau_s": 0.12, "gain": 0.95}, "pitch": {"tau_s": 0.14, "gain": 1.02},
        "yaw": {"tau_s": 0.4, "gain": 0.9}, "limits": {"max_thrust_n": 30.0},
    })


def test_sizes_and_names() -> None:
    assert (EKF_STATE.size, MODEL_STATE.size, MPC_STATE.size) == (12, 9, 8)
    assert (MODEL_INPUT.size, MPC_INPUT.size) == (4, 3)
    # the run log's covariance names (analysis and old logs read them)
    assert EKF_STATE.names == ("px", "py", "pz", "vx", "vy", "vz", "roll", "pitch", "yaw", "dx", "dy", "dz")
    assert MODEL_INPUT.names == ("roll_cmd", "pitch_cmd", "yaw_cmd", "thrust_n")
    assert MPC_INPUT.names == ("roll_cmd", "pitch_cmd", "thrust_n")
    for layout in LAYOUTS.values():
        assert len(set(layout.names)) == layout.size


def test_the_layouts_share_their_first_blocks() -> None:
    assert EKF_STATE.names[EKF_STATE.model] == MODEL_STATE.names
    assert MODEL_STATE.names[: MPC_STATE.size] == MPC_STATE.names
    for name in ("pos", "vel", "pos_vel", "tilt", "roll", "pitch"):
        assert getattr(EKF_STATE, name) == getattr(MODEL_STATE, name) == getattr(MPC_STATE, name), name
    assert EKF_STATE.att == MODEL_STATE.att and EKF_STATE.yaw == MODEL_STATE.yaw
    assert MPC_STATE.att == MPC_STATE.tilt  # no yaw in the MPCs' state
    assert MODEL_INPUT.att_cmd.start == MPC_INPUT.att_cmd.start and MODEL_INPUT.yaw_cmd == MPC_INPUT.att_cmd.stop


@pytest.mark.parametrize("layout", LAYOUTS.values(), ids=LAYOUTS.keys())
def test_slices_and_indices_name_what_they_say(layout: VectorLayout) -> None:
    expect = {"pos": ("px", "py", "pz"), "vel": ("vx", "vy", "vz"), "pos_vel": ("px", "py", "pz", "vx", "vy", "vz"),
              "tilt": ("roll", "pitch"), "dist": ("dx", "dy", "dz"), "model": MODEL_STATE.names,
              "att_cmd": ("roll_cmd", "pitch_cmd", "yaw_cmd")[: layout.size - 1],
              "roll": "roll", "pitch": "pitch", "yaw": "yaw", "yaw_cmd": "yaw_cmd", "thrust": "thrust_n"}
    expect["att"] = ("roll", "pitch", "yaw")[: 3 if hasattr(layout, "yaw") else 2]
    for f in fields(layout):
        value = getattr(layout, f.name)
        if f.name != "names":
            assert layout.names[value] == expect[f.name], f.name
    for i, name in enumerate(layout.names):
        assert layout.index(name) == i


def test_blocks_tile_the_state() -> None:
    for layout, blocks in ((EKF_STATE, ("pos", "vel", "att", "dist")), (MODEL_STATE, ("pos", "vel", "att")),
                           (MPC_STATE, ("pos", "vel", "att"))):
        covered = [i for b in blocks for i in range(layout.size)[getattr(layout, b)]]
        assert covered == list(range(layout.size))


def test_a_slice_outside_the_vector_is_refused() -> None:
    with pytest.raises(ValueError, match="pos"):
        StateLayout(names=("a", "b"), pos=slice(0, 3), vel=slice(0, 1), pos_vel=slice(0, 1), att=slice(0, 1),
                    tilt=slice(0, 1), roll=0, pitch=1)
    with pytest.raises(ValueError, match="pitch"):
        StateLayout(names=("a", "b"), pos=slice(0, 1), vel=slice(0, 1), pos_vel=slice(0, 1), att=slice(0, 1),
                    tilt=slice(0, 1), roll=0, pitch=2)


def test_the_ekf_state_vector_is_in_this_layout() -> None:
    ekf = DisturbanceEKF(_model())
    pos, vel, att, dist = [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [0.1, 0.2, 0.3], [7.0, 8.0, 9.0]
    ekf.initialize(0.0, np.array(pos), np.array(vel), np.array(att), np.array(dist))
    x = ekf.state_vector()
    assert x.shape == (EKF_STATE.size,) and ekf.P.shape == (EKF_STATE.size, EKF_STATE.size)
    np.testing.assert_array_equal(x[EKF_STATE.pos], pos)
    np.testing.assert_array_equal(x[EKF_STATE.vel], vel)
    np.testing.assert_array_equal(x[EKF_STATE.att], att)
    np.testing.assert_array_equal(x[EKF_STATE.dist], dist)
    assert x[EKF_STATE.yaw] == 0.3
    est = ekf.predicted(0.0)
    np.testing.assert_array_equal(est.x[EKF_STATE.model], x[:9])
    predict = _kernels(_model())["ekf_predict"]
    assert predict.size_in(0) == (EKF_STATE.size, 1) and predict.size_in(2) == (MODEL_INPUT.size, 1)


def test_eq1_is_in_this_layout() -> None:
    model = _model()
    x = np.array([1.0, 2.0, 3.0, 0.4, -0.5, 0.6, 0.05, -0.04, 0.7])
    u = np.array([0.1, -0.1, 0.9, 16.0])
    d = np.array([0.2, -0.3, 0.1])
    f = symbolic.symbolic_dynamics(model)
    assert f.size_in(0) == (MODEL_STATE.size, 1) and f.size_in(1) == (MODEL_INPUT.size, 1)
    x_dot = np.asarray(f(x, u, d)).ravel()
    np.testing.assert_array_equal(x_dot[MODEL_STATE.pos], x[MODEL_STATE.vel])  # p_dot = v
    gain, tau = model.gain, model.tau_s
    np.testing.assert_allclose(x_dot[MODEL_STATE.att], (gain * u[MODEL_INPUT.att_cmd] - x[MODEL_STATE.att]) / tau)
    np.testing.assert_allclose(dynamics_enu(model, x, u[MODEL_INPUT.att_cmd], u[MODEL_INPUT.thrust], d), x_dot,
                               atol=1e-12)


def test_the_mpc_prediction_is_eq1_restricted_to_its_layout() -> None:
    model = _model()
    pred = PredictionModel(model, 0.05, 3, compiled=False)
    xi = np.array([1.0, 2.0, 3.0, 0.4, -0.5, 0.6, 0.05, -0.04])
    u = np.array([0.1, -0.1, 15.0])
    d, yaw = np.array([0.2, -0.3, 0.1]), 0.7
    assert pred.stage_symbolic.size_in(0) == (MPC_STATE.size, 1)
    assert pred.stage_symbolic.size_in(1) == (MPC_INPUT.size, 1)
    x9 = np.zeros(MODEL_STATE.size)
    x9[: MPC_STATE.size], x9[MODEL_STATE.yaw] = xi, yaw
    u4 = np.zeros(MODEL_INPUT.size)
    u4[MPC_INPUT.att_cmd] = u[MPC_INPUT.att_cmd]
    u4[MODEL_INPUT.yaw_cmd], u4[MODEL_INPUT.thrust] = yaw / model.yaw.gain, u[MPC_INPUT.thrust]
    full = np.asarray(symbolic.rk4_step(model, 0.05)(x9, u4, d)).ravel()
    np.testing.assert_allclose(pred.step(xi, u, d, yaw), full[: MPC_STATE.size], atol=1e-12)
    assert full[MODEL_STATE.yaw] == pytest.approx(yaw, abs=1e-12)  # the yaw stays where the MPC holds it
    sym = stage_expr(model, ca.SX.sym("xi", MPC_STATE.size), ca.SX.sym("u", MPC_INPUT.size), ca.SX.sym("d", 3),
                     ca.SX.sym("yaw"), 0.05, 1)
    assert sym.shape == (MPC_STATE.size, 1)


def test_the_hover_model_is_in_this_layout() -> None:
    model = _model()
    lin = HoverLinearModel.build(model, 0.05)
    x, u = MPC_STATE, MPC_INPUT
    np.testing.assert_array_equal(lin.a_c[x.pos, x.vel], np.eye(3))
    assert lin.a_c[x.vel.start, x.pitch] == GRAVITY_MPS2 and lin.a_c[x.vel.start + 1, x.roll] == -GRAVITY_MPS2
    assert lin.b_c[x.vel.stop - 1, u.thrust] == 1.0 / model.mass_kg
    assert lin.b_c[x.roll, u.att_cmd.start] == model.roll.gain / model.roll.tau_s
    assert lin.b_c[x.pitch, u.att_cmd.start + 1] == model.pitch.gain / model.pitch.tau_s
    np.testing.assert_array_equal(lin.bd_c[x.vel], np.eye(3) / model.mass_kg)
    xi, u_h = lin.hover_state_input(np.array([1.0, 2.0, 3.0]), np.zeros(3))
    assert xi.shape == (x.size,) and u_h.shape == (u.size,)
    np.testing.assert_array_equal(xi[x.pos], [1.0, 2.0, 3.0])

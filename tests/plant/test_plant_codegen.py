"""Compiled autopilot laws: native code and CasADi's VM compute the same numbers; cache keys; the fallback;
quaternion helpers written once for numbers and symbols."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightcore import codegen
from flightcore.frames import wxyz_from_euler_zyx
from plant.autopilot import attitude_control, mixer, position_control, quat
from plant.autopilot.attitude_control import ATTITUDE_DEFAULTS, AttitudeController
from plant.autopilot.mixer import Mixer
from plant.autopilot.position_control import POSITION_DEFAULTS, PositionController
from plant.dynamics.airframe import load_airframe

AF = load_airframe("default_quad")


def _random_inputs(fun: ca.Function, rng: np.random.Generator) -> list[np.ndarray]:
    return [rng.normal(size=fun.nnz_in(i)) for i in range(fun.n_in())]


def _attitude_inputs(rng: np.random.Generator) -> list[np.ndarray]:
    """Attitude step inputs: unit quaternions, flags 0/1, dt > 0, and now and then a NaN or inf anywhere."""
    ctl = AttitudeController(ATTITUDE_DEFAULTS, AF)
    u = np.concatenate([
        wxyz_from_euler_zyx(*rng.uniform(-math.pi, math.pi, 3)), wxyz_from_euler_zyx(*rng.uniform(-1, 1, 3)),
        rng.normal(size=3), 5.0 * rng.normal(size=3), [rng.uniform(0, 1), 0.01, rng.integers(2), rng.integers(2)],
    ])
    if rng.random() < 0.3:
        u[rng.integers(len(u) - 2)] = rng.choice([np.nan, np.inf, -np.inf])
    state = np.concatenate([0.1 * rng.normal(size=9), rng.integers(2, size=7), [0.6]])
    return [u, state, ctl._p.copy(), ctl.mixer.params_vector.copy()]


def _position_inputs(rng: np.random.Generator) -> list[np.ndarray]:
    """Position step inputs; setpoint axes NaN ("not set") and now and then a NaN or inf anywhere."""
    pc = PositionController(POSITION_DEFAULTS)
    u = np.concatenate([
        3.0 * rng.normal(size=3), rng.normal(size=3), 3.0 * rng.normal(size=3), rng.normal(size=3),
        [rng.uniform(-3, 3), rng.uniform(-3, 3), 0.01, rng.integers(2), 3.0],
    ])
    u[:6][rng.random(6) < 0.3] = np.nan
    if rng.random() < 0.2:
        u[rng.integers(15)] = rng.choice([np.nan, np.inf, -np.inf])
    state = np.concatenate([0.5 * rng.normal(size=9), [rng.integers(2)], rng.normal(size=9)])
    return [u, state, pc._p.copy()]


def _mixer_inputs(rng: np.random.Generator) -> list[np.ndarray]:
    m = Mixer(AF, idle_thrust_frac=float(rng.uniform(0.0, 0.2)))
    return [np.concatenate([rng.normal(size=3) * rng.choice([0.1, 2.0]), [rng.uniform(-0.2, 1.2)]]),
            m.params_vector.copy()]


def _outputs(fun: ca.Function, args: list[np.ndarray]) -> tuple:
    out = fun(*args)
    return out if isinstance(out, tuple) else (out,)


@pytest.mark.parametrize(
    ("compiled", "build", "inputs"),
    [
        (lambda: attitude_control.step_function(4), lambda: attitude_control.build_step_function(4), _attitude_inputs),
        (lambda: mixer.mix_function(4), lambda: mixer.build_mix_function(4), _mixer_inputs),
        (position_control.step_function, position_control.build_step_function, _position_inputs),
    ],
    ids=["attitude", "mixer", "position"],
)
def test_native_code_and_virtual_machine_agree(compiled, build, inputs) -> None:
    fun = compiled()
    if not codegen.is_compiled(fun):
        pytest.skip("no C compiler here: only the CasADi VM backend exists")
    vm = build()
    assert not codegen.is_compiled(vm)
    rng = np.random.default_rng(4)
    for _ in range(300):
        args = inputs(rng)
        for a, b in zip(_outputs(fun, args), _outputs(vm, args), strict=True):
            assert np.all(np.isfinite(np.asarray(a)))  # whatever came in, nothing non-finite goes out
            # No fused multiply-add, no fast-math: the C code is IEEE arithmetic in the VM's order.
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_cache_key_follows_the_sources_and_the_shape(tmp_path) -> None:
    src = tmp_path / "law.py"
    src.write_text("x = 1\n")
    key = codegen.code_key([src], "n4")
    assert codegen.code_key([src], "n4") == key
    assert codegen.code_key([src], "n6") != key
    assert codegen.code_key([src], "n4", cflags=("-O2",)) != key
    src.write_text("x = 2\n")
    assert codegen.code_key([src], "n4") != key


def test_virtual_machine_fallback_flies_the_same(monkeypatch) -> None:
    """MPCFLIGHT_NO_CODEGEN=1: every law runs in CasADi's VM, with the numbers of the compiled code."""
    compiled = AttitudeController(ATTITUDE_DEFAULTS, AF)
    monkeypatch.setenv("MPCFLIGHT_NO_CODEGEN", "1")
    monkeypatch.setattr(codegen, "_FUNCTIONS", {})
    assert not codegen.is_compiled(attitude_control.step_function(4))
    assert not codegen.is_compiled(position_control.step_function())
    vm = AttitudeController(ATTITUDE_DEFAULTS, AF)
    rng = np.random.default_rng(5)
    for _ in range(50):
        q, q_sp = wxyz_from_euler_zyx(*rng.uniform(-1, 1, 3)), wxyz_from_euler_zyx(*rng.uniform(-1, 1, 3))
        omega, thrust = rng.normal(size=3), float(rng.uniform(0.2, 0.9))
        a, b = compiled.update(q_sp, thrust, q, omega, 0.01), vm.update(q_sp, thrust, q, omega, 0.01)
        np.testing.assert_allclose(a.motor_cmd, b.motor_cmd, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(compiled.rate_int, vm.rate_int, rtol=1e-12, atol=1e-12)


def test_bound_checks_the_arrays_it_is_given() -> None:
    x = ca.SX.sym("x", 3)
    fun = ca.Function("twice", [x], [2 * x])
    with pytest.raises(ValueError, match="twice input 0"):
        codegen.Bound(fun, [np.zeros(4)])
    with pytest.raises(ValueError, match="twice output 0"):
        codegen.Bound(fun, None, [np.zeros(3, dtype=np.float32)])
    arg = np.array([1.0, -2.0, 3.0])
    bound = codegen.Bound(fun, [arg])
    bound.eval()
    np.testing.assert_array_equal(bound.res[0], [2.0, -4.0, 6.0])
    arg[:] = [0.5, 0.0, 1.0]  # the binding reads the caller's array in place
    bound.eval()
    np.testing.assert_array_equal(bound.res[0], [1.0, 0.0, 2.0])


_angles = st.floats(-math.pi, math.pi)


@settings(max_examples=60, deadline=None)
@given(a=st.tuples(_angles, _angles, _angles), b=st.tuples(_angles, _angles, _angles))
def test_quaternion_helpers_numbers_and_symbols_agree(a: tuple, b: tuple) -> None:
    """The same helper builds the compiled law's graph and computes the numbers the tests check."""
    qa, qb = wxyz_from_euler_zyx(*a), wxyz_from_euler_zyx(*b)
    p, q = ca.SX.sym("p", 4), ca.SX.sym("q", 4)
    tilt, opposite = quat.tilt_between(quat.body_z(p), quat.body_z(q))
    m = ca.SX.sym("m", 3, 3)
    sym = ca.Function("h", [p, q, m], [quat.mul(p, q), tilt, opposite, quat.yaw_rad(p), quat.from_matrix(m)])
    r = np.column_stack([quat.body_z(qa), quat.cross(quat.body_z(qb), quat.body_z(qa)), quat.body_z(qb)])
    r, _ = np.linalg.qr(r)  # any rotation matrix (up to a reflection, fixed below)
    r *= np.sign(np.linalg.det(r))
    out = [np.asarray(o).ravel() for o in sym(qa, qb, r)]
    num_tilt, num_opposite = quat.tilt_between(quat.body_z(qa), quat.body_z(qb))
    np.testing.assert_allclose(out[0], quat.mul(qa, qb), atol=1e-15)
    assert bool(out[2][0]) == bool(num_opposite)
    if not num_opposite:
        np.testing.assert_allclose(out[1], num_tilt, atol=1e-15)
    assert out[3][0] == pytest.approx(quat.yaw_rad(qa), abs=1e-15)
    np.testing.assert_allclose(out[4], quat.from_matrix(r), atol=1e-15)


def test_probe_of_the_attitude_law_changes_no_state() -> None:
    """attitude_rate_setpoint evaluates the compiled law on a separate binding: the loop state is untouched."""
    a, b = AttitudeController(ATTITUDE_DEFAULTS, AF), AttitudeController(ATTITUDE_DEFAULTS, AF)
    q_sp, q = wxyz_from_euler_zyx(0.3, -0.2, 0.5), wxyz_from_euler_zyx(0.0, 0.1, 0.0)
    omega = np.array([0.2, -0.1, 0.05])
    for k in range(20):
        if k % 3 == 0:
            a.attitude_rate_setpoint(wxyz_from_euler_zyx(1.0, 1.0, 1.0), q)
        out_a, out_b = a.update(q_sp, 0.6, q, omega, 0.01), b.update(q_sp, 0.6, q, omega, 0.01)
        np.testing.assert_array_equal(out_a.motor_cmd, out_b.motor_cmd)
        np.testing.assert_array_equal(a.rate_int, b.rate_int)
    np.testing.assert_array_equal(a.attitude_rate_setpoint(q_sp, q), out_a.rate_sp_frd_radps)

"""The CasADi form of eq. 1 against the numeric model it must equal, and its discrete step and Jacobians."""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from companion.model import symbolic
from companion.model.state_layout import MODEL_INPUT, MODEL_STATE
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel, dynamics_enu


def _quad(**overrides: object) -> VehicleModel:
    data: dict = {
        "name": "test_quad",
        "mass_kg": 1.55,
        "hover_thrust": 0.6,
        "roll": {"tau_s": 0.12, "gain": 1.0},
        "pitch": {"tau_s": 0.12, "gain": 1.0},
        "yaw": {"tau_s": 0.3, "gain": 1.0},
        "drag_lin_n_per_mps": (0.25, 0.25, 0.3),
        "limits": {"max_thrust_n": 25.0},
    }
    data.update(overrides)
    return VehicleModel.model_validate(data)


# A model with unequal gains and time constants, so a swapped axis cannot pass.
ODD = _quad(
    roll={"tau_s": 0.11, "gain": 0.93},
    pitch={"tau_s": 0.14, "gain": 1.07},
    yaw={"tau_s": 0.35, "gain": 0.98},
    drag_lin_n_per_mps=(0.21, 0.27, 0.33),
)


def _random_cases(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(n):
        att = np.concatenate([rng.uniform(-0.6, 0.6, 2), [rng.uniform(-7, 7)]])
        x = np.concatenate([rng.uniform(-5, 5, 3), rng.uniform(-4, 4, 3), att])
        u = np.concatenate([rng.uniform(-0.5, 0.5, 2), [rng.uniform(-7, 7)], [rng.uniform(0.0, 25.0)]])
        d = rng.uniform(-2, 2, 3)
        cases.append((x, u, d))
    return cases


def _numeric(model: VehicleModel, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
    return dynamics_enu(model, x, u[:3], float(u[3]), d)


@pytest.mark.parametrize("model", [_quad(), ODD], ids=["default", "unequal_axes"])
def test_symbolic_dynamics_equals_dynamics_enu(model: VehicleModel) -> None:
    f = symbolic.symbolic_dynamics(model)
    for x, u, d in _random_cases(200, seed=1):
        got = np.asarray(f(x, u, d)).ravel()
        np.testing.assert_allclose(got, _numeric(model, x, u, d), rtol=1e-12, atol=1e-12)


def test_hover_is_an_equilibrium_and_pitch_pushes_east() -> None:
    model = _quad()
    f = symbolic.symbolic_dynamics(model)
    hover_u = np.array([0.0, 0.0, 0.0, model.mass_kg * GRAVITY_MPS2])
    x = np.zeros(9)
    np.testing.assert_allclose(np.asarray(f(x, hover_u, np.zeros(3))).ravel(), 0.0, atol=1e-12)
    x_pitched = x.copy()
    x_pitched[7] = 0.1
    acc = np.asarray(f(x_pitched, hover_u, np.zeros(3))).ravel()[3:6]
    assert acc[0] == pytest.approx(GRAVITY_MPS2 * np.sin(0.1), rel=1e-9)  # T sin(theta) / m, T = m g
    # A disturbance force of m * 1 m/s^2 north gives exactly 1 m/s^2 north.
    acc_d = np.asarray(f(x, hover_u, np.array([0.0, model.mass_kg, 0.0]))).ravel()[3:6]
    np.testing.assert_allclose(acc_d, [0.0, 1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("dt_s", [0.02, 0.05])
def test_rk4_step_matches_solve_ivp(dt_s: float) -> None:
    """Close to a tight reference solution, and converging at RK4's 4th order (4 substeps: ~4^4 smaller)."""
    model = ODD
    step = symbolic.rk4_step(model, dt_s)
    step4 = symbolic.rk4_step(model, dt_s, substeps=4)
    err1, err4 = 0.0, 0.0
    for x, u, d in _random_cases(20, seed=2):
        sol = solve_ivp(
            lambda _t, s, u=u, d=d: _numeric(model, s, u, d), (0.0, dt_s), x, method="DOP853", rtol=1e-13, atol=1e-13
        )
        exact = sol.y[:, -1]
        err1 = max(err1, np.max(np.abs(np.asarray(step(x, u, d)).ravel() - exact)))
        err4 = max(err4, np.max(np.abs(np.asarray(step4(x, u, d)).ravel() - exact)))
    assert err1 < 1e-3  # a gross mismatch (wrong sign, axis, gain) would be O(dt) = 1e-2 and more
    assert err4 < err1 / 100.0


def test_variable_dt_step_equals_fixed_step() -> None:
    model = ODD
    var = symbolic.rk4_step_variable_dt(model)
    for dt_s in (0.003, 0.025):
        fixed = symbolic.rk4_step(model, dt_s)
        for x, u, d in _random_cases(10, seed=3):
            np.testing.assert_allclose(
                np.asarray(var(x, u, d, dt_s)).ravel(), np.asarray(fixed(x, u, d)).ravel(), rtol=0, atol=1e-13
            )


def _central_diff(fun: Callable[[np.ndarray], np.ndarray], z: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for i in range(z.size):
        dz = np.zeros_like(z)
        dz[i] = eps
        cols.append((fun(z + dz) - fun(z - dz)) / (2 * eps))
    return np.column_stack(cols)


def test_continuous_jacobians_match_finite_differences_of_dynamics_enu() -> None:
    model = ODD
    jac = symbolic.dynamics_jacobians(model)
    for x, u, d in _random_cases(10, seed=4):
        a, b, e = (np.asarray(m) for m in jac(x, u, d))
        np.testing.assert_allclose(a, _central_diff(lambda z, u=u, d=d: _numeric(model, z, u, d), x), atol=1e-6)
        np.testing.assert_allclose(b, _central_diff(lambda z, x=x, d=d: _numeric(model, x, z, d), u), atol=1e-6)
        np.testing.assert_allclose(e, _central_diff(lambda z, x=x, u=u: _numeric(model, x, u, z), d), atol=1e-6)


@pytest.mark.parametrize("fixed_dt", [True, False])
def test_discrete_jacobians_match_finite_differences_of_the_step(fixed_dt: bool) -> None:
    model = ODD
    dt_s = 0.02
    jac = symbolic.rk4_jacobians(model, dt_s if fixed_dt else None)
    step = symbolic.rk4_step(model, dt_s)
    extra = () if fixed_dt else (dt_s,)

    def stepped(x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        return np.asarray(step(x, u, d)).ravel()

    for x, u, d in _random_cases(8, seed=5):
        x_next, a, b, e = (np.asarray(m) for m in jac(x, u, d, *extra))
        np.testing.assert_allclose(x_next.ravel(), stepped(x, u, d), atol=1e-13)
        np.testing.assert_allclose(a, _central_diff(lambda z, u=u, d=d: stepped(z, u, d), x), atol=1e-6)
        np.testing.assert_allclose(b, _central_diff(lambda z, x=x, d=d: stepped(x, z, d), u), atol=1e-6)
        np.testing.assert_allclose(e, _central_diff(lambda z, x=x, u=u: stepped(x, u, z), d), atol=1e-6)


def test_numeric_function_equals_casadi_call_and_checks_arguments() -> None:
    model = ODD
    fn = symbolic.dense(symbolic.rk4_jacobians(model, None))
    fast = symbolic.NumericFunction(fn)
    for x, u, d in _random_cases(10, seed=6):
        outs = fast(x, u, d, 0.01)
        for got, ref in zip(outs, fn(x, u, d, 0.01), strict=True):
            np.testing.assert_allclose(got.reshape(ref.shape), ref.full(), rtol=0, atol=0)
        assert outs[1].shape == (9, 9) and outs[0].shape == (9,)
    with pytest.raises(ValueError, match="x needs 9 values"):
        fast(np.zeros(8), np.zeros(4), np.zeros(3), 0.01)
    with pytest.raises(ValueError, match="takes 4 arguments"):
        fast(np.zeros(9), np.zeros(4), np.zeros(3))
    sparse = symbolic.rk4_jacobians(model, 0.01)  # B has structural zeros
    with pytest.raises(ValueError, match="must be dense"):
        symbolic.NumericFunction(sparse)


def test_expressions_compose_into_larger_graphs() -> None:
    """The NMPC builds its own graphs from these pieces; a two-step rollout must equal two steps."""
    model = _quad()
    x = ca.SX.sym("x", MODEL_STATE.size)
    u = ca.SX.sym("u", MODEL_INPUT.size)
    d = ca.SX.sym("d", symbolic.DIST_DIM)
    two = symbolic.rk4_expr(model, symbolic.rk4_expr(model, x, u, d, 0.02), u, d, 0.02)
    rollout = ca.Function("two", [x, u, d], [two])
    step = symbolic.rk4_step(model, 0.02)
    for x0, u0, d0 in _random_cases(5, seed=7):
        np.testing.assert_allclose(
            np.asarray(rollout(x0, u0, d0)).ravel(), np.asarray(step(step(x0, u0, d0), u0, d0)).ravel(), atol=1e-12
        )


@pytest.mark.parametrize("bad", [0.0, -0.01, float("nan"), float("inf")])
def test_bad_step_length_is_a_clear_error(bad: float) -> None:
    with pytest.raises(ValueError, match="dt_s"):
        symbolic.rk4_step(_quad(), bad)
    with pytest.raises(ValueError, match="substeps"):
        symbolic.rk4_step(_quad(), 0.01, substeps=0)

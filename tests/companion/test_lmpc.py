"""The linear MPC (eq. 3-9): model, discretisation, both QP forms, closed-loop tracking, limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from companion.control.closed_loop import fly, lissajous, window
from companion.control.commands import command_from_plan_input
from companion.control.linear_model import HoverLinearModel, continuous_hover_model, dare_terminal
from companion.control.lmpc import DEFAULT_FORMULATION, LinearMpc
from companion.control.types import MpcConfig, MpcWeights, QpSettings, ReferenceWindow
from companion.control.yaw import hf_from_world, world_from_hf
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel, dynamics_enu
from flightcore.frames import matrix_from_euler_zyx

DT = 1.0 / 40.0
# the paper's Lissajous (2): a_max ~ 0.37 m/s^2, v_max ~ 0.74 m/s (checked below)
LISSAJOUS = lissajous(amp_m=(1.4, 0.25, 0.1), omega_radps=(0.5, 1.0, 0.5), center_m=(0.0, 0.0, 1.5))
TIGHT = QpSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=200_000, polish=True, alpha=1.6, rho=0.1)


def make_model(mass_kg: float = 1.55, drag: tuple[float, float, float] = (0.25, 0.25, 0.3)) -> VehicleModel:
    return VehicleModel(
        name="test_quad",
        mass_kg=mass_kg,
        hover_thrust=0.6,
        roll={"tau_s": 0.12, "gain": 1.0},
        pitch={"tau_s": 0.12, "gain": 1.0},
        yaw={"tau_s": 0.3, "gain": 1.0},
        drag_lin_n_per_mps=drag,
        limits={"max_tilt_rad": 0.6, "max_thrust_n": 25.0},
    )


MODEL = make_model()
# the true vehicle: 10 % heavier, 10 % more drag than the companion believes
TRUTH = make_model(1.55 * 1.1, (0.275, 0.275, 0.33))


def hover_state(pos: tuple[float, float, float] = (0.0, 0.0, 1.5), yaw: float = 0.0) -> np.ndarray:
    return np.array([*pos, 0.0, 0.0, 0.0, 0.0, 0.0, yaw])


# --- model and discretisation -------------------------------------------------------------------------


def test_continuous_model_is_the_jacobian_of_eq1_at_hover() -> None:
    """A_c, B_c equal finite differences of dynamics_enu at hover, with the tilt mapped through eq. 3."""
    a_c, b_c, bd_c = continuous_hover_model(MODEL)
    yaw = 0.9
    m_g = MODEL.mass_kg * GRAVITY_MPS2

    def f(xi: np.ndarray, u: np.ndarray) -> np.ndarray:
        roll, pitch = world_from_hf(xi[6], xi[7], yaw)
        roll_c, pitch_c = world_from_hf(u[0], u[1], yaw)
        # the model's input is the tilted thrust; near hover u[2] is its vertical part
        x = np.array([*xi[:6], roll, pitch, yaw])
        dx = dynamics_enu(MODEL, x, np.array([roll_c, pitch_c, yaw]), u[2], np.zeros(3))
        att_dot_hf = hf_from_world(dx[6], dx[7], yaw)  # yaw is constant here, so eq. 3 commutes with d/dt
        return np.array([*dx[:6], *att_dot_hf])

    xi0, u0, eps = np.zeros(8), np.array([0.0, 0.0, m_g]), 1e-6
    jac_x = np.column_stack([(f(xi0 + eps * e, u0) - f(xi0 - eps * e, u0)) / (2 * eps) for e in np.eye(8)])
    jac_u = np.column_stack([(f(xi0, u0 + eps * e) - f(xi0, u0 - eps * e)) / (2 * eps) for e in np.eye(3)])
    np.testing.assert_allclose(a_c, jac_x, atol=1e-6)
    np.testing.assert_allclose(b_c, jac_u, atol=1e-6)
    np.testing.assert_allclose(f(xi0, u0), 0.0, atol=1e-9)  # hover is an equilibrium
    assert bd_c[3:6] == pytest.approx(np.eye(3) / MODEL.mass_kg)


def test_zoh_matrices_equal_expm_of_the_continuous_model() -> None:
    lin = HoverLinearModel.build(MODEL, DT)
    a_c, b_c, bd_c = continuous_hover_model(MODEL)
    ad, bd_all, *_ = scipy.signal.cont2discrete(
        (a_c, np.hstack([b_c, bd_c]), np.eye(8), np.zeros((8, 6))), DT, method="zoh"
    )
    np.testing.assert_allclose(lin.a, ad, atol=1e-12)
    np.testing.assert_allclose(lin.b, bd_all[:, :3], atol=1e-12)
    np.testing.assert_allclose(lin.bd, bd_all[:, 3:], atol=1e-12)
    # the first-order attitude is exact: a = exp(-dt/tau), b = k (1 - a)
    assert lin.a[6, 6] == pytest.approx(math.exp(-DT / 0.12))
    assert lin.b[6, 0] == pytest.approx(1.0 - math.exp(-DT / 0.12))


def test_dare_terminal_cost_is_the_riccati_fixed_point() -> None:
    lin = HoverLinearModel.build(MODEL, DT)
    w = MpcWeights()
    p = dare_terminal(lin.a, lin.b, w.q_diag, w.r_diag)
    q, r, a, b = np.diag(w.q_diag), np.diag(w.r_diag), lin.a, lin.b
    rhs = q + a.T @ p @ a - a.T @ p @ b @ np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
    np.testing.assert_allclose(p, rhs, rtol=1e-8, atol=1e-8)
    assert np.all(np.linalg.eigvalsh(p) > 0)


# --- the QP -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("offset", [np.array([0.3, -0.2, 0.1]), np.array([6.0, -4.0, 2.0])])
def test_condensed_and_sparse_give_the_same_solution(offset: np.ndarray) -> None:
    """Same QP, two forms (both on OSQP, tight: the forms are compared, not the solvers; tests/test_qp_backends.py
    holds HPIPM to the same answer); the far offset makes the tilt and thrust constraints active."""
    cfg = MpcConfig(horizon_steps=30, qp=TIGHT, max_speed_mps=3.0, qp_solver="osqp")
    x0 = np.array([*(np.array([0.0, 0.0, 1.5]) + offset), 0.4, -0.3, 0.1, 0.05, -0.02, 0.6])
    dist = np.array([0.5, -0.3, 0.4])
    ref = window(LISSAJOUS, 1.0, cfg.dt_s, cfg.horizon_steps)
    outs = [LinearMpc(MODEL, cfg, form).solve(x0, dist, ref) for form in ("condensed", "sparse")]
    for out in outs:
        assert out.status == "solved"
    np.testing.assert_allclose(outs[0].predicted_inputs, outs[1].predicted_inputs, atol=2e-5)
    np.testing.assert_allclose(outs[0].predicted_pos_enu_m, outs[1].predicted_pos_enu_m, atol=2e-5)
    np.testing.assert_allclose(outs[0].att_cmd_rad, outs[1].att_cmd_rad, atol=2e-5)
    if offset[0] > 1.0:  # the far case really is constrained
        tilt = np.hypot(outs[1].predicted_inputs[:, 0], outs[1].predicted_inputs[:, 1])
        assert tilt.max() > 0.5


def test_prediction_follows_the_linear_model() -> None:
    """The predicted positions are the linear model driven by the planned inputs (eq. 6/8, the paper's r)."""
    cfg = MpcConfig(horizon_steps=20, qp=TIGHT, trim_correction=False)
    mpc = LinearMpc(MODEL, cfg)
    x0 = np.array([0.2, 0.1, 1.4, 0.3, 0.0, -0.1, 0.02, 0.01, 0.4])
    dist = np.array([0.2, 0.1, -0.3])
    out = mpc.solve(x0, dist, window(LISSAJOUS, 0.0, cfg.dt_s, cfg.horizon_steps))
    lin = mpc.lin
    roll_hf, pitch_hf = hf_from_world(x0[6], x0[7], x0[8])
    xi = np.array([*x0[:6], roll_hf, pitch_hf])
    for k in range(cfg.horizon_steps):
        xi = lin.a @ xi + lin.b @ out.predicted_inputs[k] + lin.affine_term(dist)
        np.testing.assert_allclose(xi[:3], out.predicted_pos_enu_m[k + 1], atol=1e-6)


# --- closed loop ----------------------------------------------------------------------------------------


def test_lissajous_reference_is_the_papers_lissajous_2() -> None:
    t = np.linspace(0.0, 4.0 * math.pi, 20001)
    _, vel, acc = LISSAJOUS(t)
    assert np.linalg.norm(vel, axis=1).max() == pytest.approx(0.74, abs=0.02)
    assert np.linalg.norm(acc, axis=1).max() == pytest.approx(0.37, abs=0.02)


@pytest.fixture(scope="module")
def lissajous_flights() -> dict[str, object]:
    """40 Hz, N = 70 against a 10 % mass/drag mismatch, a steady wind force and yaw 0.7 rad."""
    runs = {}
    x0 = np.array([*LISSAJOUS(np.array(0.0))[0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.7])
    for name, mode, correction in (("full", "full", True), ("paper", "full", False), ("position", "position", True)):
        mpc = LinearMpc(MODEL, MpcConfig(reference_mode=mode, trim_correction=correction))
        runs[name] = fly(mpc, MODEL, TRUTH, LISSAJOUS, x0, duration_s=18.0, ext_force_enu_n=np.array([0.6, -0.4, 0.2]))
    return runs


@pytest.mark.parametrize("name", ["full", "paper"])
def test_closed_loop_lissajous_tracks_to_a_centimetre(lissajous_flights: dict, name: str) -> None:
    """Both with the trim correction and with the paper's plain eq. 8 term."""
    res = lissajous_flights[name]
    assert all(o.status == "solved" for o in res.outputs)
    assert res.rmse_m(after_s=5.0) < 0.01
    assert res.position_error_m()[res.t_s >= 5.0].max() < 0.02
    assert res.position_error_m()[0] == pytest.approx(0.0)  # started on the reference, so the bound is earned


def test_trim_correction_removes_the_linearisation_error(lissajous_flights: dict) -> None:
    assert lissajous_flights["full"].rmse_m(5.0) < 0.25 * lissajous_flights["paper"].rmse_m(5.0)


def test_full_reference_mode_tracks_better_than_position_only(lissajous_flights: dict) -> None:
    """Why "full" is the default: the position-only reference lags a moving target."""
    assert lissajous_flights["full"].rmse_m(5.0) < 0.5 * lissajous_flights["position"].rmse_m(5.0)


@pytest.mark.parametrize("mode", ["full", "position"])
def test_hover_error_vanishes_under_a_constant_disturbance(mode: str) -> None:
    """No mismatch, a constant 1.2 N wind known to the controller: no steady-state offset."""
    force = np.array([1.2, -0.8, 0.5])
    target = (1.0, -0.5, 2.0)
    mpc = LinearMpc(MODEL, MpcConfig(horizon_steps=40, reference_mode=mode))

    def ref_fn(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        shape = (*np.shape(t), 3)
        return np.broadcast_to(np.array(target), shape), np.zeros(shape), np.zeros(shape)

    res = fly(
        mpc,
        MODEL,
        MODEL,
        ref_fn,
        hover_state((0.0, 0.0, 1.5), yaw=-0.4),
        10.0,
        ext_force_enu_n=force,
        physics_dt_s=0.0025,
    )
    err = res.position_error_m()
    assert err[0] > 1.0
    assert err[-1] < 1e-4
    assert np.linalg.norm(res.vel_enu_mps[-1]) < 1e-4
    # holding against the wind means leaning into it: the steady tilt's horizontal thrust cancels it
    body_z = matrix_from_euler_zyx(*res.att_rad[-1])[:, 2]
    assert body_z[:2] * res.outputs[-1].thrust_n == pytest.approx(-force[:2], abs=0.02)


@pytest.mark.parametrize(("correction", "max_acc"), [(True, 1e-6), (False, None)])
def test_reference_trim_is_an_equilibrium_of_eq1(correction: bool, max_acc: float | None) -> None:
    """The hover trim, sent through eq. 3 and eq. 9, holds eq. 1 still against a 2 N disturbance."""
    cfg = MpcConfig(horizon_steps=10, trim_correction=correction)
    mpc = LinearMpc(MODEL, cfg)
    yaw, dist = -0.8, np.array([1.5, -1.0, 0.8])
    xi_ref, u_ref, _ = mpc.reference(ReferenceWindow.hover([0.0, 0.0, 1.0], 10, cfg.dt_s), dist, yaw)
    roll, pitch = world_from_hf(xi_ref[0, 6], xi_ref[0, 7], yaw)
    att_cmd, thrust_n, _ = command_from_plan_input(MODEL, mpc.limits, u_ref[0], np.array([roll, pitch, yaw]), yaw)
    x = np.array([*xi_ref[0, :6], roll, pitch, yaw])
    acc = dynamics_enu(MODEL, x, att_cmd, thrust_n, dist)[3:6]
    if correction:
        assert np.abs(acc).max() < max_acc
    else:  # the plain hover linearisation leaves a residual the size of mm/s^2
        assert np.abs(acc).max() > 1e-3


def test_exact_trim_produces_the_demanded_force_and_matches_the_linear_trim() -> None:
    rng = np.random.default_rng(4)
    lin = HoverLinearModel.build(MODEL, DT)
    vel, acc = rng.normal(0, 1.0, (50, 3)), rng.normal(0, 2.0, (50, 3))
    acc[0, 2] = -12.0  # free fall demanded: trimmed at the minimum lift
    dist, yaw = np.array([0.7, -0.4, 0.9]), 2.5
    att_hf, thrust_z, residual = lin.exact_trim(vel, acc, dist, yaw)
    att_lin, thrust_lin = lin.trim(vel, acc, dist + residual)
    np.testing.assert_allclose(att_lin, att_hf, atol=1e-12)
    np.testing.assert_allclose(thrust_lin, thrust_z, atol=1e-12)
    assert thrust_z[0] == pytest.approx(0.05 * MODEL.mass_kg * GRAVITY_MPS2)
    demanded = MODEL.mass_kg * acc + MODEL.drag * vel - dist + [0.0, 0.0, MODEL.mass_kg * GRAVITY_MPS2]
    for k in range(1, 50):  # eq. 1 with eq. 3 and eq. 9 gives exactly the demanded force
        roll, pitch = world_from_hf(att_hf[k, 0], att_hf[k, 1], yaw)
        force = matrix_from_euler_zyx(roll, pitch, yaw)[:, 2] * thrust_z[k] / (math.cos(roll) * math.cos(pitch))
        np.testing.assert_allclose(force, demanded[k], atol=1e-9)


# --- limits and thrust ----------------------------------------------------------------------------------


def test_limits_hold_for_an_infeasible_far_reference() -> None:
    """Saturated for seconds, ADMM needs up to ~3000 iterations: with the default cap (QpSettings.max_iter) a
    tenth of these solves stop early and the fallback flies instead, here the QP's own limits are tested."""
    cfg = MpcConfig(horizon_steps=40, max_speed_mps=2.0, qp=QpSettings(max_iter=4000))
    mpc = LinearMpc(MODEL, cfg)
    far = np.array([100.0, -80.0, 30.0])

    def ref_fn(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        shape = (*np.shape(t), 3)
        return np.broadcast_to(far, shape), np.zeros(shape), np.zeros(shape)

    res = fly(mpc, MODEL, TRUTH, ref_fn, hover_state(yaw=0.3), 6.0, physics_dt_s=0.005)
    lim = cfg.limits(MODEL)
    for out in res.outputs:
        roll, pitch = out.att_cmd_rad[:2]
        assert math.acos(math.cos(roll) * math.cos(pitch)) <= lim.max_tilt_rad + 1e-9
        assert math.hypot(roll, pitch) <= lim.max_tilt_rad + 1e-9
        assert lim.min_thrust_n - 1e-9 <= out.thrust_n <= lim.max_thrust_n + 1e-9
        assert 0.0 <= out.thrust_norm <= 1.0
        # the QP itself respects them (not only the final clip), to the solver's tolerance
        plan = out.predicted_inputs
        assert np.hypot(plan[:, 0], plan[:, 1]).max() <= lim.max_tilt_rad + 5e-3
        assert plan[:, 2].min() >= lim.min_thrust_n - 1e-2
        assert plan[:, 2].max() <= lim.max_thrust_n + 1e-2
    assert max(np.hypot(*o.att_cmd_rad[:2]) for o in res.outputs) > 0.9 * lim.max_tilt_rad  # really pushed
    assert np.abs(res.vel_enu_mps).max() < cfg.max_speed_mps * 1.1  # the speed constraint holds (model error)


def test_thrust_norm_at_hover_equals_hover_thrust() -> None:
    cfg = MpcConfig(horizon_steps=30)
    mpc = LinearMpc(MODEL, cfg)
    x0 = hover_state((0.5, 0.5, 1.0), yaw=1.1)
    out = mpc.solve(x0, np.zeros(3), ReferenceWindow.hover(x0[:3], cfg.horizon_steps, cfg.dt_s))
    assert out.status == "solved"
    assert out.thrust_norm == pytest.approx(MODEL.hover_thrust, abs=1e-4)
    assert out.thrust_n == pytest.approx(MODEL.mass_kg * GRAVITY_MPS2, abs=2e-3)
    assert out.att_cmd_rad == pytest.approx([0.0, 0.0, 1.1], abs=1e-4)


def test_eq9_compensation_restores_the_vertical_thrust_when_tilted() -> None:
    lim = MpcConfig().limits(MODEL)
    thrust_z = MODEL.mass_kg * GRAVITY_MPS2
    att_now = np.array([0.25, -0.2, 0.5])
    _, thrust_n, norm = command_from_plan_input(MODEL, lim, np.array([0.0, 0.0, thrust_z]), att_now, 0.5)
    assert thrust_n > thrust_z
    # independent: the vertical component of the tilted thrust is the planned vertical thrust
    assert thrust_n * matrix_from_euler_zyx(*att_now)[2, 2] == pytest.approx(thrust_z, rel=1e-12)
    assert norm == pytest.approx(thrust_n / MODEL.max_thrust_full_n)
    _, level_n, _ = command_from_plan_input(MODEL, lim, np.array([0.0, 0.0, thrust_z]), np.zeros(3), 0.0)
    assert level_n == pytest.approx(thrust_z)


# --- interface ------------------------------------------------------------------------------------------


def test_default_formulation_and_shifted_plan() -> None:
    cfg = MpcConfig(horizon_steps=20)
    mpc = LinearMpc(MODEL, cfg)
    assert mpc.formulation == DEFAULT_FORMULATION
    out = mpc.solve(hover_state(), np.zeros(3), window(LISSAJOUS, 0.0, cfg.dt_s, 20))
    np.testing.assert_array_equal(mpc.shifted_plan(0), out.predicted_inputs)
    np.testing.assert_array_equal(mpc.shifted_plan(3), out.predicted_inputs[3:])
    assert mpc.shifted_plan(20) is None
    assert out.predicted_pos_enu_m.shape == (21, 3) and out.predicted_inputs.shape == (20, 3)
    assert out.solve_time_s > 0.0 and out.solver_iterations >= 1 and out.controller == "lmpc"


def test_bad_inputs_name_the_field() -> None:
    cfg = MpcConfig(horizon_steps=10)
    mpc = LinearMpc(MODEL, cfg)
    ref = window(LISSAJOUS, 0.0, cfg.dt_s, 10)
    bad = hover_state()
    bad[4] = np.nan
    with pytest.raises(ValueError, match="x0"):
        mpc.solve(bad, np.zeros(3), ref)
    with pytest.raises(ValueError, match="dist_enu_n"):
        mpc.solve(hover_state(), np.array([0.0, np.inf, 0.0]), ref)
    with pytest.raises(ValueError, match=r"ReferenceWindow\.t_s"):
        mpc.solve(hover_state(), np.zeros(3), window(LISSAJOUS, 0.0, cfg.dt_s, 5))
    with pytest.raises(ValueError, match=r"ReferenceWindow\.t_s"):
        mpc.solve(hover_state(), np.zeros(3), window(LISSAJOUS, 0.0, 0.05, 10))
    with pytest.raises(ValueError, match=r"ReferenceWindow\.pos_enu_m"):
        ReferenceWindow(
            t_s=np.arange(3.0), pos_enu_m=np.zeros((2, 3)), vel_enu_mps=np.zeros((3, 3)), acc_enu_mps2=np.zeros((3, 3))
        )
    with pytest.raises(ValueError, match="formulation"):
        LinearMpc(MODEL, cfg, "dense")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_tilt_rad"):
        LinearMpc(MODEL, MpcConfig(max_tilt_rad=0.9))
    with pytest.raises(ValueError, match="r_att"):
        MpcWeights(r_att=(0.0, 1.0))
    with pytest.raises(ValueError, match="horizon_steps"):
        MpcConfig(horizon_steps=0)


def test_ctrl_c_caught_by_osqp_is_handed_back_to_the_process():
    """OSQP swallows a Ctrl-C that lands mid-solve; the status must re-raise it for our own handler."""
    import signal

    import osqp

    from companion.control.lmpc import osqp_status

    seen: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, _frame: seen.append(signum))
    try:
        assert osqp_status(int(osqp.SolverStatus.OSQP_SIGINT)) == "interrupted"
        assert osqp_status(int(osqp.SolverStatus.OSQP_SOLVED)) == "solved"
    finally:
        signal.signal(signal.SIGINT, previous)
    assert seen == [signal.SIGINT]


def test_time_limit_follows_the_budget_and_spares_the_first_solve() -> None:
    """``time_limit_s="budget"`` is the solve budget in real time and nothing in lockstep (infinite budget);
    OSQP counts its set-up into the first solve, so the limit starts with the second."""
    assert "time_limit" not in MpcConfig().osqp_kwargs()  # default: off, a direct controller ignores the clock
    budget = QpSettings(time_limit_s="budget")
    assert MpcConfig(qp=budget).osqp_kwargs()["time_limit"] == pytest.approx(0.015)
    assert "time_limit" not in MpcConfig(qp=budget, solve_budget_fraction=math.inf).osqp_kwargs()
    with pytest.raises(ValueError, match="time_limit_s"):
        QpSettings(time_limit_s=-1.0)
    cfg = MpcConfig(horizon_steps=20, solve_budget_fraction=1e-6 * 40.0, qp=QpSettings(time_limit_s="budget"),
                    qp_solver="osqp")  # OSQP's time limit and its chunks
    mpc = LinearMpc(MODEL, cfg)  # a 1 us budget: no ADMM iteration fits
    ref = window(LISSAJOUS, 0.0, cfg.dt_s, 20)
    assert mpc.solve(hover_state(), np.zeros(3), ref).status == "solved"
    ref = window(LISSAJOUS, cfg.dt_s, cfg.dt_s, 20)
    assert mpc.solve(hover_state(), np.zeros(3), ref).status == "time_limit"


def test_shift_stages_advances_every_block() -> None:
    from companion.control.mpc_common import shift_stages

    vec = np.concatenate([np.arange(6.0), 10.0 + np.arange(4.0)])  # blocks (3 stages x 2) and (2 stages x 2)
    out = shift_stages(vec, ((3, 2), (2, 2)), 1, np.empty_like(vec))
    np.testing.assert_array_equal(out, [2, 3, 4, 5, 4, 5, 12, 13, 12, 13])
    out = shift_stages(vec, ((3, 2), (2, 2)), 5, np.empty_like(vec))  # beyond the horizon: the last stage held
    np.testing.assert_array_equal(out, [4, 5, 4, 5, 4, 5, 12, 13, 12, 13])

"""The NMPC (RTI-SQP, eq. 10-14, Algorithm 2): linearisation, KKT of the converged SQP, RTI convergence,
closed-loop tracking against the LMPC, limits, the fallback chain, the warm start from an LMPC plan."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import lsq_linear

from companion.control import closed_loop
from companion.control.closed_loop import fly, lissajous, window
from companion.control.commands import command_from_plan_input, heading_free_plan, within_limits
from companion.control.fallback import FallbackChain
from companion.control.lmpc import LinearMpc
from companion.control.mpc_common import shift_stages
from companion.control.nmpc import NonlinearMpc, reheading
from companion.control.nmpc_model import PredictionModel
from companion.control.nmpc_qp import NMPC_RHO, ruiz_equilibration
from companion.control.types import ControlOutput, MpcConfig, QpSettings, ReferenceWindow
from companion.control.yaw import hf_from_world, world_from_hf
from companion.mission.schema import load_mission
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel, load_vehicle_model
from flightcore.frames import matrix_from_euler_zyx

MODEL = load_vehicle_model("default_quad")


def variant(**changes: object) -> VehicleModel:
    return VehicleModel.model_validate({**MODEL.model_dump(), **changes})


# the true vehicle: 10 % heavier, 10 % more drag than the companion believes
TRUTH = variant(mass_kg=1.1 * MODEL.mass_kg, drag_lin_n_per_mps=tuple(1.1 * np.asarray(MODEL.drag_lin_n_per_mps)))
NMPC_CFG = MpcConfig(rate_hz=20.0, horizon_steps=30)  # the paper's tuned NMPC pair
TIGHT = QpSettings(eps_abs=1e-10, eps_rel=1e-10, max_iter=200_000, polish=True, alpha=1.6, rho=0.1)
SMALL = lissajous(amp_m=(1.4, 0.25, 0.1), omega_radps=(0.5, 1.0, 0.5), center_m=(0.0, 0.0, 1.5))
HAS_COMPILER = shutil.which("gcc") is not None or shutil.which("cc") is not None


def mission_reference(name: str) -> closed_loop.ReferenceFn:
    traj = load_mission(f"missions/{name}.yaml").trajectory_obj()

    def ref_fn(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t_s, dtype=float)
        s = traj.sample(t.ravel())
        shape = (*t.shape, 3)
        return s.pos_enu_m.reshape(shape), s.vel_enu_mps.reshape(shape), s.acc_enu_mps2.reshape(shape)

    ref_fn.duration_s = traj.duration_s  # type: ignore[attr-defined]
    return ref_fn


def on_reference(ref_fn: closed_loop.ReferenceFn, t_s: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    pos, vel, _ = ref_fn(np.array(t_s))
    return np.array([*pos, *vel, 0.0, 0.0, yaw])


def numpy_step(model: VehicleModel, xi: np.ndarray, u: np.ndarray, d: np.ndarray, yaw: float, dt: float) -> np.ndarray:
    """Eq. 12 independently: numpy RK4 of dynamics_enu on the 9-state, yaw held by its own command."""
    x9 = np.array([*xi, yaw])
    cmd = np.array([u[0], u[1], yaw / model.yaw.gain])
    return closed_loop.rk4_step(model, x9, cmd, float(u[2]), d, dt)[:8]


def dense_jacobians(pm: PredictionModel, a_nz: np.ndarray, b_nz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.zeros((8, 8)), np.zeros((8, 3))
    a[pm.a_pattern] = a_nz
    b[pm.b_pattern] = b_nz
    return a, b


# --- the prediction model -----------------------------------------------------------------------------------


@pytest.mark.parametrize("compiled", [True, False], ids=["native", "casadi_vm"])
def test_linearisation_equals_finite_differences_of_the_rk4_step(compiled: bool) -> None:
    dt, n, yaw = 0.05, 6, 0.8
    pm = PredictionModel(MODEL, dt, n, compiled=compiled)
    if compiled and HAS_COMPILER:
        assert pm.compiled
    rng = np.random.default_rng(3)
    states = np.column_stack(
        [rng.uniform(-2, 2, (n, 3)), rng.uniform(-3, 3, (n, 3)), rng.uniform(-0.6, 0.6, (n, 2))]
    )
    inputs = np.column_stack([rng.uniform(-0.6, 0.6, (n, 2)), rng.uniform(5.0, 25.0, n)])
    d = np.array([0.7, -0.4, 0.3])
    xi_next, a_nz, b_nz = pm.linearise(states, inputs, d, yaw)
    eps = 1e-6
    for k in range(n):
        xi, u = states[k], inputs[k]
        np.testing.assert_allclose(xi_next[k], numpy_step(MODEL, xi, u, d, yaw, dt), atol=1e-12)
        def step(xi_: np.ndarray, u_: np.ndarray) -> np.ndarray:
            return numpy_step(MODEL, xi_, u_, d, yaw, dt)

        fd_a = np.column_stack([(step(xi + eps * e, u) - step(xi - eps * e, u)) / (2 * eps) for e in np.eye(8)])
        fd_b = np.column_stack([(step(xi, u + eps * e) - step(xi, u - eps * e)) / (2 * eps) for e in np.eye(3)])
        a, b = dense_jacobians(pm, a_nz[k], b_nz[k])  # entries outside the pattern must be zero too
        np.testing.assert_allclose(a, fd_a, atol=1e-7)
        np.testing.assert_allclose(b, fd_b, atol=1e-7)
    np.testing.assert_allclose(pm.step(states[0], inputs[0], d, yaw), xi_next[0], atol=1e-14)


def test_reheading_keeps_the_thrust_direction() -> None:
    roll, pitch, yaw_from, yaw_to = 0.3, -0.45, 0.4, -1.1
    r2, p2 = reheading(roll, pitch, yaw_from, yaw_to)
    np.testing.assert_allclose(
        matrix_from_euler_zyx(r2, p2, yaw_to)[:, 2], matrix_from_euler_zyx(roll, pitch, yaw_from)[:, 2], atol=1e-12
    )
    assert reheading(roll, pitch, 0.7, 0.7) == pytest.approx((roll, pitch), abs=1e-12)


def test_reference_trim_holds_eq1_still_against_a_disturbance() -> None:
    """The hover trim of the NMPC's reference is an equilibrium of its own model, with the thrust tilted."""
    nm = NonlinearMpc(MODEL, MpcConfig(rate_hz=20.0, horizon_steps=10))
    d, yaw = np.array([1.5, -1.0, 0.8]), -0.8
    xi_ref, u_ref = nm.reference(ReferenceWindow.hover([0.0, 0.0, 1.0], 10, nm.dt_s), d, yaw)
    np.testing.assert_allclose(numpy_step(MODEL, xi_ref[0], u_ref[0], d, yaw, nm.dt_s), xi_ref[1], atol=1e-9)
    # independently: the tilted thrust cancels weight and disturbance
    force = matrix_from_euler_zyx(xi_ref[0, 6], xi_ref[0, 7], yaw)[:, 2] * u_ref[0, 2]
    np.testing.assert_allclose(force + d, [0.0, 0.0, MODEL.mass_kg * GRAVITY_MPS2], atol=1e-9)


@pytest.mark.parametrize("mode", ["full", "position"])
def test_native_reference_is_the_lmpcs_exact_trim(mode: str) -> None:
    """The one-call reference equals ``HoverLinearModel.exact_trim`` + eq. 3 + the thrust along body z +
    ``attitude_command_for``, computed here in numpy, along a moving reference with a disturbance and a yaw."""
    nm = NonlinearMpc(MODEL, MpcConfig(rate_hz=20.0, horizon_steps=12, reference_mode=mode))
    ref = window(mission_reference("lissajous_5"), 3.1, nm.dt_s, 14)  # longer than the horizon: first N + 1 used
    d, yaw = np.array([0.9, -0.6, 2.5]), 2.4
    xi_ref, u_ref = nm.reference(ref, d, yaw)
    k = nm.horizon_steps + 1
    full = mode == "full"
    vel = ref.vel_enu_mps[:k] if full else np.zeros((k, 3))
    acc = ref.acc_enu_mps2[:k] if full else np.zeros((k, 3))
    att_hf, fz, _ = nm.lin.exact_trim(vel, acc, d, yaw)
    roll, pitch = (np.array(v) for v in zip(*(world_from_hf(a, b, yaw) for a, b in att_hf), strict=True))
    np.testing.assert_allclose(xi_ref[:, 0:3], ref.pos_enu_m[:k], atol=1e-12)
    np.testing.assert_allclose(xi_ref[:, 3:6], vel, atol=1e-12)
    np.testing.assert_allclose(xi_ref[:, 6], roll, atol=1e-12)
    np.testing.assert_allclose(xi_ref[:, 7], pitch, atol=1e-12)
    np.testing.assert_allclose(u_ref[:, 2], (fz / (np.cos(roll) * np.cos(pitch)))[:-1], rtol=1e-12)
    cmd = nm.lin.attitude_command_for(att_hf[:-1], att_hf[1:])  # heading-free, then to the world at the yaw
    cmd_w = np.array([world_from_hf(a, b, yaw) for a, b in cmd])
    np.testing.assert_allclose(u_ref[:, 0:2], cmd_w, atol=1e-10)


def test_solve_hands_the_qp_the_measured_state_at_the_horizons_yaw() -> None:
    """xi0 comes out of the reference's native call: position, velocity and ``reheading`` of the tilt."""
    nm = NonlinearMpc(MODEL, MpcConfig(rate_hz=20.0, horizon_steps=10, yaw_rate_max_radps=0.5))
    x0 = on_reference(SMALL, 1.0, 0.9) + np.array([0.2, -0.1, 0.05, 0.1, 0.0, 0.0, 0.3, -0.2, 0.0])
    ref = window(SMALL, 1.0, nm.dt_s, 10, yaw_rad=-0.4)  # the yaw command lags the reference: rate-limited
    out = nm.solve(x0, np.array([0.3, -0.2, 0.1]), ref)
    yaw = float(out.att_cmd_rad[2])
    assert abs(yaw - x0[8]) > 1e-3
    xi0 = nm._qp.measurement_arrays[0]
    np.testing.assert_allclose(xi0[:6], x0[:6], atol=0.0)
    np.testing.assert_allclose(xi0[6:], reheading(x0[6], x0[7], x0[8], yaw), atol=1e-14)
    np.testing.assert_allclose(nm.solution[0][0], xi0, atol=1e-5)  # the plan starts there (to OSQP's eps)


def test_native_solution_function_matches_numpy() -> None:
    """Unscaling, states/inputs, the step and the plan after OSQP (one native call) against numpy on the QP."""
    nm = NonlinearMpc(MODEL, MpcConfig(rate_hz=20.0, horizon_steps=10))
    x0 = on_reference(SMALL, 1.0, 0.4) + np.array([0.2, -0.1, 0.05, 0.1, 0.0, 0.0, 0.03, -0.02, 0.0])
    out = nm.solve(x0, np.array([0.3, -0.2, 0.1]), window(SMALL, 1.0, nm.dt_s, 10))
    assert out.status == "solved"
    qp = nm._qp
    z, y, status, _ = qp.solve(nm._guess.duals)  # the last assembled QP again, unscaled in numpy
    assert status == "solved"
    nm._sol_x[:], nm._sol_y[:] = z / qp.unscaling[0], y * qp.unscaling[1]
    nm._solution.eval()
    xi_ref, u_ref = qp.reference_arrays
    states, inputs = xi_ref + z[: qp.nxs].reshape(-1, 8), u_ref + z[qp.nxs :].reshape(-1, 3)
    np.testing.assert_allclose(nm._sol_states, states, atol=1e-12)
    np.testing.assert_allclose(nm._sol_inputs, inputs, atol=1e-12)
    np.testing.assert_allclose(nm._sol_duals, y, rtol=1e-12, atol=1e-12)
    assert nm._sol_step[0] == pytest.approx(np.abs(z - qp.dev).max(), abs=1e-12)
    yaw = float(out.att_cmd_rad[2])
    np.testing.assert_allclose(nm._sol_plan, heading_free_plan(states, inputs, yaw), atol=1e-12)
    nm._sol_x[3] = math.nan  # a NaN anywhere shows in the check sum (the step alone would hide it: fmax)
    nm._solution.eval()
    assert not math.isfinite(nm._sol_check[0])


def test_rho_is_the_nmpcs_and_none_keeps_the_settings() -> None:
    cfg = MpcConfig(rate_hz=20.0, horizon_steps=10, qp_solver="osqp")
    ours = NonlinearMpc(MODEL, cfg)._qp.prob.settings
    assert ours.rho == pytest.approx(NMPC_RHO) and bool(ours.adaptive_rho) is cfg.qp.adaptive_rho
    given = NonlinearMpc(MODEL, cfg, rho=None)._qp.prob.settings
    assert given.rho == pytest.approx(cfg.qp.rho) and cfg.qp.rho != NMPC_RHO
    with pytest.raises(ValueError, match="rho"):
        NonlinearMpc(MODEL, cfg, rho=-1.0)


# --- the SQP and its RTI ---------------------------------------------------------------------------------


def step_reference(target: np.ndarray) -> closed_loop.ReferenceFn:
    def ref_fn(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        shape = (*np.shape(t), 3)
        return np.broadcast_to(target, shape), np.zeros(shape), np.zeros(shape)

    return ref_fn


# A problem whose solution has the speed, the state tilt and the command disc limits active (checked in the
# KKT test): attitude gains above 1 (unequal axes) make the state tilt bind before the command does.
KKT_MODEL = variant(roll={"tau_s": 0.12, "gain": 1.25}, pitch={"tau_s": 0.16, "gain": 1.3})
# OSQP: the SQP's own convergence is checked to 1e-6, below what HPIPM's multipliers reach (~1e-4 off
# stationarity on this QP; tests/test_qp_backends.py holds HPIPM to OSQP's answer)
KKT_CFG = MpcConfig(rate_hz=20.0, horizon_steps=12, qp=TIGHT, max_speed_mps=0.6, max_tilt_rad=0.2, qp_solver="osqp")
KKT_X0 = np.array([0.0, 0.0, 1.5, 0.3, 0.1, 0.0, 0.1, -0.17, 0.4])
KKT_DIST = np.array([0.4, -0.3, 0.2])
KKT_REF = window(step_reference(np.array([0.8, -0.5, 1.7])), 0.0, KKT_CFG.dt_s, KKT_CFG.horizon_steps)


@pytest.fixture(scope="module")
def converged() -> tuple[NonlinearMpc, ControlOutput]:
    nm = NonlinearMpc(KKT_MODEL, KKT_CFG, cold_iterations=60, kkt_tol=1e-9, report_kkt=True)
    out = nm.solve(KKT_X0, KKT_DIST, KKT_REF)
    assert out.status == "solved"
    return nm, out


def test_converged_sqp_satisfies_the_kkt_conditions(converged: tuple[NonlinearMpc, ControlOutput]) -> None:
    """Independent check: numpy RK4 constraints, finite-difference Jacobians, multipliers by bounded least squares."""
    nm, out = converged
    assert out.info["kkt_residual"] < 1e-6
    assert 1 < out.info["sqp_iterations"] < 60
    states, inputs = nm.solution
    n, dt, yaw = nm.horizon_steps, nm.dt_s, float(KKT_X0[8])
    lim = KKT_CFG.limits(KKT_MODEL)
    xi_ref, u_ref = nm.reference(KKT_REF, KKT_DIST, yaw)
    w = np.concatenate([states.ravel(), inputs.ravel()])
    nxs = 8 * (n + 1)

    def unpack(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return w[:nxs].reshape(n + 1, 8), w[nxs:].reshape(n, 3)

    def to_hf(att: np.ndarray) -> np.ndarray:
        return np.column_stack(hf_from_world(att[:, 0], att[:, 1], yaw))

    q, r = np.diag(KKT_CFG.weights.q_diag), np.diag(KKT_CFG.weights.r_diag)
    angles = np.arange(8) * math.pi / 8
    normals = np.column_stack([np.cos(angles), np.sin(angles)])

    def cost(w: np.ndarray) -> float:  # eq. 13 with the LMPC's heading-free weights
        x, u = unpack(w)
        ex, eu = x - xi_ref, u - u_ref
        ex = np.column_stack([ex[:, :6], to_hf(ex[:, 6:8])])
        eu = np.column_stack([to_hf(eu[:, :2]), eu[:, 2]])
        stage = np.einsum("ki,ij,kj->", ex[:n], q, ex[:n]) + np.einsum("ki,ij,kj->", eu, r, eu)
        return 0.5 * (stage + ex[n] @ nm.p_term @ ex[n])

    def equalities(w: np.ndarray) -> np.ndarray:
        x, u = unpack(w)
        xi0 = np.array([*KKT_X0[:6], KKT_X0[6], KKT_X0[7]])
        rows = [x[0] - xi0] + [x[k + 1] - numpy_step(KKT_MODEL, x[k], u[k], KKT_DIST, yaw, dt) for k in range(n)]
        return np.concatenate(rows)

    def inequalities(w: np.ndarray) -> np.ndarray:  # <= 0
        x, u = unpack(w)
        v = x[1:, 3:6]
        tilt = math.cos(lim.max_tilt_rad) - np.cos(x[1:, 6]) * np.cos(x[1:, 7])
        proj = u[:, :2] @ normals.T  # the command disc as its inscribed 16-gon
        disc = np.concatenate([proj.ravel(), -proj.ravel()]) - lim.max_tilt_rad * math.cos(math.pi / 16)
        thrust = np.concatenate([lim.min_thrust_n - u[:, 2], u[:, 2] - lim.max_thrust_n])
        return np.concatenate([(v - lim.max_speed_mps).ravel(), (-v - lim.max_speed_mps).ravel(), tilt, disc, thrust])

    def jac(f, w: np.ndarray, eps: float = 1e-6) -> np.ndarray:
        cols = []
        for i in range(w.size):
            e = np.zeros_like(w)
            e[i] = eps
            cols.append((f(w + e) - f(w - e)) / (2 * eps))
        return np.array(cols).T

    grad = jac(lambda v: np.array([cost(v)]), w)[0]
    g, c = equalities(w), inequalities(w)
    assert np.abs(g).max() < 1e-8  # primal feasible
    assert c.max() < 1e-7
    active = c > -1e-6
    j_eq, j_in = jac(equalities, w), jac(inequalities, w)[active]
    mat = np.vstack([j_eq, j_in]).T
    lower = np.concatenate([np.full(j_eq.shape[0], -np.inf), np.zeros(j_in.shape[0])])
    sol = lsq_linear(mat, -grad, bounds=(lower, np.full(mat.shape[1], np.inf)), lsmr_tol="auto")
    residual = np.abs(mat @ sol.x + grad).max()
    assert residual < 1e-5 * max(1.0, np.abs(grad).max())
    # the problem is really constrained: speed, state tilt and command disc all carry multipliers
    kinds = np.concatenate([np.full(6 * n, 0), np.full(n, 1), np.full(16 * n, 2), np.full(2 * n, 3)])[active]
    mu = sol.x[j_eq.shape[0] :]
    for kind in (0, 1, 2):
        assert mu[kinds == kind].max() > 1e-2, f"constraint kind {kind} not active"


def test_rti_converges_to_the_sqp_solution_on_a_fixed_problem(converged: tuple[NonlinearMpc, ControlOutput]) -> None:
    """One QP per call, the problem unchanged (same time, state, reference): the iterates reach the SQP's."""
    ref_states, ref_inputs = converged[0].solution
    nm = NonlinearMpc(KKT_MODEL, KKT_CFG, cold_iterations=1, max_sqp_iterations=1, report_kkt=True)
    errors, kkts = [], []
    for _ in range(40):
        out = nm.solve(KKT_X0, KKT_DIST, KKT_REF)
        assert out.status == "solved" and out.info["sqp_iterations"] == 1
        states, inputs = nm.solution
        errors.append(max(np.abs(states - ref_states).max(), np.abs(inputs - ref_inputs).max() / 10.0))
        kkts.append(out.info["kkt_residual"])
    assert errors[0] > 1e-2  # the first QP alone is far from the answer
    assert errors[-1] < 1e-7
    assert kkts[-1] < 1e-6 < kkts[0]
    assert out.info["guess"] == "shifted"


def test_the_kkt_report_is_a_diagnostic_only() -> None:
    """``report_kkt`` (off by default: one more linearisation and assembly per step) changes no command."""
    outs = {}
    for report in (False, True):
        nm = NonlinearMpc(KKT_MODEL, KKT_CFG, cold_iterations=1, report_kkt=report)
        outs[report] = [nm.solve(KKT_X0, KKT_DIST, KKT_REF) for _ in range(3)]
    for quiet, loud in zip(outs[False], outs[True], strict=True):
        np.testing.assert_array_equal(quiet.att_cmd_rad, loud.att_cmd_rad)
        np.testing.assert_array_equal(quiet.predicted_inputs, loud.predicted_inputs)
        assert quiet.thrust_n == loud.thrust_n and quiet.solver_iterations == loud.solver_iterations
        assert math.isnan(quiet.info["kkt_residual"]) and np.isfinite(loud.info["kkt_residual"])


def test_further_sqp_iterations_stop_at_the_kkt_threshold_or_the_budget() -> None:
    """Algorithm 2's loop: more QPs per step while the budget and the KKT threshold allow (RTI is the cap 1)."""
    x0 = on_reference(SMALL, 1.0, 0.3) + np.array([0.3, -0.2, 0.1, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    d, ref = np.array([0.2, -0.1, 0.0]), window(SMALL, 1.0, 0.05, 30)

    def second_solve(**kw: object) -> ControlOutput:
        budget = kw.pop("budget", 100.0)
        qp = QpSettings(eps_abs=1e-7, eps_rel=1e-7)
        cfg = MpcConfig(rate_hz=20.0, horizon_steps=30, qp=qp, solve_budget_fraction=budget, qp_solver="osqp")
        nm = NonlinearMpc(MODEL, cfg, cold_iterations=1, **kw)
        nm.solve(x0, d, ref)  # cold start: one QP
        return nm.solve(x0, d, ref)  # the same problem again, from that solution

    rti = second_solve(report_kkt=True)
    assert rti.info["sqp_iterations"] == 1
    more = second_solve(max_sqp_iterations=4, kkt_tol=0.0, report_kkt=True)
    assert more.info["sqp_iterations"] == 4
    assert more.info["kkt_residual"] < 0.1 * rti.info["kkt_residual"]
    assert second_solve(max_sqp_iterations=4, kkt_tol=1e9).info["sqp_iterations"] == 1  # converged enough
    assert second_solve(max_sqp_iterations=4, kkt_tol=0.0, budget=0.0).info["sqp_iterations"] == 1  # no time


# --- closed loop ------------------------------------------------------------------------------------------


def test_closed_loop_tracks_lissajous_2() -> None:
    """NMPC {20 Hz, 30 steps}, RK4 plant at 1 ms, 10 % mass/drag mismatch, yaw held at 0.7 rad."""
    ref_fn = mission_reference("lissajous_2")
    nm = NonlinearMpc(MODEL, NMPC_CFG)
    wind = np.array([0.5, -0.3, 0.2])
    res = fly(nm, MODEL, TRUTH, ref_fn, on_reference(ref_fn, yaw=0.7), duration_s=12.0, ext_force_enu_n=wind)
    assert all(o.status == "solved" for o in res.outputs)
    assert res.rmse_m() < 0.01
    assert res.position_error_m().max() < 0.03
    assert all(o.info["guess"] == "shifted" for o in res.outputs[1:])
    assert max(o.info["sqp_iterations"] for o in res.outputs[1:]) == 1  # RTI: one QP per step
    assert all(o.att_cmd_rad[2] == pytest.approx(0.7) for o in res.outputs)  # yaw held, outside the optimiser


@pytest.fixture(scope="module")
def aggressive() -> dict[str, closed_loop.ClosedLoopResult]:
    """Lissajous (5): NMPC against the LMPC {40 Hz, 70 steps} limited to a small-angle tilt of 0.15 rad.

    0.15 rad is where the small-angle model is accurate to 0.4 %; it caps the LMPC's horizontal acceleration
    near g tan(0.15) = 1.5 m/s^2 against the 4.12 m/s^2 the trajectory demands, as the paper's narrow LMPC
    feasible set does (Fig. 5; Table III gives LMPC a negative PFM for (5)). The LMPC's QPs then sit on their
    limits and rarely converge; its max_iter is capped at 100 so they do not dominate the test's time (it
    tracks as badly with a cap of 50, 200 or 1000: 0.8 m RMSE, ``bench/bench_nmpc.py --scenario aggressive``).
    """
    ref_fn = mission_reference("lissajous_5")
    x0 = on_reference(ref_fn)
    runs = {}
    for name, ctrl in (
        ("nmpc", NonlinearMpc(MODEL, NMPC_CFG)),
        ("lmpc", LinearMpc(MODEL, MpcConfig(qp=QpSettings(max_iter=100), max_tilt_rad=0.15))),
    ):
        runs[name] = fly(ctrl, MODEL, TRUTH, ref_fn, x0, duration_s=ref_fn.duration_s)  # type: ignore[attr-defined]
    return runs


def test_nmpc_tracks_the_aggressive_lissajous_far_better_than_the_small_angle_lmpc(aggressive: dict) -> None:
    ref_fn = mission_reference("lissajous_5")
    t = np.linspace(0.0, ref_fn.duration_s, 5001)  # type: ignore[attr-defined]
    _, vel, acc = ref_fn(t)
    assert np.linalg.norm(acc, axis=1).max() == pytest.approx(4.12, abs=0.01)  # really the paper's (5)
    assert np.linalg.norm(vel, axis=1).max() == pytest.approx(2.45, abs=0.01)
    nmpc, lmpc = aggressive["nmpc"], aggressive["lmpc"]
    assert all(o.status == "solved" for o in nmpc.outputs)
    assert nmpc.rmse_m() < 0.03
    assert nmpc.rmse_m() < 0.1 * lmpc.rmse_m()
    assert nmpc.position_error_m().max() < 0.2 * lmpc.position_error_m().max()
    # the NMPC flies the tilt the trajectory needs (atan(4.12 / g) = 0.40 rad), the LMPC cannot
    assert max(math.hypot(*o.att_cmd_rad[:2]) for o in nmpc.outputs) > 0.3
    assert max(math.hypot(*o.att_cmd_rad[:2]) for o in lmpc.outputs) <= 0.15 + 1e-9


class _Recorder:
    """Passes through to the NMPC and keeps every solution (states and inputs, world frame)."""

    def __init__(self, nm: NonlinearMpc) -> None:
        self.nm, self.name, self.dt_s, self.horizon_steps = nm, nm.name, nm.dt_s, nm.horizon_steps
        self.solutions: list[tuple[np.ndarray, np.ndarray] | None] = []

    def solve(self, x0: np.ndarray, dist: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        out = self.nm.solve(x0, dist, ref)
        accepted = out.status in self.nm.cfg.accepted_statuses
        self.solutions.append(tuple(a.copy() for a in self.nm.solution) if accepted else None)
        return out

    def reset(self) -> None:
        self.nm.reset()


def test_limits_hold_for_an_infeasible_far_reference() -> None:
    """Tilt, thrust and speed saturated together (a 13 m step at 2 m/s; OSQP needs ~1000 iterations a step here,
    as the LMPC does on the same problem).

    The commands meet their (linear) disc limit exactly. The predicted true tilt meets its limit where the plan
    has been re-linearised, i.e. over the first half of the horizon; the far end, new each step, is held by
    the fixed octagon (within 1 / cos(pi / 8) of the limit).
    Speed bounds are never tighter than the measured speed (as the LMPC's), so they are checked against that.
    The default QpSettings.max_iter (the bounded worst case the fallback takes over from) is lifted here.
    """
    cfg = MpcConfig(rate_hz=20.0, horizon_steps=30, max_speed_mps=2.0, qp=QpSettings(max_iter=4000))
    rec = _Recorder(NonlinearMpc(MODEL, cfg, cold_iterations=1))  # the first QP alone takes ~4000 iterations
    far = np.array([10.0, -8.0, 3.0])
    x0 = np.array([0, 0, 1.5, 0, 0, 0, 0, 0, 0.3])
    res = fly(rec, MODEL, TRUTH, step_reference(far), x0, 2.0, physics_dt_s=0.005)
    lim = cfg.limits(MODEL)
    outer = lim.max_tilt_rad / math.cos(math.pi / 8.0)
    assert sum(o.status == "solved" for o in res.outputs) >= 0.9 * len(res.outputs)  # saturated QPs are hard for OSQP
    for k, (out, solution) in enumerate(zip(res.outputs, rec.solutions, strict=True)):
        assert within_limits(lim, out.att_cmd_rad, out.thrust_n, out.thrust_norm)
        if solution is None:
            continue
        states, inputs = solution
        # the optimiser itself respects them (not only the final clip), to the solver's accuracy
        assert np.hypot(inputs[:, 0], inputs[:, 1]).max() <= lim.max_tilt_rad + 1e-3
        assert inputs[:, 2].min() >= lim.min_thrust_n - 1e-2 and inputs[:, 2].max() <= lim.max_thrust_n + 1e-2
        tilt = np.arccos(np.cos(states[1:, 6]) * np.cos(states[1:, 7]))
        assert tilt[:15].max() <= lim.max_tilt_rad + 5e-3 and tilt.max() <= outer + 1e-3
        speed_bound = max(lim.max_speed_mps, np.abs(res.vel_enu_mps[k]).max())
        assert np.abs(states[1:, 3:6]).max() <= speed_bound + 5e-3
    assert max(math.hypot(*o.att_cmd_rad[:2]) for o in res.outputs) > 0.95 * lim.max_tilt_rad  # really pushed
    assert max(o.thrust_n for o in res.outputs) > 0.95 * lim.max_thrust_n
    assert np.abs(res.vel_enu_mps).max() < lim.max_speed_mps * 1.1  # the speed bound holds (model error)


def test_hover_is_offset_free_under_a_constant_disturbance() -> None:
    """No mismatch, a constant 1.2 N wind known to the controller: no steady-state offset.

    The yaw gain is 1 here: the NMPC points the thrust at the commanded yaw (as a reduced-attitude autopilot
    does); eq. 1 with k_yaw != 1 settles elsewhere, which would leave a millimetre offset of its own.
    """
    force, target = np.array([1.2, -0.8, 0.5]), np.array([1.0, -0.5, 2.0])
    model = variant(yaw={"tau_s": 0.3, "gain": 1.0})
    nm = NonlinearMpc(model, NMPC_CFG)
    res = fly(nm, model, model, step_reference(target), np.array([0, 0, 1.5, 0, 0, 0, 0, 0, -0.4]), 10.0,
              ext_force_enu_n=force, physics_dt_s=0.0025)
    err = res.position_error_m()
    assert err[0] > 1.0 and err[-1] < 1e-4
    body_z = matrix_from_euler_zyx(*res.att_rad[-1])[:, 2]
    assert body_z[:2] * res.outputs[-1].thrust_n == pytest.approx(-force[:2], abs=0.02)


# --- the plan, the fallback chain, the warm start ----------------------------------------------------------


def test_predicted_inputs_replay_to_the_nmpc_commands() -> None:
    """The heading-free, vertical-thrust plan gives back the NMPC's own commands through eq. 3 / eq. 9."""
    nm = NonlinearMpc(MODEL, NMPC_CFG)
    yaw = 0.9
    x0 = on_reference(SMALL, 2.0, yaw) + np.array([0.4, -0.3, 0.2, 0, 0, 0, 0.05, -0.03, 0])
    out = nm.solve(x0, np.zeros(3), window(SMALL, 2.0, nm.dt_s, nm.horizon_steps))
    states, inputs = nm.solution
    assert out.predicted_inputs.shape == (30, 3) and out.predicted_pos_enu_m.shape == (31, 3)
    lim = nm.limits
    for k in range(nm.horizon_steps):
        att_now = np.array([states[k, 6], states[k, 7], yaw])
        att_cmd, thrust, _ = command_from_plan_input(MODEL, lim, out.predicted_inputs[k], att_now, yaw)
        np.testing.assert_allclose(att_cmd[:2], inputs[k, :2], atol=1e-12)
        assert thrust == pytest.approx(np.clip(inputs[k, 2], lim.min_thrust_n, lim.max_thrust_n), abs=1e-9)
    assert out.att_cmd_rad == pytest.approx([*inputs[0, :2], yaw], abs=1e-12)
    np.testing.assert_array_equal(nm.shifted_plan(0), out.predicted_inputs)
    np.testing.assert_array_equal(nm.shifted_plan(3), out.predicted_inputs[3:])
    assert nm.shifted_plan(30) is None
    assert out.controller == "nmpc" and out.solve_time_s > 0.0 and out.solver_iterations >= 1


def chain(**cfg_kw: object) -> tuple[FallbackChain, NonlinearMpc, MpcConfig]:
    cfg = MpcConfig(rate_hz=20.0, horizon_steps=15, **{"solve_budget_fraction": 100.0, **cfg_kw})
    nm = NonlinearMpc(MODEL, cfg)
    return FallbackChain(nm, MODEL, cfg), nm, cfg


def test_fallback_chain_replays_the_nmpc_plan_when_the_qp_fails() -> None:
    fc, nm, cfg = chain()
    lim = cfg.limits(MODEL)
    for k in range(3):
        t = k * cfg.dt_s
        out = fc.solve(on_reference(SMALL, t), np.zeros(3), window(SMALL, t, cfg.dt_s, 15))
        assert out.fallback_level == 0 and out.controller == "nmpc"
    plan = out.predicted_inputs.copy()
    nm.update_qp_settings(max_iter=1)  # the QP can no longer converge
    for k in range(3, 8):
        t = k * cfg.dt_s
        x0 = on_reference(SMALL, t)
        out = fc.solve(x0, np.zeros(3), window(SMALL, t, cfg.dt_s, 15))
        assert out.status == "max_iter" and out.fallback_level == 1 and "status max_iter" in out.fallback_reason
        assert out.controller == "nmpc:shifted_plan"
        assert within_limits(lim, out.att_cmd_rad, out.thrust_n, out.thrust_norm)
        expected, _, _ = command_from_plan_input(MODEL, lim, plan[k - 2], x0[6:9], out.att_cmd_rad[2])
        np.testing.assert_allclose(out.att_cmd_rad, expected, atol=1e-12)
    nm.update_qp_settings(max_iter=4000)
    out = fc.solve(on_reference(SMALL, 8 * cfg.dt_s), np.zeros(3), window(SMALL, 8 * cfg.dt_s, cfg.dt_s, 15))
    assert out.fallback_level == 0 and out.info["guess"] == "shifted"  # the last accepted solution, shifted 6 steps
    assert fc.counts == {0: 4, 1: 5, 2: 0, 3: 0}


def test_over_budget_holds_with_the_lqr() -> None:
    fc, _, cfg = chain(solve_budget_fraction=0.0)
    out = fc.solve(on_reference(SMALL), np.zeros(3), window(SMALL, 0.0, cfg.dt_s, 15))
    assert out.fallback_level == 2 and "over budget" in out.fallback_reason


GARBAGE = [np.full(9, np.nan), np.array([0, 0, 1, np.nan, 0, 0, 0, 0, 0]), "junk", None, np.zeros(8)]


@pytest.mark.parametrize("x0", GARBAGE)
def test_nan_or_garbage_state_goes_through_the_chain_never_nan(x0: object) -> None:
    fc, nm, cfg = chain()
    out = fc.solve(x0, np.zeros(3), window(SMALL, 0.0, cfg.dt_s, 15))  # type: ignore[arg-type]
    assert out.fallback_level >= 1 and "exception in nmpc" in out.fallback_reason
    assert out.is_finite and within_limits(cfg.limits(MODEL), out.att_cmd_rad, out.thrust_n, out.thrust_norm)
    assert np.all(np.isfinite(out.predicted_pos_enu_m)) and np.all(np.isfinite(out.predicted_inputs))
    with pytest.raises(ValueError, match="x0"):
        nm.solve(np.full(9, np.nan), np.zeros(3), window(SMALL, 0.0, cfg.dt_s, 15))


def test_warm_start_switches_from_the_lmpc_in_flight_without_a_bump() -> None:
    """3 s of LMPC along Lissajous (2), then the NMPC takes over at the same tick from the LMPC's plan."""
    ref_fn = mission_reference("lissajous_2")
    force = np.array([0.5, -0.3, 0.2])
    lmpc = LinearMpc(MODEL, MpcConfig())
    res = fly(lmpc, MODEL, TRUTH, ref_fn, on_reference(ref_fn, yaw=0.6), duration_s=3.0, ext_force_enu_n=force)
    x0 = np.array([*res.pos_enu_m[-1], *res.vel_enu_mps[-1], *res.att_rad[-1]])
    d = closed_loop.equivalent_disturbance(MODEL, TRUTH, x0, res.outputs[-2].thrust_n, force)
    last = res.outputs[-1]
    nm = NonlinearMpc(MODEL, NMPC_CFG)
    nm.warm_start(None, last.predicted_inputs, dt_s=lmpc.dt_s, yaw_cmd_rad=float(last.att_cmd_rad[2]))
    out = nm.solve(x0, d, window(ref_fn, res.t_s[-1], nm.dt_s, nm.horizon_steps))
    assert out.status == "solved" and out.info["guess"] == "warm_start" and out.info["sqp_iterations"] == 1
    # the LMPC's own command moves ~1e-3 rad per tick here; the switch moves it less than that
    step_lmpc = np.abs(last.att_cmd_rad - res.outputs[-2].att_cmd_rad).max()
    assert np.abs(out.att_cmd_rad - last.att_cmd_rad).max() < max(2e-3, 2.0 * step_lmpc)
    assert out.att_cmd_rad[2] == pytest.approx(0.6)  # the yaw command continues (the vehicle sits at k_yaw 0.6)
    assert abs(out.thrust_n - last.thrust_n) < 0.02
    # without the yaw seed the NMPC would restart the yaw at the measured heading: a visible step
    assert abs(x0[8] - 0.6) > 0.01


def test_warm_start_turns_the_lmpc_plan_into_the_guess_it_stands_for() -> None:
    """The heading-free LMPC plan, resampled to 20 Hz and rotated to yaw 0.6, replays to the same commands."""
    t0, yaw = 4.0, 0.6
    x0 = on_reference(SMALL, t0, yaw) + np.array([0.1, -0.08, 0.05, 0.1, 0.05, -0.05, 0.02, -0.02, 0.0])
    d = np.array([0.3, -0.2, 0.1])
    lmpc = LinearMpc(MODEL, MpcConfig())
    plan = lmpc.solve(x0, d, window(SMALL, t0, lmpc.dt_s, lmpc.horizon_steps)).predicted_inputs
    nm = NonlinearMpc(MODEL, NMPC_CFG)
    resampled = plan[::2][: nm.horizon_steps]  # 40 Hz -> 20 Hz, zero-order hold
    xi0 = np.array([*x0[:8]])
    states, inputs = nm.guess_from_plan(None, resampled, xi0, d, yaw)
    lim = nm.limits
    for k in range(nm.horizon_steps):  # replaying the guess's inputs at its states gives the plan's commands
        att = np.array([states[k, 6], states[k, 7], yaw])
        att_cmd, thrust, _ = command_from_plan_input(MODEL, lim, resampled[k], att, yaw)
        np.testing.assert_allclose(inputs[k, :2], att_cmd[:2], atol=1e-12)
        assert inputs[k, 2] == pytest.approx(thrust, abs=1e-9) or not lim.min_thrust_n < thrust < lim.max_thrust_n
        np.testing.assert_allclose(states[k + 1], numpy_step(MODEL, states[k], inputs[k], d, yaw, nm.dt_s), atol=1e-9)
    # and warm_start hands exactly that guess to the next solve
    nm.warm_start(None, plan, dt_s=lmpc.dt_s)
    assert nm._pending is not None and np.array_equal(nm._pending[1], resampled)
    out = nm.solve(x0, d, window(SMALL, t0, nm.dt_s, nm.horizon_steps))
    assert out.status == "solved" and out.info["guess"] == "warm_start"
    # a state seed (heading-free, e.g. the LMPC's prediction) is accepted too
    seeded = NonlinearMpc(MODEL, NMPC_CFG)
    seeded.warm_start(np.column_stack([out.predicted_pos_enu_m, np.zeros((31, 5))]), out.predicted_inputs)
    assert seeded.solve(x0, d, window(SMALL, t0, nm.dt_s, nm.horizon_steps)).status == "solved"


def test_compiled_and_virtual_machine_solve_alike() -> None:
    if not HAS_COMPILER:
        pytest.skip("no C compiler")
    outs = []
    for compiled in (True, False):
        nm = NonlinearMpc(MODEL, NMPC_CFG, compiled=compiled)
        assert nm.prediction.compiled is compiled and nm._qp.compiled is compiled
        outs.append(nm.solve(on_reference(SMALL, 1.0, 0.3), np.array([0.2, 0.1, 0.0]), window(SMALL, 1.0, 0.05, 30)))
    np.testing.assert_allclose(outs[0].predicted_inputs, outs[1].predicted_inputs, atol=1e-9)


def test_bad_inputs_name_the_field() -> None:
    nm = NonlinearMpc(MODEL, MpcConfig(rate_hz=20.0, horizon_steps=10))
    ref = window(SMALL, 0.0, nm.dt_s, 10)
    x0 = on_reference(SMALL)
    with pytest.raises(ValueError, match="dist_enu_n"):
        nm.solve(x0, np.array([0.0, np.inf, 0.0]), ref)
    with pytest.raises(ValueError, match=r"ReferenceWindow\.t_s"):
        nm.solve(x0, np.zeros(3), window(SMALL, 0.0, nm.dt_s, 5))
    with pytest.raises(ValueError, match=r"ReferenceWindow\.t_s"):
        nm.solve(x0, np.zeros(3), window(SMALL, 0.0, 0.025, 10))
    with pytest.raises(ValueError, match="inputs"):
        nm.warm_start(None, np.zeros((10, 2)))
    with pytest.raises(ValueError, match="inputs"):
        nm.warm_start(None, np.full((10, 3), np.nan))
    with pytest.raises(ValueError, match="states"):
        nm.warm_start(np.zeros((5, 8)), np.zeros((10, 3)))
    with pytest.raises(ValueError, match="dt_s"):
        nm.warm_start(None, np.zeros((10, 3)), dt_s=-1.0)
    with pytest.raises(ValueError, match="max_sqp_iterations"):
        NonlinearMpc(MODEL, max_sqp_iterations=0)
    with pytest.raises(ValueError, match="max_tilt_rad"):
        NonlinearMpc(MODEL, MpcConfig(max_tilt_rad=1.2))
    out = nm.solve(x0, np.zeros(3), ref)  # still usable after the rejected calls
    assert out.status == "solved"


# --- the QP's fixed scaling ---------------------------------------------------------------------------------


def flown_qp(cfg: MpcConfig = NMPC_CFG) -> tuple[NonlinearMpc, np.ndarray]:
    """An NMPC a few seconds into Lissajous (2) with a side wind, its QP assembled at the next guess; -> (nm, y)."""
    nm = NonlinearMpc(MODEL, cfg)
    ref_fn = mission_reference("lissajous_2")
    fly(nm, MODEL, TRUTH, ref_fn, on_reference(ref_fn), duration_s=3.0, ext_force_enu_n=np.array([0.6, -0.4, 0.2]))
    states, inputs = nm.solution
    qp, y = nm._qp, nm._guess.duals
    assert qp.assemble(states, inputs, y)  # the parameters of the last solve are still set
    return nm, y


def test_scaled_qp_solves_the_qp_osqp_scales_itself() -> None:
    """OSQP gets the QP already scaled (its scaling fixed at set-up); solved tightly, that is the same QP as the
    unscaled one OSQP equilibrates itself on every call: same primal and dual solution."""
    import osqp

    nm, y = flown_qp()
    qp = nm._qp
    p, q, a, lo, hi = qp.problem()
    qp.solver.update_settings(eps_abs=1e-10, eps_rel=1e-10, max_iter=200_000, polishing=True)
    z, y_ours, status, _ = qp.solve(y)
    assert status == "solved"
    ref = osqp.OSQP()
    ref.setup(p, q, a, lo, hi, verbose=False, eps_abs=1e-10, eps_rel=1e-10, max_iter=200_000, polishing=True,
              scaling=10)
    res = ref.solve(raise_error=True)
    assert res.info.status == "solved"
    np.testing.assert_allclose(z, res.x, atol=1e-6)
    np.testing.assert_allclose(y_ours, res.y, atol=1e-5 * max(1.0, np.abs(res.y).max()))
    # and the tree's own solution of the tick was that QP's solution to OSQP's default accuracy
    assert np.max(np.abs(nm._qp.dev - z)) < 0.05


def test_ruiz_equilibration_balances_the_kkt_columns() -> None:
    """After the passes every column of the scaled KKT matrix [P A'; A 0] has an infinity norm near 1 (Ruiz),
    where the unscaled one spans orders of magnitude; the cost scale c keeps P's mean column norm <= 1."""
    nm, _ = flown_qp()
    p, q, a, _, _ = nm._qp.problem()
    full_p = p + sp.triu(p, 1).T

    def col_norms(d: np.ndarray, e: np.ndarray, c: float) -> np.ndarray:
        ps = sp.diags(d) @ full_p @ sp.diags(d) * c
        as_ = sp.diags(e) @ a @ sp.diags(d)
        kkt = sp.bmat([[ps, as_.T], [as_, None]]).tocsc()
        return np.asarray(abs(kkt).max(axis=0).todense()).ravel()

    ones_d, ones_e = np.ones(p.shape[0]), np.ones(a.shape[0])
    before = col_norms(ones_d, ones_e, 1.0)
    d, e, c = ruiz_equilibration(p, a, q, 10)
    after = col_norms(d, e, 1.0)
    assert before.max() / before.min() > 100.0
    assert after.max() < 1.5 and after.min() > 0.5
    assert 0.0 < c <= 1.0
    assert np.array_equal(ruiz_equilibration(p, a, q, 0)[0], ones_d)  # no passes: no scaling


def test_shifted_duals_gather_equals_the_generic_shift() -> None:
    qp = NonlinearMpc(MODEL, MpcConfig(rate_hz=20.0, horizon_steps=10))._qp
    y = np.random.default_rng(3).normal(size=qp.m)
    for steps in (1, 2, 9):
        np.testing.assert_array_equal(qp.shift_duals(y, steps), shift_stages(y, qp._y_blocks, steps, np.empty(qp.m)))
    # the nominal bounds (the common case, cached) are those of a state inside every limit
    lim = qp.limits
    inside, fast = np.zeros(8), np.zeros(8)
    fast[3] = 2.0 * lim.max_speed_mps
    nominal, relaxed = qp.bounds(inside), qp.bounds(fast)
    np.testing.assert_array_equal(nominal.speed_mps, np.full(3, lim.max_speed_mps))
    assert relaxed.speed_mps[0] == fast[3] and relaxed.state_tilt_max == nominal.state_tilt_max


@pytest.mark.parametrize("horizon_steps", [2, 12])  # N = 1 never shifts (the guess would be all new)
def test_native_shift_equals_the_numpy_shift(horizon_steps: int) -> None:
    """The usual tick's guess (one native call from the kept solution) is the numpy path's, to the bit."""
    nm = NonlinearMpc(MODEL, MpcConfig(rate_hz=20.0, horizon_steps=horizon_steps))
    ref_fn = lissajous((1.0, 0.8, 0.3), (0.9, 1.3, 0.7), (0.0, 0.0, 1.5))
    x = np.array([0.1, -0.1, 1.4, 0.2, 0.1, 0.0, 0.05, -0.03, 0.2])
    dist = np.array([0.3, -0.2, 0.1])
    dt = nm.dt_s
    for k in range(6):  # kept solutions from real solves (the first one cold)
        out = nm.solve(x + 0.01 * k, dist, window(ref_fn, k * dt, dt, horizon_steps))
        assert out.status == "solved"
    g = nm._guess
    assert g is not None and g.states is nm._kept_states
    ref = window(ref_fn, 6 * dt, dt, horizon_steps)
    nm._x0[:] = x
    xi_ref, u_ref = nm.reference(ref, dist, g.yaw_rad)
    copy = type(g)(g.states.copy(), g.inputs.copy(), g.yaw_rad, g.t0_s, g.duals.copy())  # not kept: numpy path
    nm._guess = copy
    slow, source = nm._prepare_guess(nm._xi0, nm._ref_dist, g.yaw_rad, 6 * dt, xi_ref, u_ref)
    slow_states, slow_inputs, slow_duals = slow.states.copy(), slow.inputs.copy(), slow.duals.copy()
    assert source == "shifted"
    nm._guess = g
    for arr in nm._qp.guess_arrays:
        arr.fill(np.nan)  # everything the native call leaves would show
    fast, source = nm._prepare_guess(nm._xi0, nm._ref_dist, g.yaw_rad, 6 * dt, xi_ref, u_ref)
    assert source == "shifted"
    np.testing.assert_array_equal(fast.states, slow_states)
    np.testing.assert_array_equal(fast.inputs, slow_inputs)
    np.testing.assert_array_equal(fast.duals, slow_duals)
    np.testing.assert_array_equal(fast.states[0], nm._xi0)
    # the kept solution is a copy: solving on leaves ``solution`` a snapshot
    kept = nm.solution
    assert kept is not None
    nm.solve(x, dist, window(ref_fn, 7 * dt, dt, horizon_steps))
    assert not np.array_equal(kept[0], nm.solution[0])

"""The LMPC past its feasible set (issue 15): soft state limits that keep the QP solvable from any state, the
tilt rows the command octagon implies left out, rho from the multipliers, and the forced LMPC on a circle far
beyond its small-angle tilt bound, which must lag the reference within its limits (bench/bench_lmpc_beyond.py).
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.control.closed_loop import lissajous, window
from companion.control.commands import within_limits
from companion.control.linear_model import HoverLinearModel
from companion.control.lmpc import RHO_PLATEAU, LinearMpc
from companion.control.types import MpcConfig, QpSettings, ReferenceWindow
from companion.model.small_angle import small_angle_tilt_rad
from companion.model.state_layout import MPC_INPUT, MPC_STATE
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel, load_vehicle_model

ROOT = Path(__file__).resolve().parents[2]
MODEL = load_vehicle_model("default_quad")
SMALL_ANGLE = small_angle_tilt_rad()
TIGHT = QpSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=200_000, polish=True, alpha=1.6, rho=0.1)
LISSAJOUS = lissajous(amp_m=(1.4, 0.25, 0.1), omega_radps=(0.5, 1.0, 0.5), center_m=(0.0, 0.0, 1.5))


def quad(roll_tau_s: float = 0.12, pitch_tau_s: float = 0.12, drag: float = 0.25) -> VehicleModel:
    return VehicleModel(
        name="test_quad",
        mass_kg=1.55,
        hover_thrust=0.6,
        roll={"tau_s": roll_tau_s, "gain": 1.0},
        pitch={"tau_s": pitch_tau_s, "gain": 1.0},
        yaw={"tau_s": 0.3, "gain": 1.0},
        drag_lin_n_per_mps=(drag, drag, drag),
        limits={"max_tilt_rad": 0.6, "max_thrust_n": 25.0},
    )


def circle_window(t0_s: float, cfg: MpcConfig, a_mps2: float, radius_m: float = 1.0) -> ReferenceWindow:
    """A circle at centripetal acceleration ``a_mps2`` around (0, 0, 1.5), sampled at the controller's grid."""
    w = math.sqrt(a_mps2 / radius_m)
    t = t0_s + cfg.dt_s * np.arange(cfg.horizon_steps + 1)
    c, s = np.cos(w * t), np.sin(w * t)
    z = np.zeros_like(t)
    pos = np.stack([radius_m * c, radius_m * s, z + 1.5], axis=1)
    vel = np.stack([-radius_m * w * s, radius_m * w * c, z], axis=1)
    acc = np.stack([-a_mps2 * c, -a_mps2 * s, z], axis=1)
    return ReferenceWindow(t_s=t, pos_enu_m=pos, vel_enu_mps=vel, acc_enu_mps2=acc)


def plan_attitudes(mpc: LinearMpc, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """The plan's heading-free attitudes at stages 1..N, from the measured one (yaw 0) through the model."""
    lin = mpc.lin
    att = np.array(x0[6:8], dtype=float)
    out = []
    for u in inputs:
        att = lin.a[MPC_STATE.att, MPC_STATE.att] @ att + lin.b[MPC_STATE.att, :] @ u
        out.append(att)
    return np.array(out)


# --- the QP from states beyond the limits -----------------------------------------------------------------

BEYOND = {
    "above the speed limit": [0.0, 0.0, 1.5, 12.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    "at the speed limit, tilt accelerating": [0.0, 0.0, 1.5, 10.0, 0.0, 0.0, 0.0, 0.6, 0.0],
    "both axes at the limit, tilted on": [0.0, 0.0, 1.5, 10.0, -10.0, 0.0, 0.4, 0.4, 0.0],
    "tilt four times the bound": [0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.6, -0.6, 0.0],
    "climbing above the speed limit": [0.0, 0.0, 1.5, 0.0, 0.0, 10.5, 0.0, 0.0, 0.0],
}


@pytest.mark.parametrize("formulation", ["sparse", "condensed"])
@pytest.mark.parametrize("name", list(BEYOND))
def test_a_state_far_beyond_the_limits_gives_a_solved_qp(name: str, formulation: str) -> None:
    """Hard, the speed rows were infeasible at the limit with the tilt accelerating; now every such state gives a
    solved QP whose plan brakes within the input limits, and none of it is a penalty the plan could avoid."""
    cfg = MpcConfig(max_tilt_rad=SMALL_ANGLE, qp=QpSettings(max_iter=4000))
    mpc = LinearMpc(MODEL, cfg, formulation)
    x0 = np.array(BEYOND[name])
    out = mpc.solve(x0, np.zeros(3), ReferenceWindow.hover(np.array([0.0, 0.0, 1.5]), cfg.horizon_steps, cfg.dt_s))
    assert out.status == "solved", f"{out.status} after {out.solver_iterations}"
    lim = cfg.limits(MODEL)
    assert within_limits(lim, out.att_cmd_rad, out.thrust_n, out.thrust_norm)
    plan = out.predicted_inputs
    assert np.hypot(plan[:, 0], plan[:, 1]).max() <= lim.max_tilt_rad + 1e-3
    assert mpc.state_violation() == 0.0 and "state_violation" not in out.info
    v0 = x0[3:6]
    if np.abs(v0).max() > 9.0:  # the plan brakes: its speed along the fastest axis falls over the horizon
        axis = int(np.argmax(np.abs(v0)))
        speed = np.abs(np.diff(out.predicted_pos_enu_m[:, axis])) / cfg.dt_s
        assert speed[-1] < speed[0] - 1.0


def test_the_formerly_infeasible_wind_case_flies_against_the_wind() -> None:
    """A wind stronger than the tilt limit can resist, at the speed limit (tests/companion/test_fallback.py's infeasible
    QP): the plan now holds the full tilt against it, a solved QP, no fallback needed."""
    model = quad()
    cfg = MpcConfig(horizon_steps=12, max_speed_mps=0.5)
    mpc = LinearMpc(model, cfg)
    wind = np.array([3.0 * model.mass_kg * GRAVITY_MPS2 * np.tan(0.6), 0.0, 0.0])
    x0 = np.array([0.0, 0.0, 1.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    out = mpc.solve(x0, wind, ReferenceWindow.hover(x0[:3], 12, cfg.dt_s))
    assert out.status == "solved"
    bound = cfg.limits(model).max_tilt_rad * math.cos(math.pi / 8.0)  # the octagon's face
    assert out.predicted_inputs[0, 1] == pytest.approx(-bound, abs=1e-3)  # pitch against the +x wind


def test_a_violation_the_plan_cannot_avoid_is_priced_and_reported() -> None:
    """Low drag, both horizontal axes at the limit and tilted on: no braking keeps both within (the command
    octagon cannot brake both axes with its full face), so a slack is active: the least violation, reported."""
    model = quad(drag=0.01)
    cfg = MpcConfig(horizon_steps=30, max_speed_mps=3.0, qp=TIGHT)
    x0 = np.array([0.0, 0.0, 1.5, 3.0, -3.0, 0.0, 0.35, 0.35, 0.0])
    ref = ReferenceWindow.hover(np.array([5.0, -5.0, 1.5]), 30, cfg.dt_s)
    outs, violations = [], []
    for formulation in ("sparse", "condensed"):
        mpc = LinearMpc(model, cfg, formulation)
        out = mpc.solve(x0, np.zeros(3), ref)
        assert out.status == "solved"
        outs.append(out)
        violations.append(mpc.state_violation())
        assert out.info["state_violation"] == violations[-1]
    assert 0.005 < violations[0] < 0.05  # a few cm/s at 3 m/s
    assert violations[0] == pytest.approx(violations[1], rel=1e-3)
    np.testing.assert_allclose(outs[0].predicted_inputs, outs[1].predicted_inputs, atol=1e-4)


# --- the slack is 0 whenever the limits can be met ----------------------------------------------------------


@pytest.mark.parametrize("formulation", ["sparse", "condensed"])
def test_the_slack_is_zero_when_the_limits_can_be_met(formulation: str) -> None:
    """Along a Lissajous, on a circle far past the tilt bound, and at a 1 m/s speed limit towards a reference 3 m
    away (its speed rows bind, multipliers ~540, below soft_l1): every slack stays within the solver's
    tolerance, the exact penalty leaves the hard solution. (Further away the multipliers pass soft_l1, ~270 per
    metre, and the quadratic term lets the plan exceed the limit by (y - soft_l1) / soft_l2: 1.7 mm/s at 10 m.)"""
    base = MpcConfig(horizon_steps=30, max_tilt_rad=SMALL_ANGLE, qp=QpSettings(max_iter=4000))
    cases = [
        (base, [1.4, 0.0, 1.5, 0.0, 0.7, 0.0], lambda cfg: window(LISSAJOUS, 0.0, cfg.dt_s, cfg.horizon_steps)),
        (base, [1.0, 0.0, 1.5, 0.0, 2.1, 0.0], lambda cfg: circle_window(0.0, cfg, 4.4)),
        (replace(base, max_speed_mps=1.0), [0.0, 0.0, 1.5, 1.0, 0.0, 0.0],
         lambda cfg: ReferenceWindow.hover(np.array([3.0, 0.0, 1.5]), cfg.horizon_steps, cfg.dt_s)),
    ]
    for cfg, pv, ref_of in cases:
        x = np.array([*pv, 0.0, 0.0, 0.0])
        mpc = LinearMpc(MODEL, cfg, formulation)
        ref = ref_of(cfg)
        for _ in range(3):  # warm-started ticks
            out = mpc.solve(x, np.zeros(3), ref)
        assert out.status == "solved", f"{out.status} after {out.solver_iterations}"
        assert mpc.state_violation() == 0.0 and "state_violation" not in out.info
    speed = np.abs(np.diff(out.predicted_pos_enu_m[:, 0])) / cfg.dt_s
    assert speed.max() == pytest.approx(1.0, abs=1e-3)  # the last case's speed rows bind


# --- the QP's forms and rows ----------------------------------------------------------------------------------


@pytest.mark.parametrize("model", [quad(), quad(roll_tau_s=0.10, pitch_tau_s=0.16)], ids=["symmetric", "asymmetric"])
def test_sparse_and_condensed_agree_past_the_tilt_bound(model: VehicleModel) -> None:
    """Same soft QP, two forms, with the tilt saturated and the measured tilt beyond the bound; the asymmetric
    attitude keeps its (soft) state tilt rows, the symmetric one needs none."""
    cfg = MpcConfig(horizon_steps=30, qp=TIGHT, max_tilt_rad=0.2, qp_solver="osqp")  # the forms, on one solver
    x0 = np.array([1.0, 0.0, 1.5, 0.0, 1.5, 0.0, 0.35, -0.3, 0.4])
    ref = circle_window(0.0, cfg, 4.4)
    outs = [LinearMpc(model, cfg, form).solve(x0, np.zeros(3), ref) for form in ("condensed", "sparse")]
    for out in outs:
        assert out.status == "solved"
    np.testing.assert_allclose(outs[0].predicted_inputs, outs[1].predicted_inputs, atol=2e-5)
    np.testing.assert_allclose(outs[0].predicted_pos_enu_m, outs[1].predicted_pos_enu_m, atol=2e-5)
    assert np.hypot(outs[1].predicted_inputs[:, 0], outs[1].predicted_inputs[:, 1]).max() > 0.19  # saturated


def test_the_state_tilt_rows_left_out_are_met_by_the_plan() -> None:
    """With roll and pitch alike the command octagon implies the state's: its rows are left out of the QP, and a
    tilt-saturated plan's attitude still stays inside the gain-scaled octagon; unlike axes keep them."""
    assert len(LinearMpc(quad(), MpcConfig(horizon_steps=10))._cons.kept) == 3
    assert len(LinearMpc(quad(roll_tau_s=0.10, pitch_tau_s=0.16), MpcConfig(horizon_steps=10))._cons.kept) == 7
    cfg = MpcConfig(max_tilt_rad=SMALL_ANGLE, qp_solver="osqp")  # OSQP's rho rule (osqp+hpipm hands over instead)
    mpc = LinearMpc(MODEL, cfg)
    x0 = np.array([1.0, 0.0, 1.5, 0.0, 2.1, 0.0, 0.0, 0.0, 0.0])
    for k in range(20):
        out = mpc.solve(x0, np.zeros(3), circle_window(k * cfg.dt_s, cfg, 8.2))
    assert out.status == "solved"
    att = plan_attitudes(mpc, x0, out.predicted_inputs)
    cons = mpc._cons
    faces = np.abs(att @ cons.cx[3:, MPC_STATE.att].T)
    assert faces.max() <= cons.ux[3] + 1e-4
    assert faces.max() >= 0.95 * cons.ux[3]  # the plan rides the bound


def test_rho_follows_the_tilt_multipliers() -> None:
    """Saturated, rho rises to its plateau (ADMM's best there, ~10); back in hover, to the set-up rho."""
    cfg = MpcConfig(max_tilt_rad=SMALL_ANGLE, qp_solver="osqp")  # OSQP's rho rule (osqp+hpipm hands over instead)
    mpc = LinearMpc(MODEL, cfg)
    x0 = np.array([1.0, 0.0, 1.5, 0.0, 2.1, 0.0, 0.0, 0.0, 0.0])
    for k in range(10):
        mpc.solve(x0, np.zeros(3), circle_window(k * cfg.dt_s, cfg, 4.4))
    assert mpc._qp._rho >= 0.5 * RHO_PLATEAU
    hover = ReferenceWindow.hover(x0[:3], cfg.horizon_steps, cfg.dt_s)
    x_hover = np.array([*x0[:3], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    for _ in range(10):
        out = mpc.solve(x_hover, np.zeros(3), hover)
    assert out.status == "solved" and mpc._qp._rho == cfg.qp.rho
    mpc.reset()
    assert mpc._qp._rho == cfg.qp.rho


def test_the_osqp_rho_policy_gives_the_same_plan() -> None:
    """``lmpc_rho`` changes how OSQP gets there, not where: the same QP, the same solution."""
    x0 = np.array([1.0, 0.0, 1.5, 0.0, 2.1, 0.0, 0.05, 0.0, 0.0])
    outs = []
    for policy in ("duals", "osqp"):
        cfg = MpcConfig(horizon_steps=30, max_tilt_rad=SMALL_ANGLE, qp=TIGHT, lmpc_rho=policy)
        outs.append(LinearMpc(MODEL, cfg).solve(x0, np.zeros(3), circle_window(0.0, cfg, 4.4)))
    assert outs[0].status == outs[1].status == "solved"
    np.testing.assert_allclose(outs[0].predicted_inputs, outs[1].predicted_inputs, atol=2e-5)


def test_linear_model_attitude_gain_is_the_zoh_gain() -> None:
    """The implied-rows argument's b = k (1 - a) holds for the discretised attitude of every axis."""
    lin = HoverLinearModel.build(quad(roll_tau_s=0.10, pitch_tau_s=0.16), 0.025)
    a, b = np.diag(lin.a[MPC_STATE.att, MPC_STATE.att]), np.diag(lin.b[MPC_STATE.att, MPC_INPUT.att_cmd])
    np.testing.assert_allclose(b, 1.0 * (1.0 - a), rtol=1e-12)


# --- the forced LMPC past its set, lockstep on the plant ------------------------------------------------------


def _bench():
    spec = importlib.util.spec_from_file_location("bench_lmpc_beyond", ROOT / "bench" / "bench_lmpc_beyond.py")
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_forced_lmpc_on_a_circle_past_its_set_lags_within_its_limits(tmp_path: Path) -> None:
    """4.4 m/s^2 on a 1 m circle, 3 times the LMPC's 1.39 m/s^2: ~8 s of track, lockstep on the plant. The LMPC
    flies the smaller circle its tilt allows (lagging the reference, ~0.7 m of error, the floor its limits set)
    with every QP solved: no infeasible status, no fallback, and never more than 0.5 m outside the reference's
    bounding box (before the fix the issue saw it leave the room)."""
    bench = _bench()
    row = bench.fly_one(4.4, 2.67, tmp_path)
    assert row["rc"] == 0 and row.get("complete"), row
    assert row["infeasible"] == 0 and row["rejected"] == 0 and row["fallbacks"] == 0, row
    floor_m = 1.0 - row["r_ss"]  # the error of the steady circle the tilt bound allows
    assert 0.8 * floor_m < row["rmse_cm"] / 100.0 < floor_m + 0.15, row
    assert row["max_cm"] / 100.0 < floor_m + 0.35, row
    assert row["outside_cm"] < 50.0, row

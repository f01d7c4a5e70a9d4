"""The fallback chain: shifted plan -> LQR hover -> level hover, forced by real solver failures."""

from __future__ import annotations

import numpy as np
import pytest

from companion.control.closed_loop import fly, lissajous, window
from companion.control.commands import within_limits
from companion.control.fallback import FallbackChain
from companion.control.lmpc import LinearMpc
from companion.control.types import ControlOutput, MpcConfig, ReferenceWindow
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel

N = 12
LISSAJOUS = lissajous(amp_m=(1.4, 0.25, 0.1), omega_radps=(0.5, 1.0, 0.5), center_m=(0.0, 0.0, 1.5))


def make_model() -> VehicleModel:
    return VehicleModel(
        name="test_quad",
        mass_kg=1.55,
        hover_thrust=0.6,
        roll={"tau_s": 0.12, "gain": 1.0},
        pitch={"tau_s": 0.12, "gain": 1.0},
        yaw={"tau_s": 0.3, "gain": 1.0},
        drag_lin_n_per_mps=(0.25, 0.25, 0.3),
        limits={"max_tilt_rad": 0.6, "max_thrust_n": 25.0},
    )


MODEL = make_model()


def chain(**cfg_kw: object) -> tuple[FallbackChain, LinearMpc, MpcConfig]:
    cfg = MpcConfig(horizon_steps=N, solve_budget_fraction=cfg_kw.pop("solve_budget_fraction", 100.0), **cfg_kw)
    mpc = LinearMpc(MODEL, cfg)
    return FallbackChain(mpc, MODEL, cfg), mpc, cfg


def state(t: float, yaw: float = 0.3) -> np.ndarray:
    pos, vel, _ = LISSAJOUS(np.array(t))
    return np.array([*pos, *vel, 0.02, -0.01, yaw])


def assert_valid(out: ControlOutput, cfg: MpcConfig) -> None:
    assert out.is_finite
    assert within_limits(cfg.limits(MODEL), out.att_cmd_rad, out.thrust_n, out.thrust_norm)


def test_primary_ok_counts_level_zero() -> None:
    fc, _, cfg = chain()
    for k in range(5):
        out = fc.solve(state(k * cfg.dt_s), np.zeros(3), window(LISSAJOUS, k * cfg.dt_s, cfg.dt_s, N))
        assert out.fallback_level == 0 and out.fallback_reason == "" and out.controller == "lmpc"
        assert_valid(out, cfg)
    assert fc.counts == {0: 5, 1: 0, 2: 0, 3: 0}


def test_max_iter_replays_the_shifted_plan_until_it_runs_out_then_lqr() -> None:
    fc, mpc, cfg = chain()
    dt = cfg.dt_s
    x_good = state(0.0)
    good = fc.solve(x_good, np.zeros(3), window(LISSAJOUS, 0.0, dt, N))
    assert good.fallback_level == 0
    mpc.update_qp_settings(max_iter=1)
    levels = []
    for k in range(1, N + 3):
        # a state offset from the reference keeps the QP from converging in one iteration
        x = state(k * dt) + np.array([0.3, -0.2, 0.1, 0, 0, 0, 0, 0, 0])
        out = fc.solve(x, np.zeros(3), window(LISSAJOUS, k * dt, dt, N))
        # one ADMM iteration: OSQP stops at max_iter (and may call the iterate "solved inaccurate")
        assert out.status in ("max_iter", "solved_inaccurate")
        assert f"status {out.status}" in out.fallback_reason
        assert_valid(out, cfg)
        levels.append(out.fallback_level)
        if out.fallback_level == 1:
            assert f"plan step {k}/{N}" in out.fallback_reason
            # the replayed input is the stored plan's k-th (tilt in hf, rotated by the current yaw)
            plan_tilt = np.hypot(*good.predicted_inputs[k, :2])
            assert np.hypot(*out.att_cmd_rad[:2]) == pytest.approx(plan_tilt, abs=1e-9)
            assert out.att_cmd_rad[2] == pytest.approx(good.att_cmd_rad[2])  # yaw held
    assert levels == [1] * (N - 1) + [2] * 3
    assert fc.counts == {0: 1, 1: N - 1, 2: 3, 3: 0}
    # the solver recovers: back to level 0, with a fresh plan
    mpc.update_qp_settings(max_iter=4000)
    out = fc.solve(state(0.5), np.zeros(3), window(LISSAJOUS, 0.5, dt, N))
    assert out.fallback_level == 0 and fc.counts[0] == 2


def test_nan_position_replays_the_plan_on_the_known_attitude() -> None:
    fc, _, cfg = chain()
    fc.solve(state(0.0), np.zeros(3), window(LISSAJOUS, 0.0, cfg.dt_s, N))
    bad = state(cfg.dt_s)
    bad[2] = np.nan
    out = fc.solve(bad, np.zeros(3), window(LISSAJOUS, cfg.dt_s, cfg.dt_s, N))
    assert out.fallback_level == 1 and "x0" in out.fallback_reason
    assert_valid(out, cfg)


def test_nan_state_goes_to_level_hover_with_yaw_held() -> None:
    fc, _, cfg = chain()
    good = fc.solve(state(0.0, yaw=0.9), np.zeros(3), window(LISSAJOUS, 0.0, cfg.dt_s, N))
    out = fc.solve(np.full(9, np.nan), np.zeros(3), window(LISSAJOUS, cfg.dt_s, cfg.dt_s, N))
    assert out.fallback_level == 3
    assert "exception" in out.fallback_reason and "x0" in out.fallback_reason
    assert out.att_cmd_rad == pytest.approx([0.0, 0.0, good.att_cmd_rad[2]])
    assert out.thrust_n == pytest.approx(MODEL.mass_kg * GRAVITY_MPS2)
    assert out.thrust_norm == pytest.approx(MODEL.hover_thrust)
    assert_valid(out, cfg)
    assert fc.counts == {0: 1, 1: 0, 2: 0, 3: 1}


def test_nan_disturbance_uses_the_plan_then_lqr_without_it() -> None:
    fc, _, cfg = chain()
    fc.solve(state(0.0), np.zeros(3), window(LISSAJOUS, 0.0, cfg.dt_s, N))
    out = fc.solve(state(cfg.dt_s), np.array([np.nan, 0.0, 0.0]), window(LISSAJOUS, cfg.dt_s, cfg.dt_s, N))
    assert out.fallback_level == 1 and "dist_enu_n" in out.fallback_reason
    assert_valid(out, cfg)
    fc2, _, cfg2 = chain()
    out = fc2.solve(state(0.0), np.array([np.nan, 0.0, 0.0]), window(LISSAJOUS, 0.0, cfg2.dt_s, N))
    assert out.fallback_level == 2 and "disturbance ignored" in out.fallback_reason
    assert_valid(out, cfg2)


def test_bad_reference_is_an_exception_caught_by_the_chain() -> None:
    fc, _, cfg = chain()
    short = window(LISSAJOUS, 0.0, cfg.dt_s, N - 4)
    out = fc.solve(state(0.0), np.zeros(3), short)
    assert out.fallback_level == 2  # no plan yet: LQR hover
    assert "ReferenceWindow.t_s" in out.fallback_reason
    assert out.status == "error"
    assert_valid(out, cfg)


def test_zero_budget_holds_position_with_the_lqr() -> None:
    """Every solve is 'too slow': the LQR hover catches a vehicle moving at 1 m/s and holds it."""
    fc, _, cfg = chain(solve_budget_fraction=0.0)
    x0 = np.array([0.0, 0.0, 1.5, 1.0, -0.5, 0.3, 0.0, 0.0, 0.4])
    force = np.array([0.8, -0.5, 0.3])  # known wind: the LQR trims against it
    res = fly(fc, MODEL, MODEL, LISSAJOUS, x0, duration_s=8.0, ext_force_enu_n=force, physics_dt_s=0.005)
    for out in res.outputs:
        assert out.fallback_level == 2 and "over budget" in out.fallback_reason
        assert_valid(out, cfg)
    assert fc.counts[2] == len(res.outputs)
    hold = x0[:3]
    assert np.linalg.norm(res.pos_enu_m[-1] - hold) < 5e-3
    assert np.linalg.norm(res.vel_enu_mps[-1]) < 5e-3
    assert np.linalg.norm(res.pos_enu_m - hold, axis=1).max() < 1.0  # it stopped, it did not fly away


def test_a_wind_beyond_the_tilt_limit_at_the_speed_limit_needs_no_fallback() -> None:
    """Once an infeasible QP (the hard speed rows could not hold against this wind) and a fallback; the soft
    state rows (docs/lmpc.md) keep it solvable: the plan leans fully into the wind, at the tilt limit."""
    fc, mpc, cfg = chain(max_speed_mps=0.5)
    m_g = MODEL.mass_kg * GRAVITY_MPS2
    wind = np.array([3.0 * m_g * np.tan(0.6), 0.0, 0.0])
    x0 = np.array([0.0, 0.0, 1.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    out = mpc.solve(x0, wind, ReferenceWindow.hover(x0[:3], N, cfg.dt_s))
    assert out.status in cfg.accepted_statuses, out.status
    out = fc.solve(x0, wind, ReferenceWindow.hover(x0[:3], N, cfg.dt_s))
    assert out.fallback_level == 0 and out.fallback_reason == "", out.fallback_reason
    assert_valid(out, cfg)
    limits = cfg.limits(MODEL)
    assert np.hypot(*out.att_cmd_rad[:2]) == pytest.approx(limits.max_tilt_rad, rel=0.1)  # all it has
    # leaning against the wind (+x, east): the thrust's horizontal part points west
    assert out.att_cmd_rad[1] < -0.5 * limits.max_tilt_rad, out.att_cmd_rad


@pytest.mark.parametrize("x0", [np.zeros(8), "not a state", None, np.full(9, np.inf)])
def test_garbage_state_never_crashes(x0: object) -> None:
    fc, _, cfg = chain()
    out = fc.solve(x0, np.zeros(3), window(LISSAJOUS, 0.0, cfg.dt_s, N))  # type: ignore[arg-type]
    assert out.fallback_level == 3 and "exception" in out.fallback_reason
    assert_valid(out, cfg)
    # what goes to the log is finite too (an empty prediction when there is none)
    assert np.all(np.isfinite(out.predicted_pos_enu_m)) and np.all(np.isfinite(out.predicted_inputs))

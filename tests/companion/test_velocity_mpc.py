"""The velocity MPC of seed 003 (issue 18, the controller alone) and its "No MPC" feed-forward.

OSQP and IPOPT on the same QPs along the gates, the kinematic closed loop's trends of the paper's Tables I-III,
the output's form, the input checks and the registration (velocity kinds: registered, not built-in, refused by
the fallback chain until the flight loop sends velocity). No timing is asserted: bench/bench_velocity_mpc.py
measures it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.control import registry
from companion.control.closed_loop import ReferenceFn, window
from companion.control.config import controller_config
from companion.control.fallback import VelocityChain, build_chain
from companion.control.types import ControlOutput, MpcConfig, ReferenceWindow
from companion.control.velocity_mpc import (
    FeedforwardVelocity,
    KinematicResult,
    VelocityMpc,
    VelocityMpcConfig,
    fly_kinematic,
    velocity_config,
)
from companion.flight.selection import ControllerSelection, approach_kind
from companion.mission.schema import load_mission, parse_mission
from companion.mission.trajectories import Gate, Trajectory, gates
from companion.model.vehicle_model import GRAVITY_MPS2, load_vehicle_model

ROOT = Path(__file__).resolve().parents[2]
MODEL = load_vehicle_model("default_quad")
MISSION = load_mission(ROOT / "missions" / "gates.yaml")
GATES = MISSION.trajectory_obj()  # the shipped gates: max speed 1 m/s, 12.9 s a lap
# the same gates timed for 2 m/s (the paper's best v_max): up to 1.9 m/s along x and y
FAST_GATES = gates(MISSION.trajectory.start_enu_m,
                   [Gate(np.array(g.centre_enu_m), g.yaw_rad) for g in MISSION.trajectory.gates],
                   max_speed_mps=2.0, max_acc_mps2=3.0)


def reference(traj: Trajectory) -> ReferenceFn:
    def ref(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t_s, dtype=float)
        s = traj.sample(t.ravel())
        shape = (*t.shape, 3)
        return s.pos_enu_m.reshape(shape), s.vel_enu_mps.reshape(shape), s.acc_enu_mps2.reshape(shape)

    return ref


def fly(traj: Trajectory, offset: tuple[float, float, float] = (0.0, 0.0, 0.0), *, feedforward: bool = False,
        **settings: object) -> KinematicResult:
    cfg = VelocityMpcConfig(**settings)
    ctrl = FeedforwardVelocity(MODEL, cfg) if feedforward else VelocityMpc(MODEL, cfg)
    return fly_kinematic(ctrl, reference(traj), traj.start_pos_enu_m + np.asarray(offset), traj.duration_s + 1.0)


def x0_at(pos: np.ndarray, vel: np.ndarray | None = None, yaw: float = 0.0) -> np.ndarray:
    return np.concatenate([pos, np.zeros(3) if vel is None else vel, [0.0, 0.0, yaw]])


# --- the two backends solve the same QP ----------------------------------------------------------------------


@pytest.mark.parametrize(("settings", "offset", "bound_active"), [
    pytest.param({"v_max_mps": 2.0}, (0.0, 0.0, 0.0), False, id="box-inactive"),
    pytest.param({"v_max_mps": 0.3}, (0.0, 0.0, 0.0), True, id="box-active"),
    pytest.param({"v_max_mps": 0.3, "a_max_mps2": 2.0}, (0.0, 0.0, 0.0), True, id="box-and-change-bound"),
    pytest.param({"v_max_mps": 2.0, "a_max_mps2": 1.0, "smooth": "size"}, (1.0, -1.0, 0.5), True,
                 id="size-offset-change-bound"),
])
def test_osqp_and_ipopt_give_the_same_plan_along_the_gates(settings: dict, offset: tuple, bound_active: bool) -> None:
    """Look-ahead 50 at 20 Hz: at every tick both solve the same QP (same x0, window and u_{-1}), OSQP's command
    flown; commands, plans and predicted positions agree to 1e-4, with the bounds active or not."""
    osqp_mpc = VelocityMpc(MODEL, VelocityMpcConfig(horizon_steps=50, **settings))
    ipopt_mpc = VelocityMpc(MODEL, VelocityMpcConfig(horizon_steps=50, qp_solver="ipopt", **settings))
    dt, n, ref_fn = osqp_mpc.dt_s, osqp_mpc.horizon_steps, reference(GATES)
    p, v = GATES.start_pos_enu_m + np.asarray(offset), np.zeros(3)
    worst_cmd = worst_plan = worst_pos = 0.0
    at_bound = 0
    rate = np.inf if settings.get("a_max_mps2") is None else settings["a_max_mps2"] * dt
    for k in range(round(8.0 / dt)):
        win = window(ref_fn, k * dt, dt, n)
        if osqp_mpc.last_command is not None:
            ipopt_mpc.set_last_command(osqp_mpc.last_command)
        a, b = (c.solve(x0_at(p, v), np.zeros(3), win) for c in (osqp_mpc, ipopt_mpc))
        assert (a.status, b.status) == ("solved", "solved")
        worst_cmd = max(worst_cmd, float(np.abs(a.vel_cmd_enu_mps - b.vel_cmd_enu_mps).max()))
        worst_plan = max(worst_plan, float(np.abs(a.predicted_inputs - b.predicted_inputs).max()))
        worst_pos = max(worst_pos, float(np.abs(a.predicted_pos_enu_m - b.predicted_pos_enu_m).max()))
        steps = np.abs(np.diff(np.vstack([v, b.predicted_inputs]), axis=0))  # u_{-1}: v, the command flown last
        at_bound += int(np.any(np.abs(b.predicted_inputs) > osqp_mpc.v_max - 1e-6) or np.any(steps > rate - 1e-6))
        v = a.vel_cmd_enu_mps
        p = p + dt * v
    assert worst_cmd < 1e-4 and worst_plan < 1e-4 and worst_pos < 1e-4, (worst_cmd, worst_plan, worst_pos)
    assert (at_bound > 0) == bound_active, f"{at_bound} plans at a bound"


def test_the_plan_is_eq_2_rolled_out_and_keeps_the_box() -> None:
    for solver in ("osqp", "ipopt"):
        mpc = VelocityMpc(MODEL, VelocityMpcConfig(qp_solver=solver, v_max_mps=0.5, a_max_mps2=1.0))
        win = window(reference(GATES), 3.0, mpc.dt_s, mpc.horizon_steps)
        out = mpc.solve(x0_at(win.pos_enu_m[0] + [0.4, 0.0, -0.2]), np.zeros(3), win)
        u, p = out.predicted_inputs, out.predicted_pos_enu_m
        assert u.shape == (50, 3) and p.shape == (51, 3)
        np.testing.assert_allclose(p[0], win.pos_enu_m[0] + [0.4, 0.0, -0.2])
        np.testing.assert_allclose(np.diff(p, axis=0), mpc.dt_s * u, atol=1e-8)
        assert np.abs(u).max() <= 0.5 + 1e-5
        step = np.abs(np.diff(np.vstack([np.zeros(3), u]), axis=0))  # u_{-1}: the velocity estimate, 0 here
        assert step.max() <= 1.0 * mpc.dt_s + 1e-5
        np.testing.assert_allclose(out.vel_cmd_enu_mps, np.clip(u[0], -0.5, 0.5))


# --- the kinematic closed loop: the paper's trends ------------------------------------------------------------


def test_tracking_improves_as_w_pos_over_w_smooth_grows() -> None:
    """Table I: (0.25, 0.75) tracks worst, (0.75, 0.25) best; the feed-forward ("No MPC") is worse still than the
    paper's best weights. On eq. 2 itself: 7.9, 2.8 and 1.0 mm along the shipped gates."""
    rmse = [fly(GATES, w_pos=w, w_smooth=1.0 - w).rmse_m() for w in (0.25, 0.5, 0.75, 0.9)]
    assert rmse[0] > rmse[1] > rmse[2] > rmse[3]
    assert rmse[2] < 2e-3 and rmse[0] > 3.0 * rmse[2]
    assert fly(GATES, feedforward=True).rmse_m() > 5.0 * rmse[2]


def test_a_velocity_box_too_small_cannot_keep_up() -> None:
    """Table III: along the gates timed for 2 m/s, v_max 1 m/s falls far behind, 1.5 m/s less, 2 and 2.5 m/s
    track alike (2.5 m/s's oscillations are the vehicle's, which eq. 2 does not have)."""
    rmse = {v: fly(FAST_GATES, v_max_mps=v).rmse_m() for v in (1.0, 1.5, 2.0, 2.5)}
    assert rmse[1.0] > 3.0 * rmse[1.5] > 3.0 * rmse[2.0]
    assert rmse[1.0] > 0.1
    assert rmse[2.5] == pytest.approx(rmse[2.0], rel=0.05)


def test_the_smoothness_of_eq_1_as_printed_lags_the_reference() -> None:
    """``smooth="size"`` (w |u|^2) pulls the plan towards standing still: ~100 times the error of the change."""
    change, size = fly(GATES).rmse_m(), fly(GATES, smooth="size").rmse_m()
    assert size > 20.0 * change


def test_an_offset_is_flown_out_by_the_mpc_and_kept_by_the_feedforward() -> None:
    offset = (0.3, -0.2, 0.1)
    mpc, ff = fly(GATES, offset), fly(GATES, offset, feedforward=True)
    assert mpc.errors_m()[-1] < 1e-3
    assert ff.errors_m()[-1] == pytest.approx(np.linalg.norm(offset), abs=0.02)


# --- the feed-forward -------------------------------------------------------------------------------------------


def test_the_feedforward_sends_the_reference_velocity_clipped() -> None:
    ff = FeedforwardVelocity(MODEL, VelocityMpcConfig(v_max_mps=0.8))
    win = window(reference(FAST_GATES), 1.5, ff.dt_s, ff.horizon_steps)
    assert np.abs(win.vel_enu_mps[0]).max() > 0.8  # the box is active on this window
    out = ff.solve(x0_at(win.pos_enu_m[0] + [1.0, 1.0, 1.0]), np.zeros(3), win)
    np.testing.assert_allclose(out.vel_cmd_enu_mps, np.clip(win.vel_enu_mps[0], -0.8, 0.8))
    np.testing.assert_allclose(out.predicted_inputs, np.clip(win.vel_enu_mps[:-1], -0.8, 0.8))
    np.testing.assert_allclose(np.diff(out.predicted_pos_enu_m, axis=0), ff.dt_s * out.predicted_inputs)
    slow = window(reference(GATES), 3.0, ff.dt_s, ff.horizon_steps)
    np.testing.assert_allclose(ff.solve(x0_at(slow.pos_enu_m[0]), np.zeros(3), slow).vel_cmd_enu_mps,
                               slow.vel_enu_mps[0])


# --- the output, the carried state ------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", [VelocityMpc, FeedforwardVelocity])
def test_the_attitude_fields_hold_a_level_hover_at_the_commanded_yaw(kind: type) -> None:
    ctrl = kind(MODEL, VelocityMpcConfig(yaw_rate_max_radps=1.0))
    win = window(reference(GATES), 2.0, ctrl.dt_s, ctrl.horizon_steps, yaw_rad=1.0)
    out: ControlOutput = ctrl.solve(x0_at(win.pos_enu_m[0], yaw=0.2), np.zeros(3), win)
    weight_n = MODEL.mass_kg * GRAVITY_MPS2
    assert out.att_cmd_rad[0] == out.att_cmd_rad[1] == 0.0
    assert out.att_cmd_rad[2] == pytest.approx(0.2 + 1.0 * ctrl.dt_s)  # towards the reference yaw, rate-limited
    assert out.thrust_n == pytest.approx(weight_n)
    assert out.thrust_norm == pytest.approx(MODEL.thrust_n_to_norm(weight_n))
    assert out.is_finite and out.status == "solved" and out.controller == kind.name
    assert out.vel_cmd_enu_mps is not None and out.vel_cmd_enu_mps.shape == (3,)
    held = ctrl.solve(x0_at(win.pos_enu_m[0], yaw=0.2), np.zeros(3), window(reference(GATES), 2.0, ctrl.dt_s,
                                                                              ctrl.horizon_steps))
    assert held.att_cmd_rad[2] == pytest.approx(0.2)  # no reference yaw: the yaw found at the first solve


def test_reset_forgets_the_last_command_and_the_warm_start() -> None:
    mpc = VelocityMpc(MODEL, VelocityMpcConfig(a_max_mps2=1.0))
    win = window(reference(GATES), 4.0, mpc.dt_s, mpc.horizon_steps)
    x0 = x0_at(win.pos_enu_m[0], vel=np.array([0.3, -0.1, 0.0]))
    first = mpc.solve(x0, np.zeros(3), win)
    assert mpc.last_command is not None
    mpc.solve(x0_at(win.pos_enu_m[0] + 0.5), np.zeros(3), win)
    mpc.reset()
    assert mpc.last_command is None
    again = mpc.solve(x0, np.zeros(3), win)
    np.testing.assert_allclose(again.predicted_inputs, first.predicted_inputs, atol=1e-5)
    # u_{-1} after a reset is the velocity estimate: the change bound holds the first command to it
    assert np.abs(first.vel_cmd_enu_mps - [0.3, -0.1, 0.0]).max() <= 1.0 * mpc.dt_s + 1e-5


def test_a_failed_solve_is_reported_and_holds_the_last_command() -> None:
    mpc = VelocityMpc(MODEL, VelocityMpcConfig(qp_solver="ipopt", ipopt_max_iter=1))
    win = window(reference(GATES), 4.0, mpc.dt_s, mpc.horizon_steps)
    mpc.set_last_command(np.array([0.2, 0.1, 5.0]))  # clipped to the box
    out = mpc.solve(x0_at(win.pos_enu_m[0] + 1.0), np.zeros(3), win)
    assert out.status not in mpc.cfg.accepted_statuses
    np.testing.assert_allclose(out.vel_cmd_enu_mps, [0.2, 0.1, 2.0])
    assert out.is_finite


# --- bad input ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", [VelocityMpc, FeedforwardVelocity])
def test_bad_inputs_raise(kind: type) -> None:
    ctrl = kind(MODEL, VelocityMpcConfig(horizon_steps=20))
    good = window(reference(GATES), 0.0, ctrl.dt_s, 20)
    x0 = x0_at(good.pos_enu_m[0])
    with pytest.raises(ValueError, match="x0: expected shape"):
        ctrl.solve(x0[:6], np.zeros(3), good)
    with pytest.raises(ValueError, match="x0: contains non-finite"):
        ctrl.solve(np.where(np.arange(9) == 1, np.nan, x0), np.zeros(3), good)
    with pytest.raises(ValueError, match="dist_enu_n"):
        ctrl.solve(x0, np.zeros(2), good)
    with pytest.raises(ValueError, match="the horizon needs 21"):
        ctrl.solve(x0, np.zeros(3), window(reference(GATES), 0.0, ctrl.dt_s, 10))
    with pytest.raises(ValueError, match="not sampled at the controller's dt"):
        ctrl.solve(x0, np.zeros(3), window(reference(GATES), 0.0, 2.0 * ctrl.dt_s, 20))
    with pytest.raises(TypeError, match="expected a ReferenceWindow"):
        ctrl.solve(x0, np.zeros(3), "gates")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"ReferenceWindow\.pos_enu_m"):
        ReferenceWindow(good.t_s, good.pos_enu_m * np.nan, good.vel_enu_mps, good.acc_enu_mps2)


def test_bad_settings_raise() -> None:
    for bad in ({"w_pos": 0.0}, {"w_smooth": -1.0}, {"smooth": "jerk"}, {"v_max_mps": 0.0}, {"a_max_mps2": -1.0},
                {"qp_solver": "cvxpy"}, {"horizon_steps": 0}, {"w_pos": float("nan")}):
        with pytest.raises(ValueError):
            VelocityMpcConfig(**bad)
    with pytest.raises(ValueError, match=r"v_max_mps: 6\.0 m/s per axis"):  # sqrt(3) 6 > the model's 10 m/s
        VelocityMpc(MODEL, VelocityMpcConfig(v_max_mps=6.0))
    with pytest.raises(ValueError, match="v_max_mps"):
        FeedforwardVelocity(MODEL, VelocityMpcConfig(v_max_mps=2.0, max_speed_mps=3.0))
    with pytest.raises(ValueError, match="vel_cmd_enu_mps"):
        VelocityMpc(MODEL).set_last_command(np.array([0.0, np.inf, 0.0]))


def test_a_plain_mpc_config_keeps_its_shared_fields() -> None:
    cfg = velocity_config(MpcConfig(rate_hz=40.0, horizon_steps=30))
    assert isinstance(cfg, VelocityMpcConfig) and (cfg.rate_hz, cfg.horizon_steps) == (40.0, 30)
    assert (cfg.w_pos, cfg.w_smooth, cfg.smooth, cfg.v_max_mps, cfg.qp_solver) == (0.75, 0.25, "change", 2.0, "osqp")
    assert VelocityMpc(MODEL, MpcConfig(rate_hz=40.0, horizon_steps=30)).dt_s == pytest.approx(0.025)


# --- registration ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "cls"), [("velocity_mpc", VelocityMpc), ("feedforward", FeedforwardVelocity)])
def test_both_kinds_are_registered_as_velocity_builtins(name: str, cls: type) -> None:
    """Built-in kinds a mission can name, registered by their module with ``sends="velocity"``; they fly in the
    velocity chain, and the mission's block is their configuration."""
    kind = registry.controller_kind(name)
    assert kind.sends == "velocity" and kind.factory is cls and not kind.recipe and not kind.warm_start
    assert name in registry.BUILTIN_MODULES and name in registry.kinds()
    built = registry.build_controller(name, MODEL, VelocityMpcConfig(horizon_steps=20))
    assert isinstance(built, cls) and built.horizon_steps == 20
    assert isinstance(build_chain(name, MODEL, VelocityMpcConfig()), VelocityChain)
    mission = parse_mission(f"""
name: v
controller: {{type: {name}, velocity_mpc: {{w_pos: 0.5, w_smooth: 0.5, v_max_mps: 1.5, qp_solver: ipopt}}}}
trajectory: {{type: hover, position_enu_m: [0, 0, 1], duration_s: 2}}
""")
    cfg = controller_config(mission, name, lockstep=True)
    assert isinstance(cfg, VelocityMpcConfig)
    assert (cfg.w_pos, cfg.w_smooth, cfg.v_max_mps, cfg.qp_solver) == (0.5, 0.5, 1.5, "ipopt")
    assert (cfg.rate_hz, cfg.horizon_steps, cfg.smooth) == (20.0, 50, "change")


APPROACHES = [("{}", "nmpc"), ("{approach: lmpc}", "lmpc"), ("{approach: none}", None)]


@pytest.mark.parametrize(("block", "approach"), APPROACHES)
def test_the_velocity_kinds_take_off_on_an_approach_controller_unless_told_not_to(block: str,
                                                                                   approach: str | None) -> None:
    """ArduCopter's GUIDED does not leave the ground on velocity targets: by default the NMPC flies the take-off
    and the holds, the velocity kind the track; ``approach: none`` flies everything on velocity targets."""
    mission = parse_mission(f"""
name: v
controller: {{type: velocity_mpc, velocity_mpc: {block}}}
trajectory: {{type: hover, position_enu_m: [0, 0, 1], duration_s: 2}}
""")
    assert approach_kind(mission) == approach
    selection = ControllerSelection(mission, MODEL, lockstep=True)
    assert selection.kinds == ((approach, "velocity_mpc") if approach else ("velocity_mpc",))
    plan = selection.plan_segments(3.0, 9.0)
    assert [seg.controller for seg in plan] == ([approach, "velocity_mpc", approach] if approach else ["velocity_mpc"])

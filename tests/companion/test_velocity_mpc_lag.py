"""The velocity MPC's optional first-order velocity response (``vel_tau_s``, ``vel_tau_z_s``, ``vel_initial``).

PX4's velocity loop on SIH answers a velocity setpoint ~0.5 s late horizontally, ~0.25 s vertically
(docs/velocity_mpc.md): eq. 2 (the vehicle's velocity is the command) rang against it and missed a gate. With the
lag in the prediction (p+ = p + dt v, v+ = v + dt/tau (u - v)) the controller flies a lagging vehicle as eq. 2
flies a kinematic one. Here on ``fly_kinematic``'s lagged point (the same model, no autopilot): the two backends
agree, the prediction is the vehicle's, and the lag it knows removes the error it leaves unmodelled.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.control.closed_loop import ReferenceFn, window
from companion.control.velocity_mpc import (
    KinematicResult,
    VelocityMpc,
    VelocityMpcConfig,
    fly_kinematic,
    velocity_mpc_config,
)
from companion.mission.schema import load_mission
from companion.mission.trajectories import Trajectory
from companion.model.vehicle_model import load_vehicle_model

ROOT = Path(__file__).resolve().parents[2]
MODEL = load_vehicle_model("default_quad")
GATES = load_mission(ROOT / "missions" / "gates.yaml").trajectory_obj()  # 1 m/s, 12.9 s a lap
LAGGED = np.array([0.5, 0.5, 0.25])  # a PX4-like velocity loop: horizontal, vertical time constants (s)
OFFSET = np.array([0.2, -0.1, 0.1])  # start off the reference: the first seconds close the gap


def reference(traj: Trajectory) -> ReferenceFn:
    def ref(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t_s, dtype=float)
        s = traj.sample(t.ravel())
        shape = (*t.shape, 3)
        return s.pos_enu_m.reshape(shape), s.vel_enu_mps.reshape(shape), s.acc_enu_mps2.reshape(shape)

    return ref


REF = reference(GATES)


def fly(vehicle_tau_s: np.ndarray | float | None, duration_s: float | None = None,
        **settings: object) -> KinematicResult:
    ctrl = VelocityMpc(MODEL, VelocityMpcConfig(**settings))  # type: ignore[arg-type]
    return fly_kinematic(ctrl, REF, GATES.start_pos_enu_m + OFFSET,
                         GATES.duration_s + 1.0 if duration_s is None else duration_s, vehicle_tau_s=vehicle_tau_s)


def test_the_lag_is_off_by_default_and_the_default_plan_is_eq_2() -> None:
    cfg = VelocityMpcConfig()
    assert cfg.vel_tau_s is None and cfg.vel_tau_z_s is None and cfg.vel_initial == "estimate"
    ctrl = VelocityMpc(MODEL, cfg)
    assert ctrl.vel_tau_s is None
    x0 = np.concatenate([GATES.start_pos_enu_m, [0.3, -0.2, 0.1], np.zeros(3)])
    out = ctrl.solve(x0, np.zeros(3), window(REF, 0.0, ctrl.dt_s, ctrl.horizon_steps, None))
    # eq. 2: every predicted step is the command's, whatever the estimate's velocity
    steps = np.diff(out.predicted_pos_enu_m, axis=0) / ctrl.dt_s
    np.testing.assert_allclose(steps, out.predicted_inputs, atol=1e-9)


def test_a_lagging_vehicle_is_tracked_once_the_lag_is_modelled() -> None:
    """On a point whose velocity lags the command by (0.5, 0.5, 0.25) s, eq. 2 leaves centimetres (the lag at
    every turn); the same lag in the prediction tracks to a few millimetres, the vertical time constant of its
    own doing better than the horizontal one on all three axes."""
    kinematic = fly(LAGGED)
    one_tau = fly(LAGGED, vel_tau_s=0.5)
    per_axis = fly(LAGGED, vel_tau_s=0.5, vel_tau_z_s=0.25)
    rmse = {name: 100.0 * r.rmse_m(2.0) for name, r in
            (("kinematic", kinematic), ("one_tau", one_tau), ("per_axis", per_axis))}
    assert rmse["kinematic"] > 5.0, rmse
    assert rmse["per_axis"] < 0.5, rmse
    assert rmse["per_axis"] < rmse["one_tau"] < 0.2 * rmse["kinematic"], rmse
    for r in (one_tau, per_axis):
        assert {o.status for o in r.outputs} == {"solved"}


def test_a_lag_on_a_kinematic_vehicle_costs_less_than_none_on_a_lagging_one() -> None:
    """Overestimating the lag is the cheaper mistake: tau 0.5 s on a vehicle with none is better than eq. 2 on one
    with 0.5 s (so one setting serves autopilots whose loops differ)."""
    over = fly(None, vel_tau_s=0.5, vel_tau_z_s=0.25)
    under = fly(LAGGED)
    assert over.rmse_m(2.0) < 0.8 * under.rmse_m(2.0), (over.rmse_m(2.0), under.rmse_m(2.0))


def test_the_prediction_is_the_lagging_vehicle_s_own() -> None:
    """With the vehicle's lag in the model and the estimate's velocity as v_0, the first predicted step is where
    the vehicle goes next (p_1 = p_0 + dt v_0 exactly), and the plan's positions follow the model from there."""
    r = fly(LAGGED, duration_s=4.0, vel_tau_s=0.5, vel_tau_z_s=0.25)
    dt = 0.05
    for k in range(1, len(r.t_s) - 1):
        pred = r.outputs[k].predicted_pos_enu_m
        np.testing.assert_allclose(pred[0], r.pos_enu_m[k], atol=1e-12)
        np.testing.assert_allclose(pred[1], r.pos_enu_m[k + 1], atol=1e-9)
    out = r.outputs[len(r.t_s) // 2]
    p, u = out.predicted_pos_enu_m, out.predicted_inputs
    v = np.diff(p, axis=0) / dt  # v_0..v_{N-1}
    np.testing.assert_allclose(v[1:], v[:-1] + (dt / LAGGED) * (u[:-1] - v[:-1]), atol=1e-6)


@pytest.mark.parametrize("settings", [
    {},
    {"v_max_mps": 0.3},  # the box active throughout
    {"v_max_mps": 0.3, "a_max_mps2": 2.0},  # the box and the change bound
    {"smooth": "size"},
], ids=["free", "box", "box+change", "size"])
def test_osqp_and_ipopt_agree_with_the_lag(settings: dict[str, object]) -> None:
    """The same QP both ways (OSQP in positions, IPOPT in u, v, p). The first command (the one sent) agrees to
    1e-5 m/s, the first 20 steps to 1e-4; the tail less (to 1e-2 with the box active): a late command moves few
    positions inside the horizon (the last one only p_{N+1}, past it), and OSQP's absolute stop on the positions
    is amplified tau / dt^2 times in the commands."""
    lag = {"vel_tau_s": 0.5, "vel_tau_z_s": 0.25}
    osqp = VelocityMpc(MODEL, VelocityMpcConfig(**lag, **settings))  # type: ignore[arg-type]
    ipopt = VelocityMpc(MODEL, VelocityMpcConfig(**lag, **settings, qp_solver="ipopt"))  # type: ignore[arg-type]
    flown = fly_kinematic(VelocityMpc(MODEL, VelocityMpcConfig(**lag, **settings)),  # type: ignore[arg-type]
                          REF, GATES.start_pos_enu_m + OFFSET, 8.0, vehicle_tau_s=LAGGED)
    worst_first = worst_head = worst_plan = worst_pos = 0.0
    for k in range(0, len(flown.t_s), 10):
        u_prev = flown.vel_cmd_enu_mps[k - 1] if k else np.zeros(3)
        vel = 0.8 * u_prev + np.array([0.05, -0.05, 0.02])  # a velocity that is not the command
        x0 = np.concatenate([flown.pos_enu_m[k], vel, np.zeros(3)])
        win = window(REF, float(flown.t_s[k]), osqp.dt_s, osqp.horizon_steps, None)
        outs = []
        for ctrl in (osqp, ipopt):
            ctrl.set_last_command(u_prev)
            outs.append(ctrl.solve(x0, np.zeros(3), win))
        a, b = outs
        assert a.status == b.status == "solved"
        d = np.abs(a.predicted_inputs - b.predicted_inputs)
        worst_first = max(worst_first, float(d[0].max()))
        worst_head = max(worst_head, float(d[:20].max()))
        worst_plan = max(worst_plan, float(d.max()))
        worst_pos = max(worst_pos, float(np.abs(a.predicted_pos_enu_m - b.predicted_pos_enu_m).max()))
    assert worst_first < 1e-5, worst_first
    assert worst_head < 1e-4, worst_head
    assert worst_plan < 1e-2, worst_plan
    assert worst_pos < 1e-3, worst_pos


def test_vel_initial_model_ignores_the_estimate_s_velocity_after_the_first_tick() -> None:
    """``vel_initial: "model"`` starts the lag from the model's own v_1 of the last tick, so a wrong velocity in
    the estimate changes nothing after a reset's first tick; ``"estimate"`` (default) starts from it."""
    win0 = window(REF, 0.0, 0.05, 50, None)
    win1 = window(REF, 0.05, 0.05, 50, None)
    pos = GATES.start_pos_enu_m + OFFSET
    first = np.concatenate([pos, np.zeros(3), np.zeros(3)])
    commands = {}
    for initial in ("estimate", "model"):
        for vel in (np.zeros(3), np.array([0.4, -0.3, 0.2])):
            ctrl = VelocityMpc(MODEL, VelocityMpcConfig(vel_tau_s=0.5, vel_initial=initial))
            ctrl.solve(first, np.zeros(3), win0)
            out = ctrl.solve(np.concatenate([pos, vel, np.zeros(3)]), np.zeros(3), win1)
            commands[initial, float(vel[0])] = out.vel_cmd_enu_mps
    np.testing.assert_allclose(commands["model", 0.0], commands["model", 0.4], atol=1e-9)
    assert np.abs(commands["estimate", 0.0] - commands["estimate", 0.4]).max() > 0.1, commands
    # after a reset the model starts from the estimate again
    ctrl = VelocityMpc(MODEL, VelocityMpcConfig(vel_tau_s=0.5, vel_initial="model"))
    ctrl.solve(first, np.zeros(3), win0)
    ctrl.reset()
    out = ctrl.solve(np.concatenate([pos, [0.4, -0.3, 0.2], np.zeros(3)]), np.zeros(3), win1)
    np.testing.assert_allclose(out.predicted_pos_enu_m[1], pos + 0.05 * np.array([0.4, -0.3, 0.2]), atol=1e-12)


@pytest.mark.parametrize(("settings", "message"), [
    ({"vel_tau_s": 0.04}, "shorter than a step"),  # dt 0.05 s at 20 Hz
    ({"vel_tau_s": 0.5, "vel_tau_z_s": 0.01}, "vel_tau_z_s"),
    ({"vel_tau_z_s": 0.25}, "without vel_tau_s"),
    ({"vel_tau_s": 0.5, "horizon_steps": 1}, "horizon_steps >= 2"),
])
def test_bad_lag_settings_are_refused(settings: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        VelocityMpc(MODEL, VelocityMpcConfig(**settings))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="vehicle_tau_s"):
        fly_kinematic(VelocityMpc(MODEL, VelocityMpcConfig()), REF, GATES.start_pos_enu_m, 1.0, vehicle_tau_s=0.01)


def test_the_shipped_mission_sets_the_lag_from_its_velocity_mpc_block() -> None:
    mission = load_mission(ROOT / "missions" / "gates_velocity_mpc.yaml")
    cfg = velocity_mpc_config(mission, lockstep=True)
    assert (cfg.vel_tau_s, cfg.vel_tau_z_s, cfg.vel_initial) == (0.5, 0.25, "estimate")
    assert VelocityMpc(MODEL, cfg).vel_tau_s.tolist() == [0.5, 0.5, 0.25]  # type: ignore[union-attr]
    plain = velocity_mpc_config(load_mission(ROOT / "missions" / "gates.yaml"), lockstep=True)
    assert plain.vel_tau_s is None  # the paper's eq. 2 elsewhere

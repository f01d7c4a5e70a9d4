"""Velocity MPC (seed 003, issue 18): OSQP against CasADi Opti + IPOPT on the same QPs, along the gates.

Both backends of ``companion.control.velocity_mpc.VelocityMpc`` are ticked in lockstep on the kinematic closed
loop of eq. 2 (the point moves at OSQP's command): at every tick both get the same estimate, the same reference
window and the same last command u_{-1} (``set_last_command``), so they solve the same QP. Per row: median / p99
of ``ControlOutput.solve_time_s`` (OSQP: its data update, warm start and solve; IPOPT: Opti's set_value /
set_initial / solve, and IPOPT's own wall time inside it), the ratio of the medians, iterations, and the largest
|difference| over every tick of the commands, the plans (N x 3 velocities) and the predicted positions. The first
(cold) solve is left out of the times, not of the differences. Then the paper's Tables I-III on eq. 2 itself:
tracking RMSE against the weights, the look-ahead and v_max, and the feed-forward ("No MPC").

    .venv/bin/python bench/bench_velocity_mpc.py [--horizons 20 40 50 60 80 100] [--laps 1] [--no-tables]

Timings depend on the machine and on what else runs on it (load average printed first). No asserts.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from companion.control.closed_loop import ReferenceFn, window  # noqa: E402
from companion.control.velocity_mpc import (  # noqa: E402
    FeedforwardVelocity,
    VelocityMpc,
    VelocityMpcConfig,
    fly_kinematic,
)
from companion.mission.schema import load_mission  # noqa: E402
from companion.mission.trajectories import Gate, Trajectory, gates  # noqa: E402
from companion.model.vehicle_model import load_vehicle_model  # noqa: E402
from mpcflight.bench.problem import trajectory_reference  # noqa: E402

MODEL = load_vehicle_model("default_quad")
MISSION = load_mission(ROOT / "missions" / "gates.yaml")
SHIPPED = MISSION.trajectory_obj()
# the same gates timed for 2 m/s, the paper's best v_max (up to 1.9 m/s along x and y)
FAST = gates(MISSION.trajectory.start_enu_m,
             [Gate(np.array(g.centre_enu_m), g.yaw_rad) for g in MISSION.trajectory.gates],
             max_speed_mps=2.0, max_acc_mps2=2.0)  # the Tables sweeps' scenario (sweeps/gates_table*.yaml)


def lockstep(traj: Trajectory, duration_s: float, **settings: object) -> dict[str, float]:
    """Both backends on the same QP every tick, OSQP's command flown; times (s), iterations, differences."""
    osqp_mpc = VelocityMpc(MODEL, VelocityMpcConfig(**settings))
    ipopt_mpc = VelocityMpc(MODEL, VelocityMpcConfig(qp_solver="ipopt", **settings))
    dt, n = osqp_mpc.dt_s, osqp_mpc.horizon_steps
    ref_fn: ReferenceFn = trajectory_reference(traj, traj.is_periodic())
    p, v = traj.start_pos_enu_m.copy(), np.zeros(3)
    t_osqp, t_ipopt, t_ipopt_own, it_osqp, it_ipopt = [], [], [], [], []
    d_cmd = d_plan = d_pos = 0.0
    failed = 0
    for k in range(round(duration_s / dt)):
        win = window(ref_fn, k * dt, dt, n)
        if osqp_mpc.last_command is not None:
            ipopt_mpc.set_last_command(osqp_mpc.last_command)
        x0 = np.concatenate([p, v, np.zeros(3)])
        a = osqp_mpc.solve(x0, np.zeros(3), win)
        b = ipopt_mpc.solve(x0, np.zeros(3), win)
        failed += int(a.status != "solved") + int(b.status != "solved")
        d_cmd = max(d_cmd, float(np.abs(a.vel_cmd_enu_mps - b.vel_cmd_enu_mps).max()))
        d_plan = max(d_plan, float(np.abs(a.predicted_inputs - b.predicted_inputs).max()))
        d_pos = max(d_pos, float(np.abs(a.predicted_pos_enu_m - b.predicted_pos_enu_m).max()))
        if k > 0:
            t_osqp.append(a.solve_time_s)
            t_ipopt.append(b.solve_time_s)
            t_ipopt_own.append(float(b.info["ipopt_wall_s"]))
            it_osqp.append(a.solver_iterations)
            it_ipopt.append(b.solver_iterations)
        v = a.vel_cmd_enu_mps
        p = p + dt * v
    return {
        "ticks": float(len(t_osqp) + 1),
        "osqp_med": float(np.median(t_osqp)), "osqp_p99": float(np.percentile(t_osqp, 99)),
        "ipopt_med": float(np.median(t_ipopt)), "ipopt_p99": float(np.percentile(t_ipopt, 99)),
        "ipopt_own_med": float(np.median(t_ipopt_own)), "it_osqp": float(np.median(it_osqp)),
        "it_osqp_max": float(np.max(it_osqp)), "it_ipopt": float(np.median(it_ipopt)), "d_cmd": d_cmd,
        "d_plan": d_plan, "d_pos": d_pos, "failed": float(failed),
    }


HEADER = (f"{'case':<30} {'N':>4} {'ticks':>5} {'OSQP med':>9} {'p99':>7} {'it':>4} {'itmax':>5} {'IPOPT med':>9} "
          f"{'p99':>7} {'own':>6} {'it':>3} {'ratio':>6} {'|dcmd|':>8} {'|dplan|':>8} {'|dpos|':>8} {'!ok':>3}")


def row(label: str, n: int, r: dict[str, float]) -> None:
    print(f"{label:<30} {n:>4} {r['ticks']:>5.0f} {r['osqp_med'] * 1e3:>9.3f} {r['osqp_p99'] * 1e3:>7.3f} "
          f"{r['it_osqp']:>4.0f} {r['it_osqp_max']:>5.0f} {r['ipopt_med'] * 1e3:>9.3f} {r['ipopt_p99'] * 1e3:>7.3f} "
          f"{r['ipopt_own_med'] * 1e3:>6.2f} {r['it_ipopt']:>3.0f} {r['ipopt_med'] / r['osqp_med']:>6.1f} "
          f"{r['d_cmd']:>8.1e} {r['d_plan']:>8.1e} {r['d_pos']:>8.1e} {r['failed']:>3.0f}")


CASES: list[tuple[str, Trajectory, dict[str, object]]] = [
    ("gates, v_max 2 (box inactive)", SHIPPED, {"v_max_mps": 2.0}),
    ("gates, v_max 0.3 (box active)", SHIPPED, {"v_max_mps": 0.3}),
    ("gates, v_max 0.3, a_max 2", SHIPPED, {"v_max_mps": 0.3, "a_max_mps2": 2.0}),
    ("gates, v_max 2, smooth size", SHIPPED, {"v_max_mps": 2.0, "smooth": "size"}),
    ("fast gates, v_max 1.5", FAST, {"v_max_mps": 1.5}),
    ("fast gates, v_max 2 (tables)", FAST, {"v_max_mps": 2.0}),
    ("fast gates, v_max 2, size", FAST, {"v_max_mps": 2.0, "smooth": "size"}),
]


def solvers(args: argparse.Namespace) -> None:
    print(f"# OSQP vs IPOPT on the same QPs, 20 Hz, kinematic closed loop, {args.laps:g} lap(s); times in ms "
          "('own': IPOPT's t_wall_total, without Opti's layer); ratio = IPOPT med / OSQP med")
    print(HEADER)
    for label, traj, settings in CASES:
        row(label, 50, lockstep(traj, args.laps * traj.duration_s, horizon_steps=50, **settings))
    print("# look-ahead")
    for label, traj, settings in CASES[:2]:
        for n in args.horizons:
            row(label, n, lockstep(traj, args.laps * traj.duration_s, horizon_steps=n, **settings))


def fly(traj: Trajectory, feedforward: bool = False, **settings: object) -> tuple[float, float, float]:
    """(RMSE m, max error m, paper's "step error": the mean error per tick, m) of one kinematic flight."""
    cfg = VelocityMpcConfig(**settings)
    ctrl = FeedforwardVelocity(MODEL, cfg) if feedforward else VelocityMpc(MODEL, cfg)
    res = fly_kinematic(ctrl, trajectory_reference(traj, False), traj.start_pos_enu_m, traj.duration_s + 1.0)
    err = res.errors_m()
    return res.rmse_m(), float(err.max()), float(err.mean())


def tables(args: argparse.Namespace) -> None:
    print("# the paper's Tables I-III on eq. 2 itself (OSQP, 20 Hz); errors in mm")
    print(f"{'trajectory':<12} {'setting':<32} {'RMSE':>8} {'max':>8} {'mean':>8}")

    def out(name: str, label: str, r: tuple[float, float, float]) -> None:
        print(f"{name:<12} {label:<32} {r[0] * 1e3:>8.2f} {r[1] * 1e3:>8.2f} {r[2] * 1e3:>8.2f}")

    for name, traj in (("gates 1 m/s", SHIPPED), ("gates 2 m/s", FAST)):
        out(name, "No MPC (feed-forward, v_max 2)", fly(traj, feedforward=True))
        for w in (0.75, 0.5, 0.25):
            out(name, f"w_pos {w} w_smooth {1 - w} (change)", fly(traj, w_pos=w, w_smooth=1.0 - w))
        out(name, "w_pos 0.75 w_smooth 0.25 (size)", fly(traj, smooth="size"))
        for n in (20, 40, 60, 80, 100):
            out(name, f"look-ahead {n}", fly(traj, horizon_steps=n))
        for v in (1.0, 1.5, 2.0, 2.5):
            out(name, f"v_max {v}", fly(traj, v_max_mps=v))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", type=int, nargs="+", default=[20, 40, 60, 80, 100], help="look-ahead steps")
    ap.add_argument("--laps", type=float, default=1.0, help="laps of each trajectory per row")
    ap.add_argument("--no-tables", action="store_true", help="leave out the closed-loop tables")
    args = ap.parse_args()
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, load avg {os.getloadavg()[0]:.2f}")
    solvers(args)
    if not args.no_tables:
        tables(args)


if __name__ == "__main__":
    main()

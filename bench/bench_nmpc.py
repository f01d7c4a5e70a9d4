"""NMPC (RTI-SQP) solve time at several horizons against the LMPC {40 Hz, 70 steps}, along Lissajous (2).

Closed loop on the companion's own model (``companion.control.closed_loop``) with a 10 % mass/drag mismatch
and a steady wind force (the true disturbance fed as d), so warm starts and shifts see what they would in
flight; the mission's trajectory (missions/lissajous_2.yaml) is flown periodically for as many solves as asked.
Per row: median / p99 / max of ``ControlOutput.solve_time_s`` (the whole RTI step: reference, shift,
linearisation, QP assembly and solve, output), OSQP iterations, SQP iterations, the median KKT residual
(with ``--kkt``: one more linearisation and assembly per step, a diagnostic the flying NMPC does not compute)
and the tracking RMSE after 2 s. The NMPC runs as compiled C and in CasADi's VM.
``--breakdown`` times the pieces of one N = 30 step (the reference: exact trim and measured state in one native
call, the guess shift, the one native call that linearises and assembles, OSQP's vector and matrix updates (a
refactorisation, no re-scaling: the QP is scaled once at set-up) and solve, the native call after it that
unscales and forms the plan, the output); ``--scenario aggressive`` flies Lissajous (5) with the
NMPC and with the LMPC limited to a small-angle tilt of 0.15 rad at several QP iteration caps (no NMPC bound is
active there: its largest command is 93 % of the tilt bound); ``--scenario saturated`` flies the cases where the
bounds are active (``mpcflight.bench.saturated``: the NMPC at tilt 0.35 and 0.15, the LMPC at its tilt bound,
acados beside them), as ``mpcflight bench`` does.

    .venv/bin/python bench/bench_nmpc.py [--solves 600] [--horizons 20 30 50] [--breakdown]
    .venv/bin/python bench/bench_nmpc.py --scenario aggressive
    .venv/bin/python bench/bench_nmpc.py --scenario saturated [--seconds 10]

Timings depend on the machine and on what else runs on it (load average printed first).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from companion.control.closed_loop import ClosedLoopResult, ReferenceFn, fly  # noqa: E402
from companion.control.lmpc import LinearMpc  # noqa: E402
from companion.control.nmpc import NonlinearMpc  # noqa: E402
from companion.control.types import Controller, MpcConfig, QpSettings  # noqa: E402
from companion.mission.schema import load_mission  # noqa: E402
from companion.model.vehicle_model import VehicleModel, load_vehicle_model  # noqa: E402
from mpcflight.bench.problem import trajectory_reference  # noqa: E402
from mpcflight.bench.report import saturated_table  # noqa: E402
from mpcflight.bench.saturated import run_saturated  # noqa: E402

WIND_N = np.array([0.6, -0.4, 0.2])


def mission_reference(name: str) -> tuple[ReferenceFn, float]:
    """The mission's trajectory as the closed loop's reference, repeated when it is periodic."""
    traj = load_mission(ROOT / "missions" / f"{name}.yaml").trajectory_obj()
    return trajectory_reference(traj, traj.is_periodic()), traj.duration_s


def models() -> tuple[VehicleModel, VehicleModel]:
    model = load_vehicle_model("default_quad")
    truth = VehicleModel.model_validate(
        {**model.model_dump(), "mass_kg": 1.1 * model.mass_kg, "drag_lin_n_per_mps": tuple(1.1 * model.drag)}
    )
    return model, truth


def start_state(ref_fn: ReferenceFn) -> np.ndarray:
    pos, vel, _ = ref_fn(np.array(0.0))
    return np.array([*pos, *vel, 0.0, 0.0, 0.0])


def run(ctrl: Controller, ref_fn: ReferenceFn, duration_s: float, physics_dt_s: float) -> ClosedLoopResult:
    model, truth = models()
    return fly(ctrl, model, truth, ref_fn, start_state(ref_fn), duration_s, ext_force_enu_n=WIND_N,
               physics_dt_s=physics_dt_s)


def row(label: str, res: ClosedLoopResult, setup_ms: float) -> float:
    outs = res.outputs[1:]  # the first solve is the cold start (several SQP iterations, no time limit)
    times = np.array([o.solve_time_s for o in outs]) * 1e3
    iters = np.array([o.solver_iterations for o in outs])
    sqp = np.array([o.info.get("sqp_iterations", 1) for o in outs])
    kkt = np.array([o.info.get("kkt_residual", np.nan) for o in outs], dtype=float)
    bad = sum(o.status != "solved" for o in res.outputs)
    kkt_txt = f"{np.nanmedian(kkt):>9.1e}" if np.any(np.isfinite(kkt)) else f"{'-':>9}"
    print(
        f"{label:<22} {len(outs):>6} {np.median(times):>9.3f} {np.percentile(times, 99):>8.3f} {times.max():>8.3f} "
        f"{np.median(iters):>6.0f} {np.percentile(iters, 99):>6.0f} {sqp.max():>4d} {kkt_txt} {bad:>5d} "
        f"{res.rmse_m(2.0) * 1e3:>8.2f} {setup_ms:>8.1f}"
    )
    return float(np.median(times))


def timing(args: argparse.Namespace) -> None:
    ref_fn, period = mission_reference("lissajous_2")
    model, _ = models()
    print(f"# Lissajous (2) (period {period:.2f} s), 10 % mass/drag mismatch, wind {WIND_N.tolist()} N, "
          f"physics {args.physics_dt * 1e3:g} ms; {args.solves} solves per row (first, cold, excluded)")
    print(
        f"{'controller':<22} {'solves':>6} {'median ms':>9} {'p99 ms':>8} {'max ms':>8} {'it med':>6} {'it p99':>6} "
        f"{'sqp':>4} {'kkt med':>9} {'!ok':>5} {'RMSE mm':>8} {'setup ms':>8}"
    )
    lmpc_cfg = MpcConfig(rate_hz=40.0, horizon_steps=70)
    t0 = time.perf_counter()
    lmpc = LinearMpc(model, lmpc_cfg)
    setup = (time.perf_counter() - t0) * 1e3
    lmpc_med = row("LMPC 40 Hz N=70", run(lmpc, ref_fn, (args.solves + 1) / 40.0, args.physics_dt), setup)
    nmpc_med = {}
    variants = [(n, True) for n in args.horizons] + [(n, False) for n in args.vm_horizons]
    for n, compiled in variants:
        cfg = MpcConfig(rate_hz=20.0, horizon_steps=n)
        t0 = time.perf_counter()
        nm = NonlinearMpc(model, cfg, compiled=compiled, report_kkt=args.kkt)
        setup = (time.perf_counter() - t0) * 1e3
        kind = "C" if nm.prediction.compiled else "VM"
        label = f"NMPC 20 Hz N={n} {kind}"
        nmpc_med[label] = row(label, run(nm, ref_fn, (args.solves + 1) / 20.0, args.physics_dt), setup)
    print("# median solve time ratio NMPC / LMPC(N=70):")
    for label, med in nmpc_med.items():
        print(f"#   {label:<22} {med / lmpc_med:5.2f}")


def _timed(samples: dict[str, list[float]], name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    def wrapper(*a: Any, **kw: Any) -> Any:
        t0 = time.perf_counter()
        out = fn(*a, **kw)
        samples.setdefault(name, []).append(time.perf_counter() - t0)
        return out

    return wrapper


def breakdown(args: argparse.Namespace) -> None:
    """Where an N = 30 RTI step spends its time: each piece timed inside a real closed-loop run."""
    ref_fn, _ = mission_reference("lissajous_2")
    model, _ = models()
    for compiled in (True, False):
        nm = NonlinearMpc(model, MpcConfig(rate_hz=20.0, horizon_steps=30), compiled=compiled)
        samples: dict[str, list[float]] = {}
        qp = nm._qp
        nm.reference = _timed(samples, "reference (trim, xi0)", nm.reference)
        nm._prepare_guess = _timed(samples, "shift the guess", nm._prepare_guess)
        qp.set_parameters = _timed(samples, "QP parameters (ref, bounds)", qp.set_parameters)
        qp.assemble = _timed(samples, "linearise + assemble (per call)", qp.assemble)
        what = nm.qp_solver.upper()
        qp.solver.update_vectors = _timed(samples, f"{what} update q,l,u", qp.solver.update_vectors)
        qp.solver.update_matrices = _timed(samples, f"{what} update P,A", qp.solver.update_matrices)
        qp.solver.solve = _timed(samples, f"{what} solve", qp.solver.solve)
        nm._solution.eval = _timed(samples, "solution (unscale, plan)", nm._solution.eval)
        if nm.report_kkt or nm.max_sqp_iterations > 1:
            qp.kkt_residual = _timed(samples, "KKT residual", qp.kkt_residual)
        nm._output = _timed(samples, "output", nm._output)
        res = run(nm, ref_fn, (args.solves + 1) / 20.0, args.physics_dt)
        total = np.array([o.solve_time_s for o in res.outputs[1:]])
        kind = "C" if nm._qp.compiled else "VM"
        print(f"# N=30 {kind}: whole step median {np.median(total) * 1e6:7.1f} us; pieces (median per call, calls "
              "per step):")
        for name, vals in samples.items():
            print(f"#   {name:<36} {np.median(vals[1:]) * 1e6:7.1f} us  x{len(vals) / len(res.outputs):.0f}")


def aggressive(args: argparse.Namespace) -> None:
    """Lissajous (5): the NMPC against the LMPC with its tilt limited to a small-angle 0.15 rad."""
    ref_fn, period = mission_reference("lissajous_5")
    model, _ = models()
    print(f"# Lissajous (5) (period {period:.2f} s, a_max 4.12 m/s^2, v_max 2.45 m/s), one period, physics "
          f"{args.physics_dt * 1e3:g} ms")
    print(
        f"{'controller':<22} {'solves':>6} {'median ms':>9} {'p99 ms':>8} {'max ms':>8} {'it med':>6} {'it p99':>6} "
        f"{'sqp':>4} {'kkt med':>9} {'!ok':>5} {'RMSE mm':>8} {'setup ms':>8}"
    )
    runs: list[tuple[str, Controller]] = [
        ("NMPC 20 Hz N=30", NonlinearMpc(model, MpcConfig(rate_hz=20.0, horizon_steps=30))),
        ("LMPC 40/70 tilt 0.785", LinearMpc(model, MpcConfig())),
    ]
    runs += [
        (f"LMPC 40/70 0.15 it{cap}", LinearMpc(model, MpcConfig(max_tilt_rad=0.15, qp=QpSettings(max_iter=cap))))
        for cap in (50, 200, 1000)
    ]
    for label, ctrl in runs:
        res = run(ctrl, ref_fn, period, args.physics_dt)
        row(label, res, 0.0)
        print(f"#   max error {res.position_error_m().max() * 1e3:.1f} mm")


def saturated(args: argparse.Namespace) -> None:
    """The NMPC with its tilt bound active (0.35 and 0.15 rad on Lissajous (5)) and the LMPC at its tilt bound,
    ours (the NMPC on HPIPM and on OSQP) and acados side by side: ``mpcflight.bench.saturated``."""
    rows, notes = run_saturated(seconds=args.seconds)
    print(saturated_table(f"at the limits (side by side, {args.seconds:g} s each, wall time per solve)", rows))
    for note in notes:
        print(f"# skipped: {note}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solves", type=int, default=600, help="solves per row (>= 500 for a p99)")
    ap.add_argument("--horizons", type=int, nargs="+", default=[20, 30, 50], help="NMPC horizons, compiled")
    ap.add_argument("--vm-horizons", type=int, nargs="*", default=[30], help="NMPC horizons in CasADi's VM")
    ap.add_argument("--physics-dt", type=float, default=0.002, help="plant RK4 step (s)")
    ap.add_argument("--kkt", action="store_true", help="also report the final KKT residual (one linearisation more)")
    ap.add_argument("--breakdown", action="store_true", help="also time the pieces of one N = 30 step")
    ap.add_argument("--scenario", choices=["timing", "aggressive", "saturated"], default="timing")
    ap.add_argument("--seconds", type=float, default=10.0, help="flight time of each saturated case (s)")
    args = ap.parse_args()
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
          f"load avg {os.getloadavg()[0]:.2f}")
    if args.scenario == "aggressive":
        aggressive(args)
        return
    if args.scenario == "saturated":
        saturated(args)
        return
    timing(args)
    if args.breakdown:
        breakdown(args)


if __name__ == "__main__":
    main()

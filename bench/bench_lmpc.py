"""LMPC solve time: condensed vs sparse QP for several horizons, along the paper's Lissajous (2).

Closed loop on the companion's own model with a 10 % mass/drag mismatch and a steady wind (the true
disturbance fed as d), so the warm starts see what they would in flight. Prints, per (N, formulation),
the median / p99 / max wall solve time (the time ControlOutput.solve_time_s reports: vector update +
OSQP solve), the median / p99 / max OSQP iterations and the tracking RMSE after 5 s. ``--scenario step`` flies to a
hover point 4 m away instead, with the tilt limit active, for the worst case.

    .venv/bin/python bench/bench_lmpc.py [--solves 600] [--horizons 20 30 50 70] [--no-trim-correction]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.control.closed_loop import ReferenceFn, fly, lissajous
from companion.control.lmpc import DEFAULT_FORMULATION, LinearMpc
from companion.control.types import MpcConfig
from companion.model.vehicle_model import VehicleModel

LISSAJOUS = lissajous(amp_m=(1.4, 0.25, 0.1), omega_radps=(0.5, 1.0, 0.5), center_m=(0.0, 0.0, 1.5))


def quad(mass_kg: float, drag: tuple[float, float, float]) -> VehicleModel:
    return VehicleModel(
        name="bench_quad",
        mass_kg=mass_kg,
        hover_thrust=0.6,
        roll={"tau_s": 0.12, "gain": 1.0},
        pitch={"tau_s": 0.12, "gain": 1.0},
        yaw={"tau_s": 0.3, "gain": 1.0},
        drag_lin_n_per_mps=drag,
        limits={"max_tilt_rad": 0.6, "max_thrust_n": 25.0},
    )


def step_reference(target_enu_m: np.ndarray) -> ReferenceFn:
    def ref(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        shape = (*np.shape(t_s), 3)
        return np.broadcast_to(target_enu_m, shape), np.zeros(shape), np.zeros(shape)

    return ref


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solves", type=int, default=600, help="solves per configuration (>= 500 for p99)")
    ap.add_argument("--horizons", type=int, nargs="+", default=[20, 30, 50, 70])
    ap.add_argument("--formulations", nargs="+", default=["sparse", "condensed"])
    ap.add_argument("--rate-hz", type=float, default=40.0)
    ap.add_argument("--no-trim-correction", action="store_true", help="the paper's plain eq. 8 affine term")
    ap.add_argument(
        "--scenario", choices=["lissajous", "step"], default="lissajous", help="step: hover 4 m away (limits active)"
    )
    args = ap.parse_args()

    model = quad(1.55, (0.25, 0.25, 0.3))
    truth = quad(1.55 * 1.1, (0.275, 0.275, 0.33))
    wind = np.array([0.6, -0.4, 0.2])
    x0 = np.array([*LISSAJOUS(np.array(0.0))[0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.7])
    ref_fn = LISSAJOUS if args.scenario == "lissajous" else step_reference(x0[:3] + np.array([3.0, -2.5, 1.0]))
    duration = args.solves / args.rate_hz
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
        f"load avg {os.getloadavg()[0]:.2f}; default formulation: {DEFAULT_FORMULATION}"
    )
    print(
        f"# {args.solves} solves per row at {args.rate_hz:g} Hz, scenario {args.scenario}, "
        f"trim_correction={not args.no_trim_correction}"
    )
    print(
        f"{'N':>4} {'form':>10} {'median ms':>10} {'p99 ms':>8} {'max ms':>8} "
        f"{'it med':>7} {'it p99':>7} {'it max':>7} {'not solved':>10} {'RMSE mm':>8} {'setup ms':>9}"
    )
    for n in args.horizons:
        for form in args.formulations:
            cfg = MpcConfig(rate_hz=args.rate_hz, horizon_steps=n, trim_correction=not args.no_trim_correction)
            t0 = time.perf_counter()
            mpc = LinearMpc(model, cfg, form)
            setup_ms = (time.perf_counter() - t0) * 1e3
            res = fly(mpc, model, truth, ref_fn, x0, duration, ext_force_enu_n=wind, physics_dt_s=0.005)
            times = np.array([o.solve_time_s for o in res.outputs]) * 1e3
            iters = np.array([o.solver_iterations for o in res.outputs])
            bad = sum(o.status != "solved" for o in res.outputs)
            print(
                f"{n:>4} {form:>10} {np.median(times):>10.3f} {np.percentile(times, 99):>8.3f} "
                f"{times.max():>8.3f} {np.median(iters):>7.0f} {np.percentile(iters, 99):>7.0f} {iters.max():>7d} "
                f"{bad:>10d} {res.rmse_m(5.0) * 1e3:>8.2f} {setup_ms:>9.1f}"
            )


if __name__ == "__main__":
    main()

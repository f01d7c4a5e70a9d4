"""MPCC (seed 000) solve time at N = 50, 20 Hz along the room's figure-eight, and where the time goes.

Closed loop on the companion's own model (``companion.control.closed_loop``) with a 10 % mass/drag mismatch and a
steady wind force, the MPCC flying laps of the 3 m x 1 m figure-eight (missions/figure_eight_mpcc.yaml's
geometry) for as many solves as asked. Per setting: median / p99 / max of ``ControlOutput.solve_time_s`` (the whole
tick: measured progress, shift, the native linearisation, the cost's assembly, OSQP's updates and solve, the
output) against the 60 % budget of the 50 ms tick, OSQP iterations, the flying lap and the contour error.
``--breakdown`` times the pieces of a tick. The first solve after ``follow`` (cold, several SQP iterations)
is left out of the statistics and printed on its own.

    .venv/bin/python bench/bench_mpcc.py [--solves 1200] [--horizons 30 50] [--breakdown]

Timings depend on the machine and on what else runs on it (load average printed first).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from companion.control.closed_loop import fly  # noqa: E402
from companion.control.contouring import MpccConfig  # noqa: E402
from companion.control.mpcc import ContouringMpc  # noqa: E402
from companion.mission.paths import ArcLengthPath  # noqa: E402
from companion.mission.trajectories import Lissajous  # noqa: E402
from companion.model.vehicle_model import VehicleModel, load_vehicle_model  # noqa: E402

WIND_N = np.array([0.6, -0.4, 0.2])
OMEGA = 2.0 * np.pi / 8.0
FIGURE_EIGHT = Lissajous([0.0, 0.0, 1.5], (1.5, 0.5, 0.0), (OMEGA, 2.0 * OMEGA, 0.0), (0.0, 0.0, 0.0), 8.0)


def _anywhere(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    shape = (*np.shape(t_s), 3)
    return np.broadcast_to([0.0, 0.0, 1.5], shape), np.zeros(shape), np.zeros(shape)


def models() -> tuple[VehicleModel, VehicleModel]:
    model = load_vehicle_model("default_quad")
    truth = VehicleModel.model_validate(
        {**model.model_dump(), "mass_kg": 1.1 * model.mass_kg, "drag_lin_n_per_mps": tuple(1.1 * model.drag)}
    )
    return model, truth


def run(horizon: int, solves: int, breakdown: bool) -> None:
    model, truth = models()
    path = ArcLengthPath.from_trajectory(FIGURE_EIGHT)
    cfg = MpccConfig(rate_hz=20.0, horizon_steps=horizon)
    ctl = ContouringMpc(model, cfg)
    laps = 1000
    ctl.follow(path, laps * path.length_m)
    parts: dict[str, list[float]] = {}
    if breakdown:
        for obj, names in ((ctl, ("_prepare_guess", "_assemble", "_scale_data", "_progress_state")),
                           (ctl._qp, ("update_matrices", "update_vectors", "warm_start", "solve"))):
            for name in names:
                parts[name] = []
                inner = getattr(obj, name)

                def timed(*args: object, _inner=inner, _name=name, **kwargs: object) -> object:
                    t0 = time.perf_counter()
                    out = _inner(*args, **kwargs)
                    parts[_name].append(time.perf_counter() - t0)
                    return out

                setattr(obj, name, timed)
    x0 = np.array([0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    res = fly(ctl, model, truth, _anywhere, x0, solves * cfg.dt_s, ext_force_enu_n=WIND_N)
    outs = res.outputs
    times = np.array([o.solve_time_s for o in outs[1:]]) * 1e3
    iters = np.array([o.solver_iterations for o in outs[1:]])
    progress = np.array([o.info["progress_m"] for o in outs])
    budget_ms = 1e3 * cfg.solve_budget_s
    crossings = [res.t_s[np.argmax(progress >= k * path.length_m)] for k in (1, 2, 3)
                 if progress[-1] >= k * path.length_m]
    lap = f"{crossings[2] - crossings[1]:.2f} s" if len(crossings) == 3 else "n/a"
    contour = path.errors(res.pos_enu_m, progress).contour_m[progress >= path.length_m]
    statuses = {s: sum(o.status == s for o in outs) for s in {o.status for o in outs}}
    print(f"N = {horizon:3d} at 20 Hz: solve median {np.median(times):.3f} / p99 {np.percentile(times, 99):.3f} / "
          f"max {times.max():.3f} ms (budget {budget_ms:.0f} ms: p99 {np.percentile(times, 99) / budget_ms:.1%} of it)"
          f"; OSQP iterations median {np.median(iters):.0f} / max {iters.max()}; first (cold) solve "
          f"{1e3 * outs[0].solve_time_s:.2f} ms, {outs[0].solver_iterations} iterations; lap 3 {lap}; contour after "
          f"lap 1 mean {100 * contour.mean():.2f} / max {100 * contour.max():.2f} cm; statuses {statuses}")
    for name, values in parts.items():
        v = 1e6 * np.array(values[1:])
        print(f"    {name:16s} median {np.median(v):7.1f} us   p99 {np.percentile(v, 99):7.1f} us")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solves", type=int, default=1200)
    ap.add_argument("--horizons", type=int, nargs="+", default=[50])
    ap.add_argument("--breakdown", action="store_true")
    args = ap.parse_args()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}; "
          f"wind {WIND_N.tolist()} N, truth mass and drag +10 %")
    for horizon in args.horizons:
        run(horizon, args.solves, args.breakdown)


if __name__ == "__main__":
    main()

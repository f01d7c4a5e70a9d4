"""The LMPC forced past its feasible set: circles of radius 1 m at rising centripetal acceleration (issue 15).

``controller: {type: lmpc}`` holds the tilt to the LMPC's small-angle bound (0.1415 rad, g tan = 1.39 m/s²), so
a circle at a_max = v² / r beyond it cannot be flown: the vehicle must lag the reference within its limits (a
smaller circle), not fly away. Each a_max is one lockstep flight on the plant (``fly_in_process``, the
numbers of ``mpcflight fly``); per row: tracking RMSE / max over the track phase, how far the vehicle went
outside the reference's bounding box (track phase, truth over the track and hold phases), the LMPC's solve
time p50 / p99 (wall, this machine: see the load printed), OSQP iterations p50 / p99 / max (the load-independent
measure), and the ticks with an infeasible status, a status the fallback rejects and a fallback level > 0.
``r_ss`` is the radius of the steady circle the limits allow at the reference's angular rate
(r w sqrt(w² + (D/m)²) = g tan(tilt)), ``e_ss`` = 1 m - r_ss the error it implies: the floor of the RMSE.

    .venv/bin/python bench/bench_lmpc_beyond.py                  # a_max 1.0 1.39 1.6 2.5 4.4 8.2, 2 jobs
    .venv/bin/python bench/bench_lmpc_beyond.py --amax 4.4 --jobs 1 --turns 2.67
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

RADIUS_M = 1.0
CENTRE_ENU_M = (0.0, 0.0, 1.5)
A_MAX = (1.0, 1.39, 1.6, 2.5, 4.4, 8.2)


def circle_mission(a_max_mps2: float, turns: float, seed: int = 1) -> str:
    """A forced-LMPC circle mission at centripetal acceleration ``a_max`` (speed sqrt(a r))."""
    speed = math.sqrt(a_max_mps2 * RADIUS_M)
    return f"""name: lmpc_beyond_{a_max_mps2:g}
description: forced LMPC, radius {RADIUS_M} m at {speed:.4f} m/s ({a_max_mps2:g} m/s^2)
vehicle_model: default_quad
controller:
  type: lmpc
trajectory:
  type: circle
  centre_enu_m: [{CENTRE_ENU_M[0]}, {CENTRE_ENU_M[1]}, {CENTRE_ENU_M[2]}]
  radius_m: {RADIUS_M}
  speed_mps: {speed:.6f}
  turns: {turns}
takeoff_altitude_m: {CENTRE_ENU_M[2]}
start_hold_s: 2.0
end_hold_s: 1.0
plant:
  airframe: default_quad
  seed: {seed}
"""


def steady_radius_m(a_max_mps2: float) -> float:
    """Radius of the steady circle at the reference's angular rate that the LMPC's tilt bound allows."""
    from companion.model.small_angle import small_angle_tilt_rad
    from companion.model.vehicle_model import GRAVITY_MPS2, load_vehicle_model

    model = load_vehicle_model("default_quad")
    w = math.sqrt(a_max_mps2 / RADIUS_M)
    drag = model.drag[0] / model.mass_kg
    a_lim = GRAVITY_MPS2 * math.tan(small_angle_tilt_rad())
    return min(RADIUS_M, a_lim / (w * math.hypot(w, drag)))


def metrics(log: Path) -> dict:
    """The row's numbers from a flight log."""
    from mpcflight.analysis.summary import SummaryObserver, summarize
    from mpcflight.logread import read_messages

    class Positions(SummaryObserver):
        def __init__(self) -> None:
            self.ref: list[np.ndarray] = []
            self.truth: list[np.ndarray] = []

        def paired(self, tag: str, t_s: float, payload: object, truth: np.ndarray) -> None:
            if tag in ("track", "hold"):
                self.truth.append(truth[:3])
            if tag == "track":
                self.ref.append(np.asarray(payload[0], dtype=float))

    obs = Positions()
    s = summarize(log, obs)
    ref, truth = np.array(obs.ref), np.array(obs.truth)
    lo, hi = ref.min(axis=0), ref.max(axis=0)
    outside = np.linalg.norm(np.maximum(0.0, np.maximum(lo - truth, truth - hi)), axis=1).max()
    ctl = [m.data for m in read_messages(log, {"/companion/control"})]
    lmpc = [d for d in ctl if str(d["controller"]).startswith("lmpc")]
    times = np.array([d["solve_time_s"] for d in lmpc], dtype=float) * 1e3
    its = np.array([d["iterations"] for d in lmpc])
    return {
        "rmse_cm": 100 * s.track.rmse_m,
        "max_cm": 100 * s.track.max_m,
        "outside_cm": 100 * float(outside),
        "solve_p50_ms": float(np.nanmedian(times)),
        "solve_p99_ms": float(np.nanpercentile(times, 99)),
        "it_p50": float(np.median(its)),
        "it_p99": float(np.percentile(its, 99)),
        "it_max": int(its.max()),
        "infeasible": sum(d["status"] == "infeasible" for d in lmpc),
        "rejected": sum(d["status"] not in ("solved", "solved_capped") for d in lmpc),
        "fallbacks": sum(s.fallbacks.values()),
        "ticks": len(lmpc),
        "complete": s.log_complete,
    }


def fly_one(a_max_mps2: float, turns: float, log_dir: Path) -> dict:
    """One lockstep flight in this process; its own output goes nowhere."""
    from companion.mission.schema import load_mission
    from mpcflight.fly import FlyOptions, fly_in_process

    path = log_dir / f"lmpc_beyond_{a_max_mps2:g}.yaml"
    path.write_text(circle_mission(a_max_mps2, turns))
    t0 = time.perf_counter()
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
        result = fly_in_process(load_mission(path), path, FlyOptions(log_dir=log_dir, progress=False))
    row = {"a_max": a_max_mps2, "rc": result.returncode, "wall_s": time.perf_counter() - t0,
           "load": os.getloadavg()[0], "r_ss": steady_radius_m(a_max_mps2)}
    if result.log_path is None:
        return row | {"error": sink.getvalue()[-400:]}
    return row | metrics(result.log_path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--amax", type=float, nargs="+", default=list(A_MAX), help="centripetal accelerations, m/s^2")
    ap.add_argument("--turns", type=float, default=3.0)
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--log-dir", type=Path, default=None, help="keep the logs here (default: a temp dir)")
    args = ap.parse_args(argv)
    print(f"# {os.cpu_count()} cpus, load avg at start {' '.join(f'{v:.2f}' for v in os.getloadavg())}; "
          f"radius {RADIUS_M} m, {args.turns:g} turns, lockstep, seed 1")
    with tempfile.TemporaryDirectory() as tmp:
        log_dir = args.log_dir or Path(tmp)
        log_dir.mkdir(parents=True, exist_ok=True)
        with ProcessPoolExecutor(max(1, args.jobs)) as pool:
            rows = list(pool.map(fly_one, args.amax, [args.turns] * len(args.amax), [log_dir] * len(args.amax)))
    print(f"{'a_max':>6} {'v m/s':>6} {'e_ss cm':>8} {'RMSE cm':>8} {'max cm':>7} {'out cm':>7} {'p50 ms':>7} "
          f"{'p99 ms':>7} {'it p50':>7} {'it p99':>7} {'it max':>7} {'infeas':>7} {'reject':>7} {'fallb':>6} "
          f"{'load':>5}")
    bad = 0
    for r in rows:
        head = f"{r['a_max']:6.2f} {math.sqrt(r['a_max'] * RADIUS_M):6.2f} {100 * (RADIUS_M - r['r_ss']):8.1f}"
        if "rmse_cm" not in r:
            print(f"{head}  flight failed (rc {r['rc']}): {r.get('error', '')}")
            bad += 1
            continue
        print(f"{head} {r['rmse_cm']:8.1f} {r['max_cm']:7.1f} {r['outside_cm']:7.1f} {r['solve_p50_ms']:7.2f} "
              f"{r['solve_p99_ms']:7.2f} {r['it_p50']:7.0f} {r['it_p99']:7.0f} {r['it_max']:7d} {r['infeasible']:7d} "
              f"{r['rejected']:7d} {r['fallbacks']:6d} {r['load']:5.2f}")
        bad += r["rc"] != 0 or r["fallbacks"] > 0 or r["infeasible"] > 0
    print(f"# load avg at end {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Every shipped mission, flown in lockstep to its end: did it complete, how well, at what cost.

One row per mission from its merged log: the outcome (the companion's end: mission complete, or why not), the
controllers that flew it, tracking RMSE / max, the EKF's position error, EKF divergence resets, fallback ticks,
solve time mean / p99, and the flight's simulated and wall time. Not a test (all of them take ~6 CPU
minutes); tests/flights/test_missions_complete.py flies the agile ones in CI. Lockstep flights are deterministic per
seed, except that ``controller: auto`` measures solve times at start-up, so a loaded machine may pick the
other controller.

    .venv/bin/python bench/bench_missions.py                 # all of missions/, one process per core
    .venv/bin/python bench/bench_missions.py --jobs 1 polygon_agile zigzag
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

REPO = Path(__file__).resolve().parent.parent


def fly_one(path: Path, log_dir: Path) -> dict:
    """One lockstep flight in this process; its output goes nowhere (the row says what happened)."""
    from companion.mission.schema import load_mission
    from mpcflight.fly import FlyOptions, fly_in_process

    t0 = time.perf_counter()
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
        result = fly_in_process(load_mission(path), path, FlyOptions(log_dir=log_dir, progress=False))
    row = {"mission": path.stem, "rc": result.returncode, "wall_s": time.perf_counter() - t0}
    s = result.summary
    if s is None:
        return row | {"outcome": "no log"}
    ends = [e.message for e in s.events if e.source == "/companion/events" and e.kind in ("land", "fault")]
    row |= {
        "outcome": "complete" if "mission complete: landing" in ends else (ends[-1] if ends else "?"),
        "controllers": "+".join(f"{k} {v}" for k, v in s.controllers.items()),
        "rmse_cm": 100 * s.track.rmse_m if s.track else float("nan"),
        "max_cm": 100 * s.track.max_m if s.track else float("nan"),
        "ekf_cm": 100 * s.estimate.rmse_m if s.estimate else float("nan"),
        "divergences": sum(1 for e in s.events if e.kind == "ekf" and "diverged" in e.message),
        "fallbacks": sum(s.fallbacks.values()),
        "solve_mean_ms": 1e3 * s.solve.mean_s if s.solve else float("nan"),
        "solve_p99_ms": 1e3 * s.solve.p99_s if s.solve else float("nan"),
        "flight_s": s.duration_s,
    }
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("missions", nargs="*", help="mission names in missions/ (default: all)")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="flights at once")
    parser.add_argument("--log-dir", type=Path, default=None, help="keep the logs here (default: a temp dir)")
    args = parser.parse_args(argv)
    names = args.missions or sorted(p.stem for p in (REPO / "missions").glob("*.yaml"))
    paths = [REPO / "missions" / f"{n}.yaml" for n in names]
    missing = [p.name for p in paths if not p.exists()]
    if missing:
        parser.error(f"no such mission: {', '.join(missing)}")
    with tempfile.TemporaryDirectory() as tmp:
        log_dir = args.log_dir or Path(tmp)
        t0 = time.perf_counter()
        with ProcessPoolExecutor(max(1, args.jobs)) as pool:
            rows = list(pool.map(fly_one, paths, [log_dir] * len(paths)))
        total_s = time.perf_counter() - t0
    print(f"{'mission':18s} {'outcome':10s} {'RMSE cm':>8s} {'max cm':>7s} {'EKF cm':>7s} {'div':>4s} "
          f"{'fallb':>6s} {'solve ms':>8s} {'p99 ms':>7s} {'flight s':>8s} {'wall s':>7s}  controllers")
    for r in rows:
        outcome = r["outcome"] if r["outcome"] == "complete" else f"rc {r['rc']}"
        print(f"{r['mission']:18s} {outcome:10s} {r.get('rmse_cm', float('nan')):8.2f} "
              f"{r.get('max_cm', float('nan')):7.2f} {r.get('ekf_cm', float('nan')):7.2f} "
              f"{r.get('divergences', 0):4d} {r.get('fallbacks', 0):6d} {r.get('solve_mean_ms', float('nan')):8.2f} "
              f"{r.get('solve_p99_ms', float('nan')):7.2f} {r.get('flight_s', 0.0):8.1f} "
              f"{r['wall_s']:7.1f}  {r.get('controllers', '')}")
        if r["outcome"] != "complete":
            print(f"{'':18s} ({r['outcome']})")
    failed = [r["mission"] for r in rows if r["outcome"] != "complete"]
    print(f"{len(rows) - len(failed)}/{len(rows)} completed in {total_s:.0f} s wall with {args.jobs} jobs"
          + (f"; not completed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Deadline misses of real-time flights: issue 3's "in real time, a 60 s flight with zero deadline misses".

Flies each mission in real time (plant and companion as two processes over UDP, as `mpcflight fly --realtime`)
and prints, per flight, the deadline misses, the tick lateness (median / p99 / max) and the solve time, read
back from the flight's log. Not a test: how many misses a machine has depends on what else it runs, so run it
on a quiet machine.

    .venv/bin/python bench/bench_realtime.py                       # 60 s hover and 60 s of the Lissajous (1)
    .venv/bin/python bench/bench_realtime.py --seconds 20 --missions hover
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.mission.schema import load_mission
from mpcflight.analysis.summary import summarize
from mpcflight.fly import FlyOptions, fly
from mpcflight.logread import read_messages

REPO = Path(__file__).resolve().parent.parent


def path_of(name: str) -> Path:
    return REPO / "missions" / f"{name}.yaml"


def realtime_mission(name: str, seconds: float, tmp: Path) -> Path:
    """The mission file with its tracking phase cut (or repeated) to about ``seconds``."""
    data = yaml.safe_load(path_of(name).read_text())
    traj = data["trajectory"]
    if traj.get("type") == "hover":
        traj["duration_s"] = seconds
    else:  # whole periods of a periodic trajectory, at least ``seconds`` of them
        period_s = load_mission(path_of(name)).trajectory_obj().duration_s / int(traj.get("repeats", 1))
        traj["repeats"] = max(1, math.ceil(seconds / period_s))
    data["name"] = f"{name}_rt"
    path = tmp / f"{data['name']}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="tracking time per flight (default 60)")
    ap.add_argument("--missions", nargs="+", default=["hover", "lissajous_1"], help="missions/ names")
    args = ap.parse_args()
    worst = 0
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        for name in args.missions:
            path = realtime_mission(name, args.seconds, tmp)
            mission = load_mission(path)
            result = fly(mission, path, FlyOptions(realtime=True, log_dir=tmp / "logs", progress=False))
            if result.log_path is None:
                print(f"{name}: no log (rc {result.returncode})")
                worst = max(worst, 1)
                continue
            s = summarize(result.log_path)
            controls = [m.data for m in read_messages(result.log_path, {"/companion/control"})]
            late_ms = 1e3 * np.array([c["late_s"] for c in controls])
            solve_ms = 1e3 * np.array([c["solve_time_s"] for c in controls])
            rmse = f"{100 * s.track.rmse_m:.1f} cm" if s.track is not None else "-"
            print(f"{name:14s} flight {s.duration_s:6.1f} s  ticks {s.control_ticks:5d}  "
                  f"deadline misses {s.deadline_misses:3d}  "
                  f"late median {np.median(late_ms):.2f} p99 {np.percentile(late_ms, 99):.2f} "
                  f"max {late_ms.max():.2f} ms  solve p99 {np.percentile(solve_ms, 99):.2f} "
                  f"max {solve_ms.max():.2f} ms  RMSE {rmse}  rc {result.returncode}")
            worst = max(worst, result.returncode)
    return worst


if __name__ == "__main__":
    sys.exit(main())

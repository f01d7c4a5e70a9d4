"""Many-waypoint missions (issue 15): check time, peak memory and lockstep fly wall time by waypoint count.

The missions are survey (lawn-mower) paths: straight rows joined by half-circle turns, sampled every
``--spacing`` metres along the path, as a survey planner would hand them over. Before the sparse min-snap
solve, 150 waypoints took 72 s and 1.1 GB to check and 500 ran out of memory (a dense 19470 x 19470 KKT).

Columns: ``check s`` is ``mpcflight check MISSION`` as a user runs it (interpreter start-up and imports, ~1.5 s,
included); ``load s`` is ``load_mission`` alone (YAML, validation, the min-snap build, the schema's sampling
of the whole track) in a fresh process, ``peak MB`` that process's maximum resident set size (~90 MB of it is
the imports), ``ref ms`` the companion's ``mission_reference`` and ``tick us`` one control tick's reference
window (71 samples) there; ``fly s`` the wall time of ``mpcflight fly MISSION --log-dir DIR`` (lockstep, the default),
to the merged log's report, and ``flight s`` the simulated flight it contains (take-off, track, landing): the
flight lasts as long as its track at lockstep speed, the rest is set-up.

    .venv/bin/python bench/bench_waypoints.py                  # 150, 500, 1000, 5000 waypoints
    .venv/bin/python bench/bench_waypoints.py --counts 5000 20000 --no-fly
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

# A survey the LMPC can fly (its small-angle tilt bound leaves it ~1.3 m/s² horizontally): rows at up to 2 m/s,
# turns of 1.5 m radius at sqrt(a r) = 1.2 m/s. 5,000 waypoints 2 cm apart (100 m) are ~67 s of track.
ROW_M = 12.0
GAP_M = 3.0
MAX_SPEED_MPS = 2.0
MAX_ACC_MPS2 = 1.0


def survey_path(
    n: int, spacing_m: float = 0.02, row_m: float = ROW_M, gap_m: float = GAP_M, z_m: float = 1.5
) -> np.ndarray:
    """``n`` points ``spacing_m`` apart along a lawn-mower path: rows along x, half-circle turns of radius
    ``gap_m / 2`` between them, at height ``z_m``; it starts above the take-off point (ENU, relative to it), so
    that the take-off is a climb only."""
    r = 0.5 * gap_m
    lap = row_m + math.pi * r  # one row and the turn after it
    s = np.arange(n) * spacing_m
    k = np.floor(s / lap)
    u = s - k * lap
    forward = (k % 2) == 0
    sign = np.where(forward, 1.0, -1.0)
    x0 = np.where(forward, 0.0, row_m)
    on_row = u < row_m
    theta = np.where(on_row, 0.0, (u - row_m) / r)
    x = np.where(on_row, x0 + sign * u, x0 + sign * (row_m + r * np.sin(theta)))
    y = k * gap_m + np.where(on_row, 0.0, r * (1.0 - np.cos(theta)))
    return np.stack([x, y, np.full(n, z_m)], axis=1)


def survey_mission(n: int, spacing_m: float = 0.02, name: str | None = None, **limits: float) -> str:
    """Mission YAML of a ``survey_path`` of ``n`` waypoints, one flow sequence per line (micrometre precision:
    min-snap passes through every waypoint exactly, so rounding them to a millimetre 2 cm apart would be
    taken as millimetre wiggles at ~100 Hz)."""
    speed = limits.get("max_speed_mps", MAX_SPEED_MPS)
    acc = limits.get("max_acc_mps2", MAX_ACC_MPS2)
    pts = survey_path(n, spacing_m)
    lines = "\n".join(f"    - [{x:.6f}, {y:.6f}, {z:.6f}]" for x, y, z in pts)
    return (
        f"name: {name or f'survey_{n}'}\n"
        f"description: \"{n} waypoints {100 * spacing_m:g} cm apart along a survey path\"\n"
        "controller: {type: lmpc}\n"
        "trajectory:\n"
        "  type: waypoints\n"
        f"  max_speed_mps: {speed}\n"
        f"  max_acc_mps2: {acc}\n"
        "  waypoints_enu_m:\n"
        f"{lines}\n"
        "start_hold_s: 0.5\n"
        "end_hold_s: 0.5\n"
        "plant: {airframe: default_quad, seed: 1}\n"
    )


_CHECK = """
import json, resource, sys, time
import numpy as np
from companion.mission.schema import load_mission
from companion.mission.reference import mission_reference
t0 = time.perf_counter()
m = load_mission(sys.argv[1])
t1 = time.perf_counter()
ref = mission_reference(m)
t2 = time.perf_counter()
horizon = np.arange(71) * 0.025
ticks = np.linspace(ref.track_start_s, ref.track_end_s, 1000)
for t in ticks:
    ref.window(t + horizon)
t3 = time.perf_counter()
traj = m.trajectory_obj()
print(json.dumps({"load_s": t1 - t0, "ref_s": t2 - t1, "tick_s": (t3 - t2) / ticks.size, "track_s": traj.duration_s,
                  "max_speed_mps": traj.max_speed_mps(), "max_acc_mps2": traj.max_acc_mps2(),
                  "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def check_one(path: Path) -> dict:
    """``load_mission`` in a fresh interpreter: its time (without the imports) and peak memory."""
    out = subprocess.run([sys.executable, "-c", _CHECK, str(path)], cwd=REPO, capture_output=True, text=True)
    if out.returncode != 0:
        return {"error": out.stderr.strip().splitlines()[-1]}
    return json.loads(out.stdout)


def check_cli(path: Path) -> float:
    """Wall time of ``mpcflight check MISSION`` as a user runs it (interpreter start and imports included)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "mpcflight", "check", str(path)], cwd=REPO, capture_output=True, check=True)
    return time.perf_counter() - t0


def fly_one(path: Path, log_dir: Path) -> dict:
    """``mpcflight fly MISSION --log-dir DIR`` (lockstep): wall time, exit code, the flight's duration."""
    from mpcflight.analysis.summary import summarize

    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-m", "mpcflight", "fly", str(path), "--log-dir", str(log_dir), "--no-progress"],
        cwd=REPO, capture_output=True, text=True,
    )
    row: dict = {"fly_wall_s": time.perf_counter() - t0, "rc": out.returncode}
    logs = sorted(log_dir.glob(f"{path.stem}-*.mcap"))
    if logs:
        s = summarize(logs[-1])
        row |= {"flight_s": s.duration_s, "rmse_cm": 100 * s.track.rmse_m if s.track else float("nan")}
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--counts", type=int, nargs="+", default=[150, 500, 1000, 5000])
    parser.add_argument("--spacing", type=float, default=0.02, help="metres between waypoints")
    parser.add_argument("--no-fly", action="store_true", help="check only")
    args = parser.parse_args(argv)
    print(f"survey path: rows {ROW_M:g} m, turns of radius {GAP_M / 2:g} m, waypoints {100 * args.spacing:g} cm "
          f"apart; max_speed {MAX_SPEED_MPS:g} m/s, max_acc {MAX_ACC_MPS2:g} m/s²")
    print(f"{'waypoints':>9s} {'path m':>7s} {'track s':>8s} {'v/a max':>11s} {'check s':>8s} {'load s':>7s} "
          f"{'peak MB':>8s} {'ref ms':>7s} {'tick us':>8s} {'fly s':>7s} {'flight s':>9s} {'RMSE cm':>8s} "
          f"{'rc':>3s}")
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.counts:
            path = Path(tmp) / f"survey_{n}.yaml"
            path.write_text(survey_mission(n, args.spacing))
            c = check_one(path)
            if "error" in c:
                print(f"{n:9d} check failed: {c['error']}")
                continue
            cli_s = check_cli(path)
            f = {} if args.no_fly else fly_one(path, Path(tmp) / "logs")
            nan = float("nan")
            print(f"{n:9d} {(n - 1) * args.spacing:7.1f} {c['track_s']:8.2f} "
                  f"{c['max_speed_mps']:5.2f}/{c['max_acc_mps2']:5.2f} {cli_s:8.2f} {c['load_s']:7.2f} "
                  f"{c['peak_mb']:8.0f} {1e3 * c['ref_s']:7.1f} {1e6 * c['tick_s']:8.0f} "
                  f"{f.get('fly_wall_s', nan):7.1f} {f.get('flight_s', nan):9.1f} {f.get('rmse_cm', nan):8.2f} "
                  f"{f.get('rc', ''):>3}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

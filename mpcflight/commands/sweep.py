"""`mpcflight sweep [SWEEP.yaml]`: a grid of lockstep flights, resumable, on local processes or a Dask cluster."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from flightcore.cli_args import positive_int, writable_dir
from mpcflight.commands import VERBS
from mpcflight.sweep import SweepError, load_sweep, report_sweep, run_sweep
from mpcflight.sweep.store import ResultStore

EXAMPLES = """examples:
  mpcflight sweep sweeps/table1.yaml                          # Table I: 5 x 6 grid x 10 trials, every core
  mpcflight sweep sweeps/table1.yaml --trials 3 --grid rate_hz=20,60
  mpcflight sweep --mission missions/lissajous_2.yaml --grid horizon=20:70:10 --set wind=[1.2,0,0]
  mpcflight sweep sweeps/table1.yaml --cluster tcp://scheduler:8786   # or --cluster local (a Dask LocalCluster)
  mpcflight sweep sweeps/table1.yaml --report                 # the table from what has finished, no flights
"""


def run(args: argparse.Namespace) -> int:
    if args.sweep is None and args.mission is None:
        print("sweep: give a sweep file or --mission", file=sys.stderr)
        return 2
    try:
        sweep = load_sweep(args.sweep, mission=args.mission, name=args.name, grid=args.grid, sets=args.set,
                           trials=args.trials)
        out_dir = args.out or Path("logs") / "sweeps" / sweep.name
        runs = sweep.runs()
        if args.dry_run:
            plan = ResultStore(out_dir).resume(runs, args.retry_failed)
            for run in plan.pending:
                print(f"{run.run_id}: {run.controller} {run.rate_hz:g} Hz x {run.horizon_steps} steps")
            print(f"{len(runs)} runs, {len(plan.done)} finished, {len(plan.pending)} to fly -> {out_dir}")
            return 0
        if args.report:
            outcome = report_sweep(sweep, out_dir)
            return 0 if outcome.cells else 1
        outcome = run_sweep(sweep, out_dir, cluster=args.cluster, workers=args.workers, progress=not args.no_progress,
                            retry_failed=args.retry_failed)
    except SweepError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except RuntimeError as exc:  # no Dask, no scheduler
        print(f"sweep: {exc}", file=sys.stderr)
        return 2
    if outcome.interrupted:
        # Every finished run is already in the store. Leave now: after the pool's workers were killed, the
        # interpreter's exit handlers can wait forever on the pool's manager thread (CPython's
        # concurrent.futures joins it at exit), and an interrupted command must end.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    print(f"sweep {sweep.name}: {outcome.flown} runs flown in {outcome.wall_s:.0f} s"
          + (f" on {outcome.backend}" if outcome.backend else ""))
    return 0 if outcome.failed == 0 else 1


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("sweep", help=VERBS["sweep"],
                       epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("sweep", type=Path, nargs="?", help="sweep file (sweeps/*.yaml; see docs/sweeps.md)")
    s.add_argument("--mission", type=Path, help="base mission (replaces the sweep file's)")
    s.add_argument("--name", help="sweep name (output folder logs/sweeps/NAME)")
    s.add_argument("--grid", action="append", default=[], metavar="KEY=VALUES",
                   help="a grid axis: 20,40,60 | 20:60:10 (inclusive) | a YAML list; replaces the file's axis")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a fixed override (YAML value)")
    s.add_argument("--trials", type=positive_int, help="trials per cell (seeds advance by the trial number)")
    s.add_argument("--out", type=writable_dir, help="output folder (default logs/sweeps/<name>)")
    s.add_argument("--workers", type=positive_int, help="parallel flights (default: every core)")
    s.add_argument("--cluster", metavar="ADDRESS",
                   help="run on Dask: a scheduler address (tcp://host:8786) or 'local' for a LocalCluster")
    s.add_argument("--retry-failed", action="store_true", help="fly failed runs again")
    s.add_argument("--dry-run", action="store_true", help="list the runs still to fly, fly nothing")
    s.add_argument("--report", action="store_true", help="write the table from the results so far, fly nothing")
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=run)

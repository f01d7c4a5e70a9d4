"""`mpcflight bench`: solver timing per controller and horizon, lockstep real-time factor, peers side by side."""

from __future__ import annotations

import argparse

from flightcore.cli_args import existing_file, positive_float, positive_int, writable_dir, writable_file
from mpcflight.bench.report import BenchOptions, run_bench
from mpcflight.commands import VERBS

PARTS = ("solvers", "realtime", "peers", "saturated")


def run(args: argparse.Namespace) -> int:
    parts = tuple(p for p in PARTS if p not in set(args.skip)) if args.only is None else tuple(args.only)
    opts = BenchOptions(short=args.short, parts=parts, solves=args.solves, peer_rate_hz=args.peer_rate_hz,
                        peer_horizon_steps=args.peer_horizon, peer_solves=args.peer_solves,
                        flight_track_s=args.track_s, out_dir=args.out, saturated_s=args.saturated_s)
    if args.horizons:
        opts.horizons = tuple(args.horizons)
    if args.mission:
        opts.mission = args.mission
    if args.flight_mission:
        opts.flight_mission = args.flight_mission
    report = run_bench(opts)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(report.to_json() + "\n", encoding="utf-8")
        print(f"numbers: {args.json}")
    failed = [r for r in report.realtime if not r.ok]
    return 1 if failed else 0


def register(sub: argparse._SubParsersAction) -> None:
    b = sub.add_parser("bench", help=VERBS["bench"])
    b.add_argument("--short", action="store_true", help="a quick pass (CI): fewer solves, short flights")
    b.add_argument("--only", nargs="+", choices=PARTS, help="run only these parts")
    b.add_argument("--skip", nargs="+", choices=PARTS, default=[], help="leave these parts out")
    b.add_argument("--horizons", type=positive_int, nargs="+",
                   help="horizons of the solver timing (default 20 30 50 70)")
    b.add_argument("--solves", type=positive_int, help="solves per controller and horizon (default 1000; short 150)")
    b.add_argument("--peer-rate-hz", type=positive_float, default=20.0, help="rate of the peers' OCP (default 20)")
    b.add_argument("--peer-horizon", type=positive_int, default=30, help="horizon of the peers' OCP (default 30)")
    b.add_argument("--peer-solves", type=positive_int, help="closed-loop solves per peer (default 400; short 40)")
    b.add_argument("--mission", type=existing_file, help="trajectory of the in-process parts (default lissajous_2)")
    b.add_argument("--flight-mission", type=existing_file,
                   help="mission of the lockstep flights (default the Table I one)")
    b.add_argument("--track-s", type=positive_float, help="shorten the lockstep flights' track to this many seconds")
    b.add_argument("--saturated-s", type=positive_float,
                   help="flight time of each saturated case (default 10 s; short 3 s)")
    b.add_argument("--out", type=writable_dir, help="keep the lockstep flights' logs here")
    b.add_argument("--json", type=writable_file, help="also write every number to this JSON file")
    b.set_defaults(func=run)

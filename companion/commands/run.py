"""`mpcflight run MISSION --url URL`: the companion alone, against an autopilot that is already running."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from companion.commands.common import load_mission_or_report
from companion.link.connection import DEFAULT_URL
from flightcore.signing import SigningKeyError, load_signing_key

if TYPE_CHECKING:
    from companion.app import FlightOutcome


def run(args: argparse.Namespace) -> int:
    from companion.app import CompanionOptions, run_companion

    mission = load_mission_or_report(args.mission)
    if mission is None:
        return 2
    try:
        signing_key = load_signing_key(args.signing_key) if args.signing_key else None
    except SigningKeyError as exc:
        print(f"companion: {exc}", file=sys.stderr)
        return 2
    opts = CompanionOptions(url=args.url, lockstep=args.lockstep, log_path=args.log, progress=not args.no_progress,
                            source_system=args.sysid, source_component=args.compid,
                            signing_key=signing_key)  # fmt: skip
    return report_outcome(asyncio.run(run_companion(mission, opts)))


def report_outcome(outcome: FlightOutcome) -> int:
    """Print how the flight ended; the return code (also ``companion.fly.fly_in_process``'s companion rc)."""
    print(f"companion: {outcome.reason} ({outcome.ticks} ticks, {outcome.deadline_misses} deadline misses, "
          f"fallbacks {outcome.fallbacks or 'none'})", file=sys.stderr)  # fmt: skip
    if outcome.reason == "stopped: landed and disarmed":
        return 130  # interrupted by the user, and the vehicle is safely down
    return 0 if outcome.ok else 1


def register(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("run", help="run the companion against an autopilot that is already running")
    r.add_argument("mission", type=Path)
    r.add_argument("--url", default=DEFAULT_URL, help="pymavlink connection string")
    r.add_argument("--lockstep", action="store_true", help="the autopilot is our plant in lockstep")
    r.add_argument("--log", type=Path, help="MCAP run log to write")
    r.add_argument("--sysid", type=int, default=1)
    r.add_argument("--compid", type=int, default=191)
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--signing-key", type=Path, metavar="FILE",
                   help="MAVLink 2 signing key file (32 raw bytes or 64 hex); off by default (MAVSDK cannot sign)")
    r.set_defaults(func=run)

"""`mpcflight fly MISSION`: plant + companion as two processes, one merged log, a summary."""

from __future__ import annotations

import argparse
from pathlib import Path

from companion.commands.common import load_mission_or_report


def run(args: argparse.Namespace) -> int:
    from companion.fly import FlyOptions, fly

    mission = load_mission_or_report(args.mission)
    if mission is None:
        return 2
    opts = FlyOptions(realtime=args.realtime, log_dir=args.log_dir, gcs=args.gcs, progress=not args.no_progress,
                      keep_parts=args.keep_parts, signing_key_file=args.signing_key)  # fmt: skip
    return fly(mission, args.mission, opts).returncode


def register(sub: argparse._SubParsersAction) -> None:
    f = sub.add_parser("fly", help="fly a mission against the plant (two processes, lockstep by default)")
    f.add_argument("mission", type=Path)
    f.add_argument("--realtime", action="store_true", help="wall-clock time instead of lockstep")
    f.add_argument("--log-dir", type=Path, default=Path("logs"))
    f.add_argument("--gcs", action="store_true", help="also stream to a ground station on UDP 14550")
    f.add_argument("--keep-parts", action="store_true", help="keep the per-process log parts")
    f.add_argument("--no-progress", action="store_true")
    f.add_argument("--signing-key", type=Path, metavar="FILE", help="sign the link both ways with this key file")
    f.set_defaults(func=run)

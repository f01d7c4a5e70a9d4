"""`mpcflight` (also `python -m companion`): fly missions, run the companion, check mission files."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from pathlib import Path

from companion.link.connection import DEFAULT_URL


def _load(path: Path):
    from companion.mission.schema import MissionError, load_mission

    try:
        return load_mission(path)
    except MissionError as exc:
        print(str(exc), file=sys.stderr)
        return None
    except OSError as exc:
        print(f"{path}: cannot read: {exc.strerror}", file=sys.stderr)
        return None


def cmd_fly(args: argparse.Namespace) -> int:
    from companion.fly import FlyOptions, fly

    mission = _load(args.mission)
    if mission is None:
        return 2
    opts = FlyOptions(realtime=args.realtime, log_dir=args.log_dir, gcs=args.gcs, progress=not args.no_progress,
                      keep_parts=args.keep_parts)  # fmt: skip
    return fly(mission, args.mission, opts).returncode


def cmd_run(args: argparse.Namespace) -> int:
    from companion.app import CompanionOptions, run_companion

    mission = _load(args.mission)
    if mission is None:
        return 2
    opts = CompanionOptions(url=args.url, lockstep=args.lockstep, log_path=args.log, progress=not args.no_progress,
                            source_system=args.sysid, source_component=args.compid)  # fmt: skip
    outcome = asyncio.run(run_companion(mission, opts))
    print(f"companion: {outcome.reason} ({outcome.ticks} ticks, {outcome.deadline_misses} deadline misses, "
          f"fallbacks {outcome.fallbacks or 'none'})", file=sys.stderr)  # fmt: skip
    return 0 if outcome.ok else 1


def cmd_check(args: argparse.Namespace) -> int:
    bad = 0
    for path in args.missions:
        mission = _load(path)
        if mission is None:
            bad += 1
        else:
            print(f"{path}: OK ({mission.name}, {mission.trajectory_obj().duration_s:.1f} s of track)")
    return 2 if bad else 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mpcflight", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)

    f = sub.add_parser("fly", help="fly a mission against the plant (two processes, lockstep by default)")
    f.add_argument("mission", type=Path)
    f.add_argument("--realtime", action="store_true", help="wall-clock time instead of lockstep")
    f.add_argument("--log-dir", type=Path, default=Path("logs"))
    f.add_argument("--gcs", action="store_true", help="also stream to a ground station on UDP 14550")
    f.add_argument("--keep-parts", action="store_true", help="keep the per-process log parts")
    f.add_argument("--no-progress", action="store_true")
    f.set_defaults(func=cmd_fly)

    r = sub.add_parser("run", help="run the companion against an autopilot that is already running")
    r.add_argument("mission", type=Path)
    r.add_argument("--url", default=DEFAULT_URL, help="pymavlink connection string")
    r.add_argument("--lockstep", action="store_true", help="the autopilot is our plant in lockstep")
    r.add_argument("--log", type=Path, help="MCAP run log to write")
    r.add_argument("--sysid", type=int, default=1)
    r.add_argument("--compid", type=int, default=191)
    r.add_argument("--no-progress", action="store_true")
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("check", help="validate mission files")
    c.add_argument("missions", type=Path, nargs="+")
    c.set_defaults(func=cmd_check)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(name)s %(levelname)s %(message)s")  # fmt: skip
    return args.func(args)

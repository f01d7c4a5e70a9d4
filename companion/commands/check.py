"""`mpcflight check MISSION...`: validate mission files; errors name the line and the field."""

from __future__ import annotations

import argparse
from pathlib import Path

from companion.commands.common import load_mission_or_report


def run(args: argparse.Namespace) -> int:
    bad = 0
    for path in args.missions:
        mission = load_mission_or_report(path)
        if mission is None:
            bad += 1
        else:
            print(f"{path}: OK ({mission.name}, {mission.trajectory_obj().duration_s:.1f} s of track)")
    return 2 if bad else 0


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("check", help="validate mission files")
    c.add_argument("missions", type=Path, nargs="+")
    c.set_defaults(func=run)

"""`mpcflight check MISSION...`: validate mission files; errors name the line and the field.

The ``plant:`` block is judged too, by the plant's own check (``plant.config.check_plant_block``: schema,
airframe, faults), so that a mission that passes ``check`` is one ``fly`` accepts.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from companion.mission.document import MissionError, read_document
from mpcflight.commands import VERBS


def run(args: argparse.Namespace) -> int:
    bad = 0
    for path in args.missions:
        try:
            document = read_document(path)
            # The YAML document first (PyYAML only): a broken or hostile file is refused before the schema's
            # numerical stack is even imported, in the time the interpreter takes to start.
            from companion.mission.schema import mission_from_document
            from plant.config import check_plant_block

            mission = mission_from_document(document, check_plant=check_plant_block)
        except MissionError as exc:
            print(str(exc), file=sys.stderr)
            bad += 1
        except OSError as exc:  # the vehicle model's path, unreadable
            print(f"{path}: cannot read: {exc.strerror}", file=sys.stderr)
            bad += 1
        else:
            print(f"{path}: OK ({mission.name}, {mission.trajectory_obj().duration_s:.1f} s of track)")
    return 2 if bad else 0


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("check", help=VERBS["check"])
    c.add_argument("missions", type=Path, nargs="+")
    c.set_defaults(func=run)

"""`mpcflight fly MISSION`: plant + companion as two processes, one merged log, a summary."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from flightcore.cli_args import writable_dir
from mpcflight.commands import VERBS
from mpcflight.fly import FlyOptions, fly
from mpcflight.reporting import load_mission_or_report

if TYPE_CHECKING:  # the schema imports the trajectories (scipy): seconds that `mpcflight --help` need not wait
    from companion.mission.schema import Mission


def run(args: argparse.Namespace) -> int:
    mission = load_mission_or_report(args.mission)
    if mission is None:
        return 2
    mission = with_faults(mission, args.fault)
    opts = FlyOptions(realtime=args.realtime, log_dir=args.log_dir, gcs=args.gcs, progress=not args.no_progress,
                      keep_parts=args.keep_parts, signing_key_file=args.signing_key)
    return fly(mission, args.mission, opts).returncode


def with_faults(mission: Mission, specs: list[str]) -> Mission:
    """``--fault`` specs appended to the mission's plant faults; the plant validates them (``fly`` runs
    ``plant --check`` on the conditions it writes), so the companion needs no knowledge of the fault kinds."""
    if not specs:
        return mission
    plant = dict(mission.plant or {})
    plant["faults"] = [*(plant.get("faults") or []), *specs]
    return mission.model_copy(update={"plant": plant})


def register(sub: argparse._SubParsersAction) -> None:
    f = sub.add_parser("fly", help=VERBS["fly"])
    f.add_argument("mission", type=Path)
    f.add_argument("--realtime", action="store_true", help="wall-clock time instead of lockstep")
    f.add_argument("--log-dir", type=writable_dir, default="logs", metavar="DIR",
                   help="where the merged log goes (default logs/; the parts in DIR/.parts/<run>/ until merged)")
    f.add_argument("--gcs", action="store_true", help="also stream to a ground station on UDP 14550")
    f.add_argument("--keep-parts", action="store_true", help="keep the per-process log parts")
    f.add_argument("--no-progress", action="store_true")
    f.add_argument("--signing-key", type=Path, metavar="FILE", help="sign the link both ways with this key file")
    f.add_argument("--fault", action="append", default=[], metavar="KIND@START+DURATION[:key=value,...]",
                   help="inject a fault in the plant (repeatable; added to the mission's plant faults; "
                        "docs/faults.md), e.g. packet_loss@2+3:loss_pct=30")
    f.set_defaults(func=run)

"""`mpcflight run MISSION --url URL`: the companion alone, against an autopilot that is already running.

Every run is logged (``logs/<mission>-<time>-<pid>.mcap`` unless ``--log`` names the file, ``--no-log`` for
none) and ends with the flight summary ``fly`` prints, from that log (``mpcflight.analysis.summary``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from companion.flight.companion import Companion, CompanionOptions, FlightOutcome, install_stop_handlers
from companion.link.autopilot import READY_TIMEOUT_S
from companion.link.connection import DEFAULT_URL, URL_FORMS, LinkError, check_url
from companion.link.self_faults import SelfFault, parse_self_fault
from flightcore.cli_args import float_range, int_range, path_problem, writable_file
from flightcore.signing import SigningKeyError, load_signing_key
from mpcflight.analysis.summary import print_summary
from mpcflight.commands import VERBS
from mpcflight.reporting import load_mission_or_report, report_outcome

if TYPE_CHECKING:
    from companion.mission.schema import Mission


def run(args: argparse.Namespace) -> int:
    mission = load_mission_or_report(args.mission)
    if mission is None:
        return 2
    try:
        signing_key = load_signing_key(args.signing_key) if args.signing_key else None
    except SigningKeyError as exc:
        print(f"companion: {exc}", file=sys.stderr)
        return 2
    log_path = None if args.no_log else (args.log or default_log_path(mission.name))
    created: list[Path] = []
    if log_path is not None:
        problem = path_problem(log_path, directory=False)
        if problem is not None:  # the default logs/ folder (an explicit --log was checked when parsed)
            print(f"companion: cannot write the run log {log_path} (--log FILE, --no-log): {problem}", file=sys.stderr)
            return 2
        created = _make_parents(log_path)
    # An autopilot that never answers is one more reason to give up at --ready-timeout, not only later ones.
    opts = CompanionOptions(url=args.url, lockstep=args.lockstep, log_path=log_path, progress=not args.no_progress,
                            source_system=args.sysid, source_component=args.compid,
                            connect_timeout_s=min(CompanionOptions.connect_timeout_s, args.ready_timeout),
                            signing_key=signing_key, ready_timeout_s=args.ready_timeout,
                            self_faults=tuple(args.inject_fault))
    outcome, unreachable = asyncio.run(_run_companion(mission, opts))
    if outcome is None:  # nothing flew and nothing was logged: leave nothing behind
        print(f"companion: --url {args.url}: {unreachable}", file=sys.stderr)
        if log_path is not None:
            log_path.unlink(missing_ok=True)
        for folder in reversed(created):
            with contextlib.suppress(OSError):
                folder.rmdir()
        return 2
    rc = report_outcome(outcome)
    if log_path is not None and log_path.exists() and not args.no_summary:
        print_summary(log_path, "run")
        print(f"log: {log_path}")  # not under --no-summary: `fly` prints its merged log's, not this part's
    return rc


async def _run_companion(mission: Mission, opts: CompanionOptions) -> tuple[FlightOutcome | None, str]:
    """``companion.flight.companion.run_companion``, except that a link that cannot be opened, or on which no
    autopilot answered, is (None, why): the run never began, so it is an argument error and its log holds nothing."""
    companion = Companion(mission, opts)
    install_stop_handlers(companion)
    try:
        return await companion.run(), ""
    except TimeoutError as exc:  # before OSError, its base class
        if companion.link.autopilot is None:
            return None, f"no autopilot HEARTBEAT within {opts.connect_timeout_s:g} s (--ready-timeout)"
        print(f"companion: {exc}", file=sys.stderr)
        return FlightOutcome(False, str(exc)), ""
    except (LinkError, OSError) as exc:
        if companion.link.autopilot is not None:
            raise
        return None, f"cannot open it: {exc.__cause__ or exc}"


def _make_parents(path: Path) -> list[Path]:
    """Create ``path``'s missing folders; those created, outermost first (removed again if nothing is logged)."""
    missing = []
    folder = path.parent
    while not folder.exists():
        missing.append(folder)
        folder = folder.parent
    path.parent.mkdir(parents=True, exist_ok=True)
    return missing[::-1]


def default_log_path(mission_name: str, log_dir: Path = Path("logs")) -> Path:
    """Where a run is logged when ``--log`` is not given: named as ``fly`` names its merged logs."""
    return log_dir / f"{mission_name}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.mcap"


def _url(text: str) -> str:
    try:
        return check_url(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _self_fault(text: str) -> SelfFault:
    try:
        return parse_self_fault(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def register(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("run", help=VERBS["run"])
    r.add_argument("mission", type=Path)
    r.add_argument("--url", type=_url, default=DEFAULT_URL, help=f"MAVLink connection string: {URL_FORMS}")
    r.add_argument("--lockstep", action="store_true", help="the autopilot is our plant in lockstep")
    r.add_argument("--log", type=writable_file,
                   help="MCAP run log to write (default: logs/<mission>-<time>-<pid>.mcap)")
    r.add_argument("--no-log", action="store_true", help="write no run log (and so print no flight summary)")
    r.add_argument("--no-summary", action="store_true",
                   help="do not print the flight summary (nor the log's path) after the flight")
    r.add_argument("--sysid", type=int_range(1, 255), default=1, help="our MAVLink system id, 1..255")
    r.add_argument("--compid", type=int_range(1, 255), default=191, help="our MAVLink component id, 1..255")
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--inject-fault", type=_self_fault, action="append", default=[],
                   metavar="KIND[:ARG]@START+DURATION",
                   help="a fault inside the companion, on the mission clock (repeatable): stale, position_stale, "
                        "position_offset:M (companion/link/self_faults.py), e.g. stale@8+3")
    r.add_argument("--ready-timeout", type=float_range(0.0, lo_open=True, unit="s"), default=READY_TIMEOUT_S,
                   metavar="S", help="wall seconds (> 0) to wait for the autopilot's first HEARTBEAT (at most 30 s) "
                   "and for it to report position, EKF and pre-arm ready (ArduCopter SITL takes ~45 s after boot; "
                   f"default {READY_TIMEOUT_S:g})")
    r.add_argument("--signing-key", type=Path, metavar="FILE",
                   help="MAVLink 2 signing key file (32 raw bytes or 64 hex); off by default (MAVSDK cannot sign)")
    r.set_defaults(func=run)

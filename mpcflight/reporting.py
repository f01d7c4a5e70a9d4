"""What a flight tells the user on stderr, the same for `run`, `fly` and the verbs that load missions: a mission's
problems (file:line:column: field: message) and how a flight ended, with its exit code."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from companion.flight.outcome import FlightOutcome
from companion.mission.schema import MissionError, load_mission


def load_mission_or_report(path: Path) -> Any:
    """The mission, or None after printing its problems (file:line:column: field: message) to stderr."""
    try:
        return load_mission(path)
    except MissionError as exc:
        print(str(exc), file=sys.stderr)
        return None
    except OSError as exc:
        print(f"{path}: cannot read: {exc.strerror}", file=sys.stderr)
        return None


def report_outcome(outcome: FlightOutcome) -> int:
    """Print how the flight ended; the return code, the end's (``FlightEnd.exit_code``: 130 for a stop the user
    asked for that ended safely down); also ``mpcflight.fly.fly_in_process``'s companion rc."""
    print(f"companion: {outcome.reason} ({outcome.ticks} ticks, {outcome.deadline_misses} deadline misses, "
          f"fallbacks {outcome.fallbacks or 'none'})", file=sys.stderr)
    return outcome.end.exit_code

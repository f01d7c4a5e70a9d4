"""Helpers shared by the verbs."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any


def load_mission_or_report(path: Path) -> Any:
    """The mission, or None after printing its problems (file:line:column: field: message) to stderr."""
    from companion.mission.schema import MissionError, load_mission

    try:
        return load_mission(path)
    except MissionError as exc:
        print(str(exc), file=sys.stderr)
        return None
    except OSError as exc:
        print(f"{path}: cannot read: {exc.strerror}", file=sys.stderr)
        return None

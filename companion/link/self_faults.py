"""Faults injected inside the companion, for flying its fault handling against a real autopilot.

The plant injects faults in the vehicle and the link (``python -m plant --fault``); a real PX4 or ArduCopter
cannot, so ``mpcflight run --inject-fault KIND@START+DURATION`` makes the companion itself lose what a real
fault would take away, on the mission clock (seconds after the companion took control):

* ``stale``: no position and attitude measurements reach the EKF (a dead mocap or a stalled reader): the
  stale-state fault, safe hover, the autopilot's Hold, then Land (or resume, with ``faults.resume``).
* ``position_stale``: position only.
* ``position_offset:M``: every position measurement is moved up by M metres (a jumped fix); the EKF's
  divergence test must catch it.

Everything else the autopilot sends still arrives and is logged, as it would be.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

KINDS = ("stale", "position_stale", "position_offset")
_SPEC = re.compile(r"^(?P<kind>[a-z_]+)(?::(?P<arg>[-+0-9.eE]+))?@(?P<start>[0-9.eE+]+)\+(?P<dur>[0-9.eE+]+)$")


@dataclass(frozen=True, slots=True)
class SelfFault:
    kind: str
    start_s: float  # mission time
    duration_s: float
    offset_m: float = 0.0

    def active(self, mission_t_s: float | None) -> bool:
        return mission_t_s is not None and self.start_s <= mission_t_s < self.start_s + self.duration_s


def parse_self_fault(text: str) -> SelfFault:
    """``KIND[:ARG]@START+DURATION`` (seconds of mission time); ValueError saying what is wrong."""
    m = _SPEC.match(text.strip())
    if m is None:
        raise ValueError(f"{text!r}: expected KIND[:ARG]@START+DURATION, e.g. stale@8+3 or position_offset:0.5@8+2")
    kind = m["kind"]
    if kind not in KINDS:
        raise ValueError(f"{text!r}: unknown kind {kind!r} (known: {', '.join(KINDS)})")
    start, dur = float(m["start"]), float(m["dur"])
    if not (math.isfinite(start) and math.isfinite(dur) and start >= 0.0 and dur > 0.0):
        raise ValueError(f"{text!r}: START must be >= 0 and DURATION > 0 (seconds), finite")
    offset = 0.0
    if kind == "position_offset":
        if m["arg"] is None or not math.isfinite(float(m["arg"])) or float(m["arg"]) == 0.0:
            raise ValueError(f"{text!r}: position_offset needs a non-zero offset in metres, e.g. position_offset:0.5")
        offset = float(m["arg"])
    elif m["arg"] is not None:
        raise ValueError(f"{text!r}: {kind} takes no argument")
    return SelfFault(kind, start, dur, offset)


class SelfFaults:
    """What the injected faults do to one incoming measurement message at a mission time."""

    def __init__(self, faults: tuple[SelfFault, ...] = ()) -> None:
        self.faults = tuple(faults)

    def __bool__(self) -> bool:
        return bool(self.faults)

    def drops(self, msg_type: str, mission_t_s: float | None) -> bool:
        for f in self.faults:
            if not f.active(mission_t_s):
                continue
            if f.kind == "stale" and msg_type in ("LOCAL_POSITION_NED", "ATTITUDE"):
                return True
            if f.kind == "position_stale" and msg_type == "LOCAL_POSITION_NED":
                return True
        return False

    def position_offset_up_m(self, mission_t_s: float | None) -> float:
        return sum(f.offset_m for f in self.faults if f.kind == "position_offset" and f.active(mission_t_s))

"""How a flight stands (``Phase``) and how it ended (``FlightEnd``).

The end is an enum, not a sentence: whether the flight went well and the exit code of ``mpcflight run`` come
from it, so no caller judges a flight by the words of its reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum


class Phase(StrEnum):
    CONNECT = "connect"
    PREARM = "prearm"
    FLY = "fly"
    LAND = "land"
    DONE = "done"


class FlightEnd(StrEnum):
    """Why the companion ended. The value is the reason as printed and logged, ``{}`` its details (``text``)."""

    MISSION_COMPLETE = "mission complete"  # `land: false`: the vehicle is left hovering at the end
    LANDED = "landed and disarmed"
    STOPPED_LANDED = "stopped: landed and disarmed"  # Ctrl-C / SIGTERM in flight
    STOPPED_BEFORE_TAKEOFF = "stopped before take-off"
    TAKEN_OVER_LANDED = "autopilot took over: landed and disarmed"
    TAKEN_OVER = "autopilot took over"
    LANDING_TIMEOUT = "landing did not finish in time"
    FAULT_LANDED = "fault ({}): landed and disarmed, mission abandoned"
    FAULT_AUTOPILOT_LANDED = "fault ({}): the autopilot landed and disarmed the vehicle"
    FAULT_LEFT_IN_HOLD = "fault ({}): the vehicle is left to the autopilot in Hold"
    LINK_LOST = "link lost: the autopilot's failsafe has the vehicle"
    AUTOPILOT_RESTARTED = "autopilot restarted mid-flight"
    AUTOPILOT_STOPPED_TICKING = "autopilot stopped ticking"
    NO_FRESH_STATE = "no fresh state: {}"
    NOT_TAKING_OVER = "not taking over a landing"
    OFFBOARD_REFUSED_BEFORE_ARMING = "offboard refused (MAV_RESULT {}): {} before arming"
    ARMING_REFUSED = "arming refused (MAV_RESULT {}{})"
    OFFBOARD_REFUSED = "offboard refused (MAV_RESULT {})"
    ERROR = "{}"  # outside the loop (an autopilot that never got ready, a timeout): the reason is the error's

    def text(self, *details: object) -> str:
        """The reason with its details filled in (the value itself when it has none)."""
        return self.value.format(*details)

    @property
    def ok(self) -> bool:
        """The mission was flown to its end and the vehicle is where it should be."""
        return self in (FlightEnd.MISSION_COMPLETE, FlightEnd.LANDED)

    @property
    def exit_code(self) -> int:
        """``mpcflight run``'s (and ``fly``'s companion) return code: 130 for a stop the user asked for that
        ended safely down, 0 for a flight that went well, 1 for anything else."""
        if self is FlightEnd.STOPPED_LANDED:
            return 130
        return 0 if self.ok else 1


@dataclass
class FlightOutcome:
    ok: bool
    reason: str
    ticks: int = 0
    deadline_misses: int = 0
    fallbacks: dict[int, int] = field(default_factory=dict)
    faults: int = 0  # stale-state / link faults in flight
    ekf_resets: int = 0  # divergence resets and restarts after a fault
    end: FlightEnd = FlightEnd.ERROR

"""Which faults are active at plant time t.

A fault's window is [start, start + duration) in integer microseconds of the plant clock. ``after: boot``
windows are known from the start; ``after: offboard`` windows become known at the first Offboard engagement
(``engage_offboard``) and count from it, so a mission author writes faults in mission time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

NEVER_US = 2**62


@dataclass
class ScheduledFault:
    index: int  # position in the conditions' list (stable name in logs and stats)
    fault: Any  # a plant.faults.config model
    start_us: int | None = None  # None: its reference (Offboard) has not happened yet
    end_us: int | None = None
    active: bool = False
    done: bool = False

    @property
    def kind(self) -> str:
        return self.fault.kind

    def label(self) -> str:
        return f"#{self.index} {self.fault.label()}"

    def fraction(self, t_us: int) -> float:
        """How far into its window ``t_us`` is (0 at start, 1 at the end; clipped)."""
        if self.start_us is None or self.end_us is None:
            return 0.0
        return min(max((t_us - self.start_us) / (self.end_us - self.start_us), 0.0), 1.0)

    def covers(self, t_us: int) -> bool:
        return self.start_us is not None and self.start_us <= t_us < self.end_us  # type: ignore[operator]


@dataclass(frozen=True)
class Transition:
    t_us: int
    started: bool  # False: ended
    fault: ScheduledFault


class Schedule:
    def __init__(self, faults: Sequence[Any]) -> None:
        self.faults = [ScheduledFault(i, f) for i, f in enumerate(faults)]
        self.offboard_us: int | None = None
        for sf in self.faults:
            if sf.fault.after == "boot":
                self._place(sf, 0)
        self._next_change_us = self._next_change()

    def _place(self, sf: ScheduledFault, ref_us: int) -> None:
        sf.start_us = ref_us + round(sf.fault.start_s * 1e6)
        sf.end_us = sf.start_us + max(1, round(sf.fault.duration_s * 1e6))

    @property
    def waiting_for_offboard(self) -> bool:
        return self.offboard_us is None and any(sf.fault.after == "offboard" for sf in self.faults)

    def engage_offboard(self, t_us: int) -> None:
        """The first Offboard engagement: place every ``after: offboard`` window (later ones change nothing)."""
        if self.offboard_us is not None:
            return
        self.offboard_us = int(t_us)
        for sf in self.faults:
            if sf.fault.after == "offboard":
                self._place(sf, self.offboard_us)
        self._next_change_us = self._next_change()

    def _next_change(self) -> int:
        times = [sf.end_us if sf.active else sf.start_us for sf in self.faults
                 if not sf.done and sf.start_us is not None]
        return min(times, default=NEVER_US)  # type: ignore[type-var]

    def update(self, t_us: int) -> list[Transition]:
        """Start and end every fault whose window edge is at or before ``t_us``, in time order."""
        if t_us < self._next_change_us:
            return []
        out: list[Transition] = []
        for sf in self.faults:
            if sf.done or sf.start_us is None:
                continue
            if not sf.active and sf.start_us <= t_us:
                sf.active = True
                out.append(Transition(sf.start_us, True, sf))
            if sf.active and sf.end_us <= t_us:  # type: ignore[operator]
                sf.active, sf.done = False, True
                out.append(Transition(sf.end_us, False, sf))  # type: ignore[arg-type]
        out.sort(key=lambda tr: (tr.t_us, tr.started))
        self._next_change_us = self._next_change()
        return out

    def active(self, kind: str | None = None) -> list[ScheduledFault]:
        return [sf for sf in self.faults if sf.active and (kind is None or sf.kind == kind)]

    def of_kind(self, kind: str) -> list[ScheduledFault]:
        return [sf for sf in self.faults if sf.kind == kind]

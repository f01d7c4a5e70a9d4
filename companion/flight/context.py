"""What the loop's parts share: the options the companion was started with, and ``Flight``, the face of the
orchestrator they see (the mission, the link, the autopilot's profile, the model and controllers, the phase and
the mission clock and its map to the reference's time, events, the end).

A Protocol rather than ``Companion`` itself, so that the parts import nothing above them. Model, controllers
and safe hover are read through it at each use: they are replaced once the autopilot's hover thrust is known.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from companion.control.fallback import SafeHover
from companion.control.types import MpcConfig
from companion.flight.log import CompanionLog
from companion.flight.mission_clock import MissionClock
from companion.flight.outcome import FlightEnd, Phase
from companion.flight.selection import ControllerSelection
from companion.link.autopilot import READY_TIMEOUT_S, CommandSpec
from companion.link.connection import DEFAULT_URL, MavlinkLink
from companion.link.self_faults import SelfFault
from companion.mission.reference import MissionReference
from companion.mission.schema import Mission
from companion.model.vehicle_model import VehicleModel


@dataclass
class CompanionOptions:
    url: str = DEFAULT_URL
    lockstep: bool = False
    log_path: Path | None = None
    source_system: int = 1
    source_component: int = 191
    connect_timeout_s: float = 30.0
    progress: bool = True
    signing_key: bytes | None = None  # MAVLink 2 signing secret (flightcore.signing.load_signing_key)
    ready_timeout_s: float = READY_TIMEOUT_S  # wall seconds to wait for the autopilot to be ready to fly
    self_faults: tuple[SelfFault, ...] = ()  # faults injected inside the companion (``run --inject-fault``)


class Flight(Protocol):
    mission: Mission
    opts: CompanionOptions
    model: VehicleModel
    selection: ControllerSelection
    safe: SafeHover
    link: MavlinkLink
    runlog: CompanionLog | None
    profile: Any  # the autopilot's (companion.link.autopilot), None until the first heartbeat
    phase: Phase
    reference: MissionReference | None
    t_fly0_s: float  # the autopilot's clock when the mission's clock was 0
    clock: MissionClock  # flight time (since t_fly0_s) -> the reference's time
    t_land_s: float  # when the LAND phase began
    stop_requested: bool

    @property
    def cfg(self) -> MpcConfig: ...

    def event(self, kind: str, message: str, level: int = logging.INFO) -> None: ...

    def end(self, end: FlightEnd, *details: object) -> None: ...

    async def command(self, spec: CommandSpec) -> int: ...

    async def hold_and_land(self, t_s: float, why: str) -> None: ...

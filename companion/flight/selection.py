"""Which controller flies when: the one the mission names, or the AF/PFM recipe per segment (`controller: auto`).

Every controller is built by its registered kind (``registry``) inside a fallback chain
(``control.fallback.build_chain``). Both controllers of an `auto` mission (the recipe's kinds,
``registry.recipe_kinds``: the LMPC and the NMPC) are built before the flight; a switch happens only at a segment
boundary and seeds a kind that takes a warm start (the NMPC) with the other's plan so the command does not jump.
An NMPC that overruns its budget in real time hands over to the LMPC for the rest of the flight.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from companion.control.config import controller_config
from companion.control.fallback import FallbackChain, build_chain
from companion.control.registry import controller_kind, recipe_kinds
from companion.control.types import MpcConfig
from companion.mission.schema import Mission
from companion.model.vehicle_model import VehicleModel
from companion.recipe.recipe import segments

OVERRUNS_BEFORE_HANDOVER = 3


@dataclass(frozen=True)
class PlannedSegment:
    """A span of mission time (s since the start of the flight's reference) and the controller for it."""

    t0_s: float
    t1_s: float
    controller: str
    reason: str
    details: dict = field(default_factory=dict)  # the recipe's metrics (af_/pfm_<controller>, rule), for the log


class ControllerSelection:
    def __init__(self, mission: Mission, model: VehicleModel, lockstep: bool) -> None:
        self.mission = mission
        self.model = model
        self.lockstep = lockstep
        kind = mission.controller.type
        self.kinds = recipe_kinds() if kind == "auto" else (kind,)
        self.configs = {k: controller_config(mission, k, lockstep=lockstep) for k in self.kinds}
        self.chains = {k: build_chain(k, model, self.configs[k]) for k in self.kinds}
        self.plan: list[PlannedSegment] = []
        self.active = self.kinds[0]
        self.nmpc_disabled = ""
        self._overruns = 0

    def plan_segments(self, track_start_s: float, duration_s: float) -> list[PlannedSegment]:
        """The recipe per track segment (mission time); fixed controllers get one segment."""
        if self.mission.controller.type != "auto":
            reason = f"mission says {self.active}"
            self.plan = [PlannedSegment(0.0, duration_s, self.active, reason,
                                        {"t0_s": 0.0, "t1_s": duration_s, "controller": self.active, "reason": reason})]
            return self.plan
        found = segments(self.mission, self.model)
        self.plan = [
            PlannedSegment(track_start_s + s.t0_s, track_start_s + s.t1_s, s.decision.controller, s.decision.reason,
                           s.as_dict() | {"t0_s": track_start_s + s.t0_s, "t1_s": track_start_s + s.t1_s})
            for s in found
        ]
        self.active = self.plan[0].controller if self.plan else "lmpc"
        return self.plan

    def wanted_at(self, mission_t_s: float) -> str:
        """The controller for this instant: before the track the first segment's, after it the last's."""
        if self.nmpc_disabled or not self.plan:
            return "lmpc" if self.nmpc_disabled else self.active
        for seg in self.plan:
            if mission_t_s < seg.t1_s:
                return seg.controller
        return self.plan[-1].controller

    @property
    def chain(self) -> FallbackChain:
        return self.chains[self.active]

    @property
    def cfg(self) -> MpcConfig:
        return self.configs[self.active]

    def switch(self, kind: str, yaw_cmd_rad: float) -> None:
        """Hand over at a boundary: the NMPC starts from the LMPC's plan; the LMPC restarts its own QP."""
        shifted = getattr(self.chains[self.active].primary, "shifted_plan", None)  # PlanReplay's, if it has one
        plan = shifted(1) if shifted is not None else None  # one tick on
        self.active = kind
        nxt = self.chains[kind]
        nxt.reset()
        if plan is not None and controller_kind(kind).warm_start:
            nxt.primary.warm_start(None, plan, dt_s=self.configs[self._other(kind)].dt_s, yaw_cmd_rad=yaw_cmd_rad)

    def _other(self, kind: str) -> str:
        return next((k for k in self.kinds if k != kind), kind)

    def note_solve(self, kind: str, solve_time_s: float) -> bool:
        """Counts NMPC budget overruns in real time; True when the NMPC must hand over to the LMPC."""
        if self.lockstep or kind != "nmpc" or "lmpc" not in self.chains:
            return False
        self._overruns = self._overruns + 1 if solve_time_s > self.configs["nmpc"].solve_budget_s else 0
        if self._overruns >= OVERRUNS_BEFORE_HANDOVER and not self.nmpc_disabled:
            self.nmpc_disabled = f"NMPC over its budget {self._overruns} ticks in a row"
            return True
        return False

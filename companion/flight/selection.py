"""Which controller flies when: the one the mission names, or the AF/PFM recipe per segment (`controller: auto`).

Every controller is built by its registered kind (``registry``) inside a fallback chain
(``control.fallback.build_chain``). Both controllers of an `auto` mission (the recipe's kinds,
``registry.recipe_kinds``: the LMPC and the NMPC) are built before the flight; a switch happens only at a segment
boundary and seeds a kind that takes a warm start (the NMPC) with the other's plan so the command does not jump.
An NMPC that overruns its budget in real time hands over to the LMPC for the rest of the flight.

A contouring mission (`controller: {type: mpcc}`) flies two kinds: the approach kind (``mpcc.approach``: the
NMPC or the LMPC) on the time-based reference before and after the track, the contouring kind along the track's
path. The flight hands the path over at plan time (``plan_segments(path=...)``); each switch to the contouring
kind restarts it on that path (``follow``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from companion.control.config import controller_config
from companion.control.contouring import ContouringState
from companion.control.fallback import FallbackChain, VelocityChain, build_chain
from companion.control.registry import controller_kind, recipe_kinds
from companion.control.types import MpcConfig
from companion.mission.paths import ArcLengthPath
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


def approach_kind(mission: Mission) -> str | None:
    """The kind that flies the take-off and the holds of a mission whose own kind flies only the track: MPCC's
    (it needs a path to be on) and the velocity kinds' (ArduCopter's GUIDED takes off on its own command only);
    None when the mission's kind flies all of it."""
    ctrl = mission.controller
    if ctrl.type == "mpcc":
        return ctrl.mpcc.approach
    if ctrl.type in ("velocity_mpc", "feedforward") and ctrl.velocity_mpc.approach != "none":
        return ctrl.velocity_mpc.approach
    return None


class ControllerSelection:
    def __init__(self, mission: Mission, model: VehicleModel, lockstep: bool) -> None:
        self.mission = mission
        self.model = model
        self.lockstep = lockstep
        kind = mission.controller.type
        self.approach = approach_kind(mission)  # flies the take-off and the holds, if the track's kind does not
        if self.approach is not None:  # the approach kind first: it flies the take-off
            self.kinds: tuple[str, ...] = (self.approach, kind)
        else:
            self.kinds = recipe_kinds() if kind == "auto" else (kind,)
        self.configs = {k: controller_config(mission, k, lockstep=lockstep) for k in self.kinds}
        self.chains = {k: build_chain(k, model, self.configs[k]) for k in self.kinds}
        self.plan: list[PlannedSegment] = []
        self.active = self.kinds[0]
        self.nmpc_disabled = ""
        self._overruns = 0
        self._path: tuple[ArcLengthPath, float] | None = None
        # the kind that follows a path (``ControllerKind.contouring``), if this flight has one
        self.contouring_kind = next((k for k in self.kinds if controller_kind(k).contouring), None)

    def plan_segments(self, track_start_s: float, duration_s: float,
                      path: tuple[ArcLengthPath, float] | None = None) -> list[PlannedSegment]:
        """The recipe per track segment (mission time); fixed controllers get one segment; a contouring mission
        three (approach, the contouring kind over the track, approach), ``path`` (the placed track's path and the
        distance to its end, ``paths.contouring_path``) being what its contouring kind follows."""
        if self.approach is not None:
            return self._plan_approach(track_start_s, duration_s, path)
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

    def _plan_approach(self, track_start_s: float, duration_s: float,
                       path: tuple[ArcLengthPath, float] | None) -> list[PlannedSegment]:
        """The approach kind, the mission's kind over the track, the approach kind again."""
        kind, approach = self.kinds[1], self.kinds[0]
        what = ""
        if kind == self.contouring_kind:
            if path is None:
                raise ValueError(f"controller {kind}: a contouring kind needs the track's path to follow")
            self._path = path
            what = f" ({path[1]:.2f} m of path)"
        track_end_s = track_start_s + self.mission.trajectory_obj().duration_s
        spans = ((0.0, track_start_s, approach, f"{kind} approach: take-off and start hold"),
                 (track_start_s, track_end_s, kind, f"mission says {kind}{what}"),
                 (track_end_s, duration_s, approach, f"{kind} approach: end hold"))
        self.plan = [PlannedSegment(t0, t1, name, reason, {"t0_s": t0, "t1_s": t1, "controller": name,
                                                           "reason": reason})
                     for t0, t1, name, reason in spans if t1 > t0]
        self.active = self.plan[0].controller
        return self.plan

    @property
    def contouring_state(self) -> ContouringState | None:
        """The active controller's progress along its path after its last solve; None unless it follows one."""
        if self.active != self.contouring_kind:
            return None
        return self.chains[self.active].primary.state  # type: ignore[attr-defined]  # ContouringController

    def wanted_at(self, mission_t_s: float) -> str:
        """The controller for this instant: before the track the first segment's, after it the last's."""
        if self.nmpc_disabled or not self.plan:
            return "lmpc" if self.nmpc_disabled else self.active
        for seg in self.plan:
            if mission_t_s < seg.t1_s:
                return seg.controller
        return self.plan[-1].controller

    @property
    def chain(self) -> FallbackChain | VelocityChain:
        return self.chains[self.active]

    @property
    def cfg(self) -> MpcConfig:
        return self.configs[self.active]

    def switch(self, kind: str, yaw_cmd_rad: float) -> None:
        """Hand over at a boundary: the NMPC starts from the LMPC's plan; the LMPC restarts its own QP; a
        contouring kind restarts on its path, never from the approach's plan."""
        shifted = getattr(self.chains[self.active].primary, "shifted_plan", None)  # PlanReplay's, if it has one
        plan = shifted(1) if shifted is not None else None  # one tick on
        self.active = kind
        nxt = self.chains[kind]
        nxt.reset()
        if kind == self.contouring_kind:  # no warm start from the approach: it starts on its path
            self.follow_path()
            return
        if plan is not None and controller_kind(kind).warm_start:
            nxt.primary.warm_start(None, plan, dt_s=self.configs[self._other(kind)].dt_s, yaw_cmd_rad=yaw_cmd_rad)

    def follow_path(self) -> None:
        """Hand the contouring controller the path (its progress restarts at the point nearest the vehicle)."""
        if self._path is None:
            raise ValueError(f"controller {self.active}: no path to follow (plan_segments was not given one)")
        self.chains[self.active].primary.follow(*self._path)  # type: ignore[attr-defined]  # ContouringController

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

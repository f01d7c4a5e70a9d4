"""The decisional recipe of section III-D: LMPC or NMPC from AF/PFM, the mission's needs and the budget.

Rules, in order (thresholds from the paper, fractions of 1):

1. budget: a controller is eligible when it is available and its measured p99 (``budget_percentile``) solve
   time is within its budget fraction (60 %) of its sample time. If the NMPC is not eligible the LMPC flies
   ("the budget allows nothing else"); if only the NMPC is, the NMPC flies.
2. ``mission.time_critical`` (waypoint steps): NMPC.
3. AF_LMPC < 50 %: NMPC (the LMPC's mean error degrades rapidly past this point).
4. ``mission.controller.max_error_matters`` and PFM_LMPC < 30 %: NMPC (small PFM means large maximum error).
5. otherwise (AF_LMPC >= 50 %): LMPC (it matches or beats the NMPC's mean error at its higher rate/horizon).

``Decision.feasibility_choice`` is what rules 2-5 pick; ``Decision.controller`` what flies after rule 1.
Long missions are judged per segment (``segments``) so the companion can switch at natural boundaries.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import Field
from pydantic.dataclasses import dataclass as pydantic_dataclass

from companion.mission.schema import Mission
from companion.mission.trajectories import Repeated, Trajectory
from companion.model.small_angle import small_angle_tilt_rad
from companion.model.vehicle_model import VehicleModel, load_vehicle_model
from companion.recipe.achievable import AccelerationSets, acceleration_sets, drag_shift
from companion.recipe.budget import CONTROLLERS, SolveTiming, controller_config, measure
from companion.recipe.feasibility import Feasibility, Weighting, feasibility, sample_weights
from flightcore.strict import STRICT_CONFIG

_BREAKPOINT_SIDE_S = 1e-6


@functools.cache
def default_small_angle_rad() -> float:
    """The LMPC set's tilt bound: 1 % linearisation error of the thrust direction (0.1415 rad, 8.1 deg)."""
    return small_angle_tilt_rad()


@pydantic_dataclass(frozen=True, config=STRICT_CONFIG)
class RecipeConfig:
    """Recipe settings. ``lmpc_small_angle_rad`` None = ``default_small_angle_rad()`` (docs/recipe.md)."""

    lmpc_small_angle_rad: float | None = Field(default=None, gt=0.0, lt=1.5)
    af_threshold: float = Field(default=0.5, ge=0.0, le=1.0)
    pfm_threshold: float = Field(default=0.3, le=1.0)
    sample_dt_s: float = Field(default=0.005, gt=0.0, le=0.1)
    weighting: Literal["time", "arc"] = "time"
    drag_frame: Literal["demand", "shifted"] = "demand"
    solves: int = Field(default=300, ge=0, le=100_000)
    budget_percentile: float = Field(default=99.0, gt=0.0, le=100.0)
    max_segment_s: float = Field(default=60.0, gt=0.0)
    min_segment_s: float = Field(default=2.0, ge=0.0)
    min_rest_s: float = Field(default=0.5, gt=0.0)

    @property
    def small_angle_rad(self) -> float:
        return default_small_angle_rad() if self.lmpc_small_angle_rad is None else self.lmpc_small_angle_rad


@dataclass(frozen=True)
class ReferenceAccelerations:
    """X: the reference accelerations of a track window, with the velocities that shift the sets."""

    t_s: np.ndarray
    acc_enu_mps2: np.ndarray
    vel_enu_mps: np.ndarray
    weights: np.ndarray

    @property
    def max_acc_mps2(self) -> float:
        return float(np.max(np.linalg.norm(self.acc_enu_mps2, axis=1)))

    @property
    def max_speed_mps(self) -> float:
        return float(np.max(np.linalg.norm(self.vel_enu_mps, axis=1)))


def reference_accelerations(
    traj: Trajectory, t0_s: float = 0.0, t1_s: float | None = None, dt_s: float = 0.005, weighting: Weighting = "time"
) -> ReferenceAccelerations:
    """Sample the track densely on [t0, t1] (track time).

    Both sides of every breakpoint are sampled too (1 us away): where the acceleration jumps (a trapezoid's
    ramp ends at full speed) the worst demand is the one-sided limit, which a grid alone would miss.
    """
    t1 = traj.duration_s if t1_s is None else t1_s
    if not (0.0 <= t0_s < t1 <= traj.duration_s + 1e-9):
        raise ValueError(f"window [{t0_s}, {t1}] s must lie inside the track [0, {traj.duration_s}] s")
    n = max(2, math.ceil((t1 - t0_s) / dt_s) + 1)
    bps = traj.breakpoints_s()
    near = np.concatenate([bps - _BREAKPOINT_SIDE_S, bps, bps + _BREAKPOINT_SIDE_S])
    t = np.unique(np.concatenate([np.linspace(t0_s, t1, n), near[(near > t0_s) & (near < t1)]]))
    s = traj.sample(t)
    return ReferenceAccelerations(t, s.acc_enu_mps2, s.vel_enu_mps, sample_weights(t, s.acc_enu_mps2, weighting))


@dataclass(frozen=True)
class Decision:
    controller: str  # what flies: "lmpc" or "nmpc"
    reason: str
    rule: str  # budget_only_lmpc | budget_only_nmpc | time_critical | af_low | max_error_pfm_low | af_high
    feasibility_choice: str  # what the feasibility and mission rules pick, before the budget
    metrics: dict[str, Feasibility]
    timings: dict[str, SolveTiming]
    sets: AccelerationSets
    reference: ReferenceAccelerations = field(repr=False)

    def as_dict(self) -> dict:
        return {
            "controller": self.controller, "reason": self.reason, "rule": self.rule,
            "feasibility_choice": self.feasibility_choice,
            "metrics": {k: v.as_dict() for k, v in self.metrics.items()},
            "timings": {k: v.as_dict() for k, v in self.timings.items()},
            "sets": self.sets.describe(),
            "reference": {"max_acc_mps2": self.reference.max_acc_mps2, "max_speed_mps": self.reference.max_speed_mps,
                          "samples": int(self.reference.t_s.size)},
        }


@dataclass(frozen=True)
class Segment:
    """Track time [t0_s, t1_s] (0 = the track's start, mission_reference's ``track_start_s``) and its choice."""

    t0_s: float
    t1_s: float
    decision: Decision

    def as_dict(self) -> dict:
        d = self.decision
        return {"t0_s": self.t0_s, "t1_s": self.t1_s, "controller": d.controller, "rule": d.rule,
                "reason": d.reason, "pfm_lmpc": d.metrics["lmpc"].pfm, "af_lmpc": d.metrics["lmpc"].af,
                "pfm_nmpc": d.metrics["nmpc"].pfm, "af_nmpc": d.metrics["nmpc"].af}


def mission_sets(mission: Mission, model: VehicleModel, config: RecipeConfig) -> AccelerationSets:
    lmpc_lim = controller_config(mission, "lmpc").limits(model)
    nmpc_lim = controller_config(mission, "nmpc").limits(model)
    return acceleration_sets(model, lmpc_lim, nmpc_lim, config.small_angle_rad)


def measure_budget(
    mission: Mission, model: VehicleModel, solves: int = 300, percentile: float = 99.0
) -> dict[str, SolveTiming]:
    return {kind: measure(mission, model, kind, solves, percentile) for kind in CONTROLLERS}


def evaluate(
    sets: AccelerationSets, model: VehicleModel, ref: ReferenceAccelerations, drag_frame: str = "demand"
) -> dict[str, Feasibility]:
    """Eq. 15-17 for both controllers, the linear drag at each sample's reference velocity included.

    ``"demand"`` (default): the demand a + D v / m is judged against the set at rest Y_0, so the ratios of
    PFM and AF are measured from hover (the controller's trim, docs/recipe.md). ``"shifted"``: a against
    Y_0 - D v / m, ratios measured from zero acceleration; there a sample with a = 0 scores 100 % at any
    cruise speed. FM is the same in both. p* and q* are returned as accelerations (a, not demand) either way.
    """
    shift = drag_shift(model, ref.vel_enu_mps)
    out = {}
    for kind in ("lmpc", "nmpc"):
        feasible = getattr(sets, kind)
        if drag_frame == "shifted":
            out[kind] = feasibility(ref.acc_enu_mps2, feasible, shift, ref.weights)
        elif drag_frame == "demand":
            f = feasibility(ref.acc_enu_mps2 - shift, feasible, None, ref.weights)
            k = f.worst_index
            out[kind] = dataclasses.replace(f, worst_acc_enu_mps2=f.worst_acc_enu_mps2 + shift[k],
                                            worst_boundary_enu_mps2=f.worst_boundary_enu_mps2 + shift[k])
        else:
            raise ValueError(f"drag_frame: expected 'demand' or 'shifted', got {drag_frame!r}")
    return out


def _pct(x: float) -> str:
    return f"{100.0 * x:.1f} %"


def _feasibility_rule(mission: Mission, metrics: dict[str, Feasibility], config: RecipeConfig) -> tuple[str, str, str]:
    lm = metrics["lmpc"]
    if mission.time_critical:
        return "nmpc", "time_critical", "time-critical waypoint task: NMPC's step response is faster, overshoots less"
    if lm.af < config.af_threshold:
        return "nmpc", "af_low", f"AF_LMPC {_pct(lm.af)} < {_pct(config.af_threshold)}: the LMPC's mean error degrades"
    if mission.controller.max_error_matters and lm.pfm < config.pfm_threshold:
        return "nmpc", "max_error_pfm_low", (
            f"the maximum error matters and PFM_LMPC {_pct(lm.pfm)} < {_pct(config.pfm_threshold)}"
        )
    why = f"AF_LMPC {_pct(lm.af)} >= {_pct(config.af_threshold)}"
    if mission.controller.max_error_matters:
        why += f" and PFM_LMPC {_pct(lm.pfm)} >= {_pct(config.pfm_threshold)}"
    return "lmpc", "af_high", why + ": the LMPC's higher rate and longer horizon track as well or better"


def _eligible(t: SolveTiming) -> bool:
    return t.available and t.fits is not False


def _budget_text(t: SolveTiming) -> str:
    if not t.available:
        return f"{t.controller.upper()} unavailable ({t.note})"
    if t.fits is None:
        return f"{t.controller.upper()} budget not measured"
    return (f"{t.controller.upper()} p{t.percentile:g} {1e3 * t.judged_s:.2f} ms = {_pct(t.share_judged)} of "
            f"{1e3 * t.dt_s:.0f} ms (budget {_pct(t.budget_fraction)})")


def decide(
    mission: Mission,
    model: VehicleModel,
    ref: ReferenceAccelerations,
    sets: AccelerationSets,
    timings: dict[str, SolveTiming],
    config: RecipeConfig,
) -> Decision:
    """Apply the rules to already computed reference samples, sets and timings."""
    metrics = evaluate(sets, model, ref, config.drag_frame)
    choice, rule, reason = _feasibility_rule(mission, metrics, config)
    lm_ok, nm_ok = _eligible(timings["lmpc"]), _eligible(timings["nmpc"])
    controller = choice
    budget = f"{_budget_text(timings['lmpc'])}; {_budget_text(timings['nmpc'])}"
    if not nm_ok and (choice == "nmpc" or not lm_ok):
        # no NMPC to fly; with neither within budget the LMPC, the cheaper, is the only hope
        controller, rule = "lmpc", "budget_only_lmpc"
        reason = f"{budget}: LMPC (the recipe alone: {choice.upper()}, {reason})"
    elif nm_ok and not lm_ok and choice == "lmpc":
        controller, rule = "nmpc", "budget_only_nmpc"
        reason = f"{budget}: NMPC (the recipe alone: LMPC, {reason})"
    return Decision(controller, reason, rule, choice, metrics, timings, sets, ref)


def choose(
    mission: Mission,
    model: VehicleModel | None = None,
    config: RecipeConfig | None = None,
    timings: dict[str, SolveTiming] | None = None,
) -> Decision:
    """The recipe for the whole track. ``timings`` None: measure both controllers (``config.solves`` each)."""
    cfg = config if config is not None else RecipeConfig()
    vm = model if model is not None else load_vehicle_model(mission.vehicle_model_path())
    timings = timings if timings is not None else measure_budget(mission, vm, cfg.solves, cfg.budget_percentile)
    ref = reference_accelerations(mission.trajectory_obj(), dt_s=cfg.sample_dt_s, weighting=cfg.weighting)
    return decide(mission, vm, ref, mission_sets(mission, vm, cfg), timings, cfg)


def natural_boundaries(traj: Trajectory, config: RecipeConfig) -> list[float]:
    """Track times where switching controller is natural: repeats, the middle of each stop, fixed windows.

    A stop is an interval of at least ``min_rest_s`` where the reference is at rest (zero speed and
    acceleration) strictly inside the track; pieces longer than ``max_segment_s`` are cut into equal windows;
    pieces shorter than ``min_segment_s`` are merged into their neighbour.
    """
    dur = traj.duration_s
    cuts: set[float] = set()
    if isinstance(traj, Repeated):
        cuts.update(k * traj.base.duration_s for k in range(1, traj.repeats))
    t = traj.dense_times_s(0.01)
    s = traj.sample(t)
    rest = (np.linalg.norm(s.vel_enu_mps, axis=1) < 1e-6) & (np.linalg.norm(s.acc_enu_mps2, axis=1) < 1e-6)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], rest.astype(int), [0]])))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        t0, t1 = t[a], t[b - 1]
        if a > 0 and b < t.size and t1 - t0 >= config.min_rest_s:
            cuts.add(0.5 * (t0 + t1))
    bounds = [0.0, *sorted(float(c) for c in cuts if 0.0 < c < dur), float(dur)]
    fine: list[float] = [0.0]
    for lo, hi in itertools.pairwise(bounds):
        k = max(1, math.ceil((hi - lo) / config.max_segment_s - 1e-9))
        fine += [lo + (hi - lo) * (i + 1) / k for i in range(k)]
    merged = [fine[0]]
    for b in fine[1:]:
        if b - merged[-1] < config.min_segment_s and b != dur:
            continue
        if b == dur and len(merged) > 1 and b - merged[-1] < config.min_segment_s:
            merged[-1] = b
            continue
        merged.append(b)
    return merged


def segments(
    mission: Mission,
    model: VehicleModel | None = None,
    config: RecipeConfig | None = None,
    timings: dict[str, SolveTiming] | None = None,
) -> list[Segment]:
    """The recipe per segment of the track (``natural_boundaries``); neighbours with the same controller are
    merged when the union, judged again, keeps that controller."""
    cfg = config if config is not None else RecipeConfig()
    vm = model if model is not None else load_vehicle_model(mission.vehicle_model_path())
    timings = timings if timings is not None else measure_budget(mission, vm, cfg.solves, cfg.budget_percentile)
    traj = mission.trajectory_obj()
    sets = mission_sets(mission, vm, cfg)

    def judge(t0: float, t1: float) -> Decision:
        ref = reference_accelerations(traj, t0, t1, cfg.sample_dt_s, cfg.weighting)
        return decide(mission, vm, ref, sets, timings, cfg)

    bounds = natural_boundaries(traj, cfg)
    spans: list[tuple[float, float, Decision]] = []
    for t0, t1 in itertools.pairwise(bounds):
        d = judge(t0, t1)
        if spans and spans[-1][2].controller == d.controller:
            union = judge(spans[-1][0], t1)
            if union.controller == d.controller:
                spans[-1] = (spans[-1][0], t1, union)
                continue
        spans.append((t0, t1, d))
    return [Segment(float(t0), float(t1), d) for t0, t1, d in spans]

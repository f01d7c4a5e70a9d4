"""The computational budget: each controller's measured solve time against its sample time (paper: < 60 %).

A controller is measured the way it will run: built from the mission's controller block, flying the mission's
track in the in-process closed loop (companion.control.closed_loop) on the companion's own model, warm
started, for a few hundred solves. ``ControlOutput.solve_time_s`` is the wall time around the solver
including its data update. The share judged is a high percentile (99th by default) over the sample time, so
a controller that fits leaves the paper's safety factor on almost every tick, not only on average (the
fallback chain holds every single solve to that budget). On a machine shared with other work the tail is the
machine's, not the solver's: ``percentile=50`` judges the median instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.control import closed_loop
from companion.control.config import base_config
from companion.control.config import controller_config as flight_config
from companion.control.linear_model import HoverLinearModel
from companion.control.registry import available
from companion.control.types import Controller, MpcConfig
from companion.control.yaw import world_from_hf
from companion.mission.schema import Mission
from companion.model.vehicle_model import VehicleModel

CONTROLLERS = ("lmpc", "nmpc")  # the pair the recipe's rules compare: registry.recipe_kinds() (a test holds them equal)


@dataclass(frozen=True)
class SolveTiming:
    """One controller's measured solve times (s) against its sample time; ``available`` False if not built."""

    controller: str
    available: bool
    note: str
    rate_hz: float
    horizon_steps: int
    budget_fraction: float
    solves: int = 0
    median_s: float = math.nan
    p99_s: float = math.nan
    max_s: float = math.nan
    not_solved: int = 0  # solves whose status was not accepted
    percentile: float = 99.0  # the statistic judged against the budget
    judged_s: float = math.nan  # that percentile of the solve times

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def measured(self) -> bool:
        return self.available and self.solves > 0

    @property
    def share_median(self) -> float:
        return self.median_s / self.dt_s

    @property
    def share_p99(self) -> float:
        return self.p99_s / self.dt_s

    @property
    def share_judged(self) -> float:
        return self.judged_s / self.dt_s

    @property
    def fits(self) -> bool | None:
        """The judged percentile within budget_fraction of the sample time; None when not measured."""
        if not self.measured:
            return None
        return bool(self.judged_s <= self.budget_fraction * self.dt_s)

    def as_dict(self) -> dict:
        def num(x: float) -> float | None:
            return None if not math.isfinite(x) else x

        return {
            "controller": self.controller, "available": self.available, "note": self.note,
            "rate_hz": self.rate_hz, "horizon_steps": self.horizon_steps, "dt_s": self.dt_s,
            "budget_fraction": self.budget_fraction, "solves": self.solves, "median_s": num(self.median_s),
            "p99_s": num(self.p99_s), "max_s": num(self.max_s), "share_median": num(self.share_median),
            "share_p99": num(self.share_p99), "percentile": self.percentile, "judged_s": num(self.judged_s),
            "share_judged": num(self.share_judged), "fits": self.fits, "not_solved": self.not_solved,
        }


def controller_config(mission: Mission, kind: str, *, capped: bool = True) -> MpcConfig:
    """The MpcConfig ``kind`` would fly this mission with (companion.control.config decides)."""
    return flight_config(mission, kind, capped=capped)


def _start_state(model: VehicleModel, mission: Mission, dt_s: float) -> np.ndarray:
    """At the track's first reference state, already trimmed: the loop times tracking, not a recovery."""
    s = mission.trajectory_obj().sample(0.0)
    yaw = float(s.yaw_rad[0])
    att_hf, _, _ = HoverLinearModel.build(model, dt_s).exact_trim(s.vel_enu_mps[0], s.acc_enu_mps2[0], np.zeros(3), yaw)
    roll, pitch = world_from_hf(float(att_hf[0]), float(att_hf[1]), yaw)
    return np.concatenate([s.pos_enu_m[0], s.vel_enu_mps[0], [roll, pitch, yaw]])


def measure(
    mission: Mission, model: VehicleModel, kind: str, solves: int = 300, percentile: float = 99.0
) -> SolveTiming:
    """Fly ``solves`` ticks of the mission's track with controller ``kind``; solves = 0 only checks it builds."""
    if solves < 0:
        raise ValueError(f"solves: must be >= 0, got {solves}")
    if not (math.isfinite(percentile) and 0.0 < percentile <= 100.0):
        raise ValueError(f"percentile: must be in (0, 100], got {percentile}")
    entry, why = available(kind)  # the controller registry: (None, why not) when its module does not import
    # a kind that cannot be built is still reported at its rate and horizon: the shared configuration's
    cfg = controller_config(mission, kind, capped=False) if entry is not None else base_config(mission, kind)
    base = {"controller": kind, "rate_hz": cfg.rate_hz, "horizon_steps": cfg.horizon_steps,
            "budget_fraction": cfg.solve_budget_fraction, "percentile": float(percentile)}
    if entry is None:
        return SolveTiming(available=False, note=why, **base)
    try:
        controller: Controller = entry.build(model, cfg)
    except Exception as exc:  # report, do not crash the plan: the recipe decides without it
        return SolveTiming(available=False, note=f"could not be built: {type(exc).__name__}: {exc}", **base)
    if solves == 0:
        return SolveTiming(available=True, note="not measured", **base)
    traj = mission.trajectory_obj()

    def ref_fn(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = traj.sample(np.ravel(t_s))
        return s.pos_enu_m, s.vel_enu_mps, s.acc_enu_mps2

    yaw = float(traj.sample(0.0).yaw_rad[0])
    result = closed_loop.fly(controller, model, model, ref_fn, _start_state(model, mission, cfg.dt_s),
                             duration_s=solves * cfg.dt_s, physics_dt_s=cfg.dt_s / 5.0, yaw_ref_rad=yaw)
    times = np.array([o.solve_time_s for o in result.outputs])
    bad = sum(o.status not in cfg.accepted_statuses for o in result.outputs)
    return SolveTiming(available=True, note="", solves=len(times), median_s=float(np.median(times)),
                       p99_s=float(np.percentile(times, 99)), max_s=float(np.max(times)), not_solved=bad,
                       judged_s=float(np.percentile(times, percentile)), **base)

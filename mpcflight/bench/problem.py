"""The benchmark's closed-loop problem: one model, one trajectory, one mismatch, shared by every controller.

The companion's identified model flies its "true" twin with 10 % more mass and drag (the plant mismatch of
the sweeps) plus a steady external force, along the paper's Lissajous (2) (periodic, so any number of solves
fits). Controllers are built from the same ``MpcConfig`` (rate, horizon, weights, limits), so ours and the
peers solve the same optimal control problem on the same states.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.control.closed_loop import ClosedLoopResult, ReferenceFn, fly
from companion.control.registry import BUILTIN_MODULES, available
from companion.control.types import Controller, ControlOutput, MpcConfig, MpcWeights, ReferenceWindow
from companion.mission.schema import load_mission
from companion.mission.trajectories import Trajectory
from companion.model.vehicle_model import VehicleModel, load_vehicle_model

__all__ = [
    "DEFAULT_MISSION",
    "BenchProblem",
    "ControllerFactory",
    "TimedController",
    "bench_problem",
    "our_controllers",
    "run_closed_loop",
]

DEFAULT_MISSION = Path(__file__).resolve().parent.parent.parent / "missions" / "lissajous_2.yaml"
MISMATCH = 1.1  # true mass and drag over the model's
EXT_FORCE_ENU_N = (0.3, -0.2, 0.0)  # a steady push (a light wind) the disturbance estimate must carry

ControllerFactory = Callable[[VehicleModel, MpcConfig], Controller]


def trajectory_reference(traj: Trajectory, periodic: bool) -> ReferenceFn:
    """A Trajectory as the closed loop's reference function; ``periodic`` wraps time over its duration."""

    def ref(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t_s, dtype=float)
        flat = np.mod(t.ravel(), traj.duration_s) if periodic else t.ravel()
        s = traj.sample(flat)
        shape = (*t.shape, 3)
        return s.pos_enu_m.reshape(shape), s.vel_enu_mps.reshape(shape), s.acc_enu_mps2.reshape(shape)

    return ref


@dataclass
class BenchProblem:
    model: VehicleModel
    truth: VehicleModel
    ref_fn: ReferenceFn
    x0: np.ndarray
    ext_force_enu_n: np.ndarray
    weights: MpcWeights = field(default_factory=MpcWeights)
    reference_mode: str = "full"
    settle_s: float = 1.0  # RMSE from here on (the first solves start from rest on the path)

    def config(self, rate_hz: float, horizon_steps: int) -> MpcConfig:
        return MpcConfig(rate_hz=rate_hz, horizon_steps=horizon_steps, weights=self.weights,
                         reference_mode=self.reference_mode)


def bench_problem(mission_path: Path = DEFAULT_MISSION) -> BenchProblem:
    """The Lissajous of ``mission_path`` (default: the paper's Lissajous (2)) on the mission's vehicle model."""
    mission = load_mission(mission_path)
    model = load_vehicle_model(mission.vehicle_model_path())
    truth = model.model_copy(update={"mass_kg": model.mass_kg * MISMATCH,
                                     "drag_lin_n_per_mps": tuple(MISMATCH * d for d in model.drag)})
    traj = mission.trajectory_obj()
    start = traj.sample(np.array([0.0]))
    end = traj.sample(np.array([traj.duration_s]))
    periodic = bool(np.allclose(start.pos_enu_m, end.pos_enu_m, atol=1e-6)
                    and np.allclose(start.vel_enu_mps, end.vel_enu_mps, atol=1e-6))
    x0 = np.concatenate([start.pos_enu_m[0], start.vel_enu_mps[0], np.zeros(3)])
    given = {k: v for k, v in mission.controller.weights.model_dump().items() if v is not None}
    weights = MpcWeights(**{k: tuple(v) if isinstance(v, list) else v for k, v in given.items()})
    return BenchProblem(model, truth, trajectory_reference(traj, periodic), x0, np.array(EXT_FORCE_ENU_N), weights,
                        mission.controller.reference_mode)


class TimedController:
    """Wraps a controller and times every solve from outside (the same clock for ours and the peers)."""

    def __init__(self, inner: Controller) -> None:
        self.inner = inner
        self.name = inner.name
        self.dt_s = inner.dt_s
        self.horizon_steps = inner.horizon_steps
        self.solve_times_s: list[float] = []

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        t0 = time.perf_counter()
        out = self.inner.solve(x0, dist_enu_n, ref)
        self.solve_times_s.append(time.perf_counter() - t0)
        return out

    def reset(self) -> None:
        self.inner.reset()


def run_closed_loop(
    problem: BenchProblem, controller: Controller, solves: int
) -> tuple[ClosedLoopResult, TimedController]:
    """``solves`` ticks of the closed loop (companion/control/closed_loop.py) with every solve timed."""
    timed = TimedController(controller)
    result = fly(timed, problem.model, problem.truth, problem.ref_fn, problem.x0, solves * controller.dt_s,
                 ext_force_enu_n=problem.ext_force_enu_n)
    return result, timed


def our_controllers() -> dict[str, ControllerFactory]:
    """The companion's trajectory controllers a mission can name (``registry.BUILTIN_MODULES``), those that
    import here; a contouring kind (MPCC) flies a path, not this benchmark's reference in time, and a velocity
    kind commands the autopilot's velocity loop, not this benchmark's attitude OCP."""
    out: dict[str, ControllerFactory] = {}
    for name in BUILTIN_MODULES:
        kind, _ = available(name)
        if kind is not None and not kind.contouring and kind.sends == "attitude_thrust":
            out[name] = kind.build
    return out

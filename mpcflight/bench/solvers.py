"""Per-solve timing and closed-loop accuracy of controllers on the benchmark problem.

Each controller flies the in-process closed loop (companion/control/closed_loop.py) for a number of solves;
every solve is timed from outside with the same clock, so ours and the peers are measured alike. Statistics
come from mpcflight.analysis.metrics (median, p99 by numpy's linear interpolation, max).
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from mpcflight.analysis.metrics import solve_time_stats
from mpcflight.bench.problem import BenchProblem, ControllerFactory, run_closed_loop

__all__ = ["SolverResult", "ratios", "run_solver"]


@dataclass(frozen=True)
class SolverResult:
    controller: str
    rate_hz: float
    horizon_steps: int
    solves: int
    build_s: float  # construction (problem setup, code generation) before the first solve
    median_ms: float
    p99_ms: float
    max_ms: float
    mean_ms: float
    iterations_median: float
    rmse_cm: float  # closed-loop position RMSE after the settling time
    statuses: dict[str, int]
    budget_fraction_p99: float  # p99 solve time over the sample time


def run_solver(
    name: str, factory: ControllerFactory, problem: BenchProblem, rate_hz: float, horizon_steps: int, solves: int
) -> SolverResult:
    """Build one controller for (rate, horizon) and fly ``solves`` ticks; the first solve (cold) is excluded."""
    cfg = problem.config(rate_hz, horizon_steps)
    t0 = time.perf_counter()
    controller = factory(problem.model, cfg)
    build_s = time.perf_counter() - t0
    result, timed = run_closed_loop(problem, controller, solves + 1)
    times = np.asarray(timed.solve_times_s[1:])
    stats = solve_time_stats(times)
    iters = [o.solver_iterations for o in result.outputs[1:]]
    return SolverResult(
        controller=name,
        rate_hz=rate_hz,
        horizon_steps=horizon_steps,
        solves=int(times.size),
        build_s=build_s,
        median_ms=1e3 * stats.p50_s,
        p99_ms=1e3 * stats.p99_s,
        max_ms=1e3 * stats.max_s,
        mean_ms=1e3 * stats.mean_s,
        iterations_median=float(np.median(iters)) if iters else float("nan"),
        rmse_cm=100.0 * result.rmse_m(after_s=min(problem.settle_s, 0.5 * float(result.t_s[-1]))),
        statuses=dict(Counter(o.status for o in result.outputs)),
        budget_fraction_p99=stats.p99_s * rate_hz,
    )


def ratios(peer: SolverResult, ours: SolverResult) -> tuple[float, float]:
    """(median solve time peer / ours, RMSE peer / ours): > 1 means ours is faster / more accurate."""
    rmse = peer.rmse_cm / ours.rmse_cm if ours.rmse_cm > 0 else float("inf")
    return peer.median_ms / ours.median_ms, rmse

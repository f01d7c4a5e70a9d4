"""The closed-loop real-time factor of lockstep flights: simulated seconds per wall second and per CPU second.

A lockstep flight is the plant and the companion taking turns (the plant waits for each setpoint, the companion
for each tick), so it keeps one core busy: sim s per CPU s is the flights-per-core throughput a sweep gets.
Flown through the sweep's own worker (mpcflight/sweep/worker.py: both sides on one event loop in the worker,
over loopback UDP), so these are the numbers a sweep sees, the log merge and summary included.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from mpcflight.bench.tick_costs import TickCosts, flight_job, measure_tick_costs, tick_cost_table
from mpcflight.sweep.worker import fly_run

__all__ = ["TABLE1_MISSION", "RealtimeResult", "lockstep_realtime", "tick_cost_table", "with_tick_costs"]

TABLE1_MISSION = Path(__file__).resolve().parent.parent.parent / "sweeps" / "missions" / "lissajous_table1.yaml"


@dataclass(frozen=True)
class RealtimeResult:
    controller: str  # asked for
    controller_flown: str  # what the companion's log says flew
    rate_hz: float
    horizon_steps: int
    ok: bool
    sim_s: float
    wall_s: float
    cpu_s: float  # the flight in the worker (plant, companion, log merge and summary)
    rtf: float  # sim s per wall s
    rtf_per_core: float  # sim s per CPU s
    rmse_cm: float | None
    error: str = ""
    tick_costs: TickCosts | None = None  # the same flight flown again, instrumented (``with_tick_costs``)


def lockstep_realtime(
    controller: str, out_dir: Path, mission: Path = TABLE1_MISSION, track_s: float | None = None
) -> RealtimeResult:
    """One lockstep flight of ``mission`` with ``controller`` at the paper's tuned pair; ``track_s`` shortens it."""
    run, job = flight_job(controller, out_dir, mission, track_s)
    rec = fly_run(job)
    sim, wall, cpu = rec.get("sim_duration_s") or 0.0, rec.get("wall_s") or 0.0, rec.get("cpu_s") or 0.0
    return RealtimeResult(
        controller=controller,
        controller_flown=str(rec.get("controller_flown", "")),
        rate_hz=run.rate_hz,
        horizon_steps=run.horizon_steps,
        ok=rec.get("status") == "ok",
        sim_s=sim,
        wall_s=wall,
        cpu_s=cpu,
        rtf=sim / wall if wall > 0 else 0.0,
        rtf_per_core=sim / cpu if cpu > 0 else 0.0,
        rmse_cm=100.0 * rec["rmse_m"] if isinstance(rec.get("rmse_m"), float) else None,
        error=str(rec.get("error", "")),
    )


def with_tick_costs(result: RealtimeResult, out_dir: Path, mission: Path = TABLE1_MISSION,
                    track_s: float | None = None) -> RealtimeResult:
    """``result`` with the per-tick cost table of the same flight, flown again instrumented in ``out_dir`` (its
    own flight and folder: the timers must not weigh on the factor measured uninstrumented)."""
    costs = measure_tick_costs(result.controller, out_dir, mission, track_s)
    return dataclasses.replace(result, tick_costs=costs)

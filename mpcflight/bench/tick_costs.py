"""Where a lockstep tick's wall time goes: per-part means and medians for one flight through the sweep's worker.

The loop's hot functions (companion and plant, see ``_TARGETS``) are wrapped for the duration of one flight with
``time.perf_counter_ns`` accumulators that attribute *exclusive* time to a part: a part's wrapper pauses the
part it interrupts, so nested calls (the EKF called from the message intake, the log from the plant's receive
path) are counted once, in the innermost part. Nothing is wrapped outside :func:`measure_tick_costs`, and the
wrappers only time and pass arguments and results through, so the flight flies as ever (the same setpoints).

A tick is the wall time from one companion control instant (``Companion._tick``) to the next: the companion's
tick, the plant's physics up to the next instant and both sides' message traffic. ``other`` is what no part
holds: asyncio's loop, the plant's loop body, the tick source, awaits. The flight's fixed costs (build, connect,
pre-arm before the first tick; log merge and summary after the last) are reported beside the table: they
count in the real-time factor per core too. Wrappers cost ~0.2 µs a call (the ``calls / tick`` column says how
many), a few per cent of a tick: the instrumented flight's totals run slightly above an uninstrumented one's.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import inspect
import io
import itertools
import statistics
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from companion.mission.schema import PAPER_PAIRS
from mpcflight.sweep.runner import job_for
from mpcflight.sweep.spec import RunSpec, load_sweep
from mpcflight.sweep.worker import fly_run

__all__ = ["PARTS", "PartCost", "TickCosts", "flight_job", "measure_tick_costs", "tick_cost_table"]

OTHER = "other (asyncio, loop glue)"
# (part, module, class, method): each method's own time (minus the parts it calls) is the part's.
_TARGETS: tuple[tuple[str, str, str, str], ...] = (
    ("decode (MAVLink parse)", "companion.link.connection", "MavlinkLink", "_drain"),
    ("decode (MAVLink parse)", "companion.link.measurements", "MeasurementDecoder", "decode"),
    ("intake (status, dispatch)", "companion.flight.companion", "Companion", "_on_message"),
    *(("EKF", "companion.estimation.ekf", "DisturbanceEKF", name) for name in (
        "initialize", "reset", "set_input", "predict_to", "predicted", "update_position", "update_velocity",
        "update_attitude")),
    ("reference", "companion.mission.reference", "MissionReference", "window"),
    ("solve (controller)", "companion.control.fallback", "FallbackChain", "solve"),
    ("solve (controller)", "companion.control.fallback", "VelocityChain", "solve"),
    *(("encode and send", "companion.link.connection", "MavlinkLink", name) for name in (
        "send_attitude_target", "send_velocity_target", "send_message", "beat_at", "send_heartbeat")),
    *(("log (companion)", "companion.flight.log", "CompanionLog", name) for name in (
        "mavlink", "event", "clock", "reference", "control", "contouring", "excitation", "estimate",
        "reference_path", "recipe")),
    ("tick glue (companion)", "companion.flight.track", "Tracker", "control_step"),
    ("plant step (physics, autopilot, sensors)", "plant.dynamics.multirotor", "Multirotor", "step"),
    ("plant step (physics, autopilot, sensors)", "plant.autopilot.flight_stack", "FlightStack", "update"),
    ("plant step (physics, autopilot, sensors)", "plant.sensors.sensors", "SensorSuite", "update_floats"),
    ("plant step (physics, autopilot, sensors)", "plant.sim", "PlantSim", "_refresh_snapshot"),
    ("plant link (telemetry out, setpoints in)", "plant.link.mavlink_endpoint", "MavlinkEndpoint", "publish_due"),
    ("plant link (telemetry out, setpoints in)", "plant.link.mavlink_endpoint", "MavlinkEndpoint",
     "send_tick_marker"),
    ("plant link (telemetry out, setpoints in)", "plant.link.mavlink_endpoint", "MavlinkEndpoint", "heartbeat"),
    ("plant link (telemetry out, setpoints in)", "plant.link.udp_link", "_UdpProtocol", "datagram_received"),
    *(("log (plant)", "plant.flight_log", "PlantLog", name) for name in (
        "truth", "command", "setpoint", "setpoint_rejected", "mavlink_rx", "event")),
)
PARTS: tuple[str, ...] = (*dict.fromkeys(part for part, *_ in _TARGETS), OTHER)


@dataclass(frozen=True)
class PartCost:
    part: str
    mean_us: float  # per tick
    median_us: float
    share: float  # of the mean tick
    calls_per_tick: float


@dataclass
class TickCosts:
    controller: str
    controller_flown: str
    rate_hz: float
    horizon_steps: int
    ticks: int
    tick_mean_us: float
    tick_median_us: float
    before_first_tick_s: float  # wall: build, connect, pre-arm, the flight's set-up
    after_last_tick_s: float  # wall: the companion's and plant's ends, log merge, summary
    before_first_tick_cpu_s: float
    after_last_tick_cpu_s: float
    flight_cpu_s: float  # CPU of the whole flight as the worker counts it
    sim_s: float
    parts: list[PartCost] = field(default_factory=list)
    error: str = ""


class _Meter:
    """Exclusive time per part: ``acc[i]`` ns, ``calls[i]``; part 0 is ``other``. Single-threaded (the loop's)."""

    def __init__(self, n: int) -> None:
        self.acc = [0] * n
        self.calls = [0] * n
        self.current = 0
        self.stack: list[int] = []
        self.t = time.perf_counter_ns()
        self.marks: list[tuple[int, list[int], list[int]]] = []  # (t_ns, acc, calls) at each tick's start
        self.cpu_marks: list[float] = []  # process CPU s at the first and the latest tick's start

    def wrap(self, fn: Callable[..., Any], part: int) -> Callable[..., Any]:
        acc, calls, stack, clock = self.acc, self.calls, self.stack, time.perf_counter_ns

        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            now = clock()
            acc[self.current] += now - self.t
            stack.append(self.current)
            self.current, self.t = part, now
            calls[part] += 1
            try:
                return fn(*args, **kwargs)
            finally:
                now = clock()
                acc[self.current] += now - self.t
                self.current, self.t = stack.pop(), now

        return timed

    def wrap_tick(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """The companion's tick coroutine: a mark at its start (the tick boundary), then the tick itself."""

        @functools.wraps(fn)
        async def marked(*args: Any, **kwargs: Any) -> Any:
            now = time.perf_counter_ns()
            self.acc[self.current] += now - self.t
            self.t = now
            self.marks.append((now, list(self.acc), list(self.calls)))
            cpu = time.process_time()
            self.cpu_marks[1:] = [cpu] if self.cpu_marks else [cpu, cpu]
            return await fn(*args, **kwargs)

        return marked


@contextlib.contextmanager
def _instrumented(meter: _Meter) -> Iterator[None]:
    """The targets wrapped for the ``with`` block, then put back as they were."""
    index = {part: i for i, part in enumerate((OTHER, *PARTS[:-1]))}
    saved: list[tuple[type, str, Any]] = []
    try:
        for part, module, cls_name, name in _TARGETS:
            cls = getattr(importlib.import_module(module), cls_name)
            original = cls.__dict__.get(name)
            if original is None or not inspect.isfunction(original):
                continue  # not defined on this class (a refactor moved it): that part reads 0
            saved.append((cls, name, original))
            setattr(cls, name, meter.wrap(original, index[part]))
        companion_cls = importlib.import_module("companion.flight.companion").Companion
        saved.append((companion_cls, "_tick", companion_cls.__dict__["_tick"]))
        companion_cls._tick = meter.wrap_tick(companion_cls.__dict__["_tick"])
        yield
    finally:
        for cls, name, original in reversed(saved):
            setattr(cls, name, original)


def flight_job(controller: str, out_dir: Path, mission: Path, track_s: float | None = None
               ) -> tuple[RunSpec, dict[str, Any]]:
    """The sweep run and worker job of one lockstep flight of ``mission`` with ``controller`` at the paper's
    tuned pair; ``track_s`` shortens it."""
    rate, steps = PAPER_PAIRS[controller]
    sets = [f"controller.type={controller}", f"controller.rate_hz={rate:g}", f"controller.horizon_steps={steps}"]
    if track_s is not None:
        sets.append(f"trajectory.duration_s={track_s:g}")
    sweep = load_sweep(mission=mission, name=f"rtf-{controller}", sets=sets)
    (run,) = sweep.runs()
    return run, job_for(run, out_dir)


def measure_tick_costs(controller: str, out_dir: Path, mission: Path, track_s: float | None = None) -> TickCosts:
    """One instrumented lockstep flight of ``mission`` with ``controller`` at its paper pair (as
    ``realtime.lockstep_realtime`` flies it): the per-tick cost of each part."""
    run, job = flight_job(controller, out_dir, mission, track_s)
    meter = _Meter(len(PARTS))
    t0, cpu0 = time.perf_counter_ns(), time.process_time()
    with _instrumented(meter):
        rec = fly_run(job)
    t_end, cpu_end = time.perf_counter_ns(), time.process_time()
    cpu_first, cpu_last = meter.cpu_marks if meter.cpu_marks else (cpu_end, cpu_end)
    names = (OTHER, *PARTS[:-1])
    marks = meter.marks
    result = TickCosts(
        controller=controller, controller_flown=str(rec.get("controller_flown", "")), rate_hz=run.rate_hz,
        horizon_steps=run.horizon_steps, ticks=max(0, len(marks) - 1), tick_mean_us=0.0, tick_median_us=0.0,
        before_first_tick_s=((marks[0][0] if marks else t_end) - t0) * 1e-9,
        after_last_tick_s=(t_end - (marks[-1][0] if marks else t_end)) * 1e-9,
        before_first_tick_cpu_s=cpu_first - cpu0, after_last_tick_cpu_s=cpu_end - cpu_last,
        flight_cpu_s=float(rec.get("cpu_s") or 0.0), sim_s=float(rec.get("sim_duration_s") or 0.0),
        error=str(rec.get("error", "")),
    )
    if len(marks) < 2:
        result.error = result.error or "fewer than two control ticks"
        return result
    ticks = len(marks) - 1
    walls = [(b[0] - a[0]) * 1e-3 for a, b in itertools.pairwise(marks)]
    result.tick_mean_us, result.tick_median_us = statistics.fmean(walls), statistics.median(walls)
    per_part: dict[str, list[float]] = {}
    for i, name in enumerate(names):
        per_part[name] = [(b[1][i] - a[1][i]) * 1e-3 for a, b in itertools.pairwise(marks)]
    for name in PARTS:
        i = names.index(name)
        values = per_part[name]
        mean = statistics.fmean(values)
        result.parts.append(PartCost(part=name, mean_us=mean, median_us=statistics.median(values),
                                     share=mean / result.tick_mean_us if result.tick_mean_us > 0 else 0.0,
                                     calls_per_tick=(marks[-1][2][i] - marks[0][2][i]) / ticks))
    return result


def tick_cost_table(rows: list[TickCosts]) -> str:
    """The parts down, the controllers across (mean / median µs per tick and share), fixed costs below."""
    t = Table(title="per-tick cost by part (wall time, lockstep flight, exclusive: nested parts counted once)",
              title_justify="left")
    t.add_column("part", no_wrap=True)
    for r in rows:
        label = f"{r.controller} {r.rate_hz:g} Hz/{r.horizon_steps}"
        for col in (f"{label}: mean µs", "median µs", "share", "calls/tick"):
            t.add_column(col, justify="right", no_wrap=True)
    for k, part in enumerate(PARTS):
        cells: list[str] = []
        for r in rows:
            p = r.parts[k] if k < len(r.parts) else None
            cells += ([f"{p.mean_us:.0f}", f"{p.median_us:.0f}", f"{100 * p.share:.1f} %",
                       f"{p.calls_per_tick:.1f}" if part != OTHER else ""] if p else ["", "", "", ""])
        t.add_row(part, *cells)
    total: list[str] = []
    for r in rows:
        total += [f"{r.tick_mean_us:.0f}", f"{r.tick_median_us:.0f}", "100 %", ""]
    t.add_row("tick (all parts)", *total)
    out = io.StringIO()
    Console(file=out, width=240, color_system=None, force_terminal=False, highlight=False).print(t)
    lines = [out.getvalue().rstrip("\n")]
    for r in rows:
        if r.error:
            lines.append(f"{r.controller}: {r.error}")
        lines.append(f"{r.controller} (flew {r.controller_flown or '?'}): {r.ticks} ticks, {r.sim_s:.1f} sim s; fixed "
                     f"costs outside the ticks: {r.before_first_tick_s:.2f} s wall / "
                     f"{r.before_first_tick_cpu_s:.2f} s CPU before the first (build, connect, pre-arm), "
                     f"{r.after_last_tick_s:.2f} s / {r.after_last_tick_cpu_s:.2f} s after the last (ends, log "
                     f"merge, summary); the flight's CPU {r.flight_cpu_s:.2f} s (instrumented)")
    return "\n".join(lines)

"""`mpcflight bench`: solver timing per controller and horizon, lockstep real-time factor, peers side by side.

Four parts, each printing its numbers (and all of them to ``--json``):

1. solver timing: each of our controllers over a list of horizons at its paper rate, median / p99 / max over
   ``solves`` warm-started solves along the closed loop;
2. lockstep real-time factor: one lockstep flight per controller through the sweep's worker (plant and
   companion over loopback UDP in one process, as a sweep flies them);
3. peers: our controllers and do-mpc / CasADi Opti on the same OCP in the same closed loop, with the ratios
   peer / ours of the median solve time and of the RMSE;
4. saturated: the NMPC with its tilt bound active and the LMPC at its tilt bound (``mpcflight.bench.saturated``),
   ours and acados flown side by side, with iterations, cap hits, unsolved ticks, cold restarts and the ratios to
   acados at the median and p99.

Timings depend on the machine's load (other processes steal the cores): run on a quiet machine to quote them.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import platform
import shutil
import tempfile
import warnings
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

from rich.console import Console
from rich.table import Table

from companion.mission.schema import PAPER_PAIRS
from mpcflight.bench.peers import PEERS, available_peers
from mpcflight.bench.problem import DEFAULT_MISSION, bench_problem, our_controllers
from mpcflight.bench.realtime import TABLE1_MISSION, RealtimeResult, lockstep_realtime, tick_cost_table, with_tick_costs
from mpcflight.bench.saturated import CASES as SATURATED_CASES
from mpcflight.bench.saturated import SaturatedRow, ratio_to, run_saturated
from mpcflight.bench.solvers import SolverResult, ratios, run_solver

__all__ = ["BenchOptions", "BenchReport", "run_bench", "saturated_table"]


@dataclass
class BenchOptions:
    short: bool = False
    parts: tuple[str, ...] = ("solvers", "realtime", "peers", "saturated")
    horizons: tuple[int, ...] = (20, 30, 50, 70)
    solves: int | None = None  # per (controller, horizon); default 1000, short 150
    peer_rate_hz: float = 20.0  # the NMPC's paper pair: the OCP the peers solve
    peer_horizon_steps: int = 30
    peer_solves: int | None = None  # default 400 (20 s at 20 Hz), short 40
    mission: Path = DEFAULT_MISSION  # trajectory of the in-process parts
    flight_mission: Path = TABLE1_MISSION
    flight_track_s: float | None = None  # default: the mission's; short 2 s
    out_dir: Path | None = None  # the lockstep flights' logs (default: a temporary folder)
    saturated_s: float | None = None  # each saturated case's flight; default 10 s, short 3 s


@dataclass
class BenchReport:
    machine: str
    solvers: list[SolverResult] = field(default_factory=list)
    realtime: list[RealtimeResult] = field(default_factory=list)
    peers: list[SolverResult] = field(default_factory=list)
    peer_ratios: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)  # peer -> ours -> ratios
    saturated: list[SaturatedRow] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, default=str)


@contextlib.contextmanager
def _quiet_peers() -> Iterator[None]:
    """do-mpc warns about optional features it does not need here; CasADi about numpy interop in do-mpc."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=UserWarning, module=r"do_mpc.*")
        warnings.filterwarnings("ignore", category=FutureWarning, module=r"casadi.*")
        yield


def _machine() -> str:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus, load average {load:.2f}"


def run_bench(opts: BenchOptions, echo: Callable[[str], None] = print) -> BenchReport:
    report = BenchReport(machine=_machine())
    echo(f"# bench on {report.machine}{' (short mode)' if opts.short else ''}")
    ours = our_controllers()
    if "nmpc" not in ours:
        report.skipped.append("nmpc: companion/control/nmpc.py (NonlinearMpc) is not there yet")
    problem = bench_problem(opts.mission) if {"solvers", "peers"} & set(opts.parts) else None
    if "solvers" in opts.parts and problem is not None:
        solves = opts.solves or (150 if opts.short else 1000)
        horizons = opts.horizons[:2] if opts.short else opts.horizons
        for name, factory in ours.items():
            rate = PAPER_PAIRS[name][0]
            for n in horizons:
                report.solvers.append(run_solver(name, factory, problem, rate, n, solves))
        echo(_solver_table(f"solver timing ({opts.mission.stem}, {solves} solves each, wall time per solve)",
                           report.solvers))
    if "realtime" in opts.parts:
        track = opts.flight_track_s if opts.flight_track_s is not None else (2.0 if opts.short else None)
        out = opts.out_dir or Path(tempfile.mkdtemp(prefix="mpcflight-bench-"))
        for name in ours:
            report.realtime.append(lockstep_realtime(name, out / name, opts.flight_mission, track))  # own folder
        echo(_realtime_table(report.realtime))
        report.realtime = [with_tick_costs(r, out / f"{r.controller}-tick-costs", opts.flight_mission, track)
                           for r in report.realtime]  # where each tick's time goes: an instrumented flight each
        echo(tick_cost_table([r.tick_costs for r in report.realtime if r.tick_costs is not None]))
        failed = [r for r in report.realtime if r.error]
        for r in failed:  # in full: the table cuts it short
            echo(f"{r.controller} flight FAILED: {r.error}")
        if opts.out_dir is None and not failed:
            shutil.rmtree(out, ignore_errors=True)
        elif failed:
            echo(f"the flights' output, missions and logs are kept in {out}")
    if "peers" in opts.parts and problem is not None:
        _peers(opts, problem, ours, report, echo)
    if "saturated" in opts.parts:
        seconds = opts.saturated_s or (3.0 if opts.short else 10.0)
        with _quiet_peers():
            report.saturated, notes = run_saturated(seconds=seconds)
        report.skipped += notes
        echo(saturated_table(f"at the limits (side by side, {seconds:g} s each, wall time per solve)",
                              report.saturated))
    for line in _stand_in_estimates(report):
        echo(line)
    for note in report.skipped:
        echo(f"skipped: {note}")
    return report


def _peers(opts: BenchOptions, problem, ours, report: BenchReport, echo: Callable[[str], None]) -> None:
    solves = opts.peer_solves or (40 if opts.short else 400)
    rate, n = opts.peer_rate_hz, opts.peer_horizon_steps
    mine = {name: run_solver(name, f, problem, rate, n, solves) for name, f in ours.items()}
    report.peers.extend(mine.values())
    with _quiet_peers():
        for peer, why in available_peers().items():
            if why is not None:
                report.skipped.append(f"{peer}: {why}")
                continue
            result = run_solver(peer, PEERS[peer], problem, rate, n, solves)
            report.peers.append(result)
            report.peer_ratios[peer] = {}
            for name, own in mine.items():
                t, e = ratios(result, own)
                report.peer_ratios[peer][name] = {"solve_time": t, "rmse": e}
    title = f"peers on the same OCP ({opts.mission.stem}, {rate:g} Hz, {n} steps, {solves} solves each)"
    echo(_solver_table(title, report.peers))
    if report.peer_ratios:
        echo(_ratio_table(report.peer_ratios))


def _stand_in_estimates(report: BenchReport) -> list[str]:
    """A flight that asked for one controller but flew another (the NMPC before the companion flies it): its
    per-core factor with the asked-for controller's solves instead, from the in-process timings at that pair."""
    out = []
    timed = {(r.controller, r.rate_hz, r.horizon_steps): r for r in report.solvers + report.peers}
    for r in report.realtime:
        if not r.ok or not r.controller_flown or r.controller_flown == r.controller:
            continue
        asked = timed.get((r.controller, r.rate_hz, r.horizon_steps))
        flown = timed.get((r.controller_flown, r.rate_hz, r.horizon_steps))
        if asked is None or flown is None:
            out.append(f"note: the {r.controller} flight flew {r.controller_flown} (the companion does not fly "
                       f"{r.controller} yet)")
            continue
        extra_s = r.sim_s * r.rate_hz * (asked.mean_ms - flown.mean_ms) * 1e-3
        per_core = r.sim_s / (r.cpu_s + extra_s) if r.cpu_s + extra_s > 0 else 0.0
        out.append(f"note: the {r.controller} flight flew {r.controller_flown} (the companion does not fly "
                   f"{r.controller} yet); with {r.controller}'s mean solve ({asked.mean_ms:.2f} ms against "
                   f"{flown.mean_ms:.2f} ms) it would take {extra_s:+.1f} CPU s: about {per_core:.2f} sim s per "
                   f"CPU s (estimate)")
    return out


# ------------------------------------------------------------------------------------------------ printing
def _render(table: Table) -> str:
    out = io.StringIO()
    Console(file=out, width=200, color_system=None, force_terminal=False, highlight=False).print(table)
    return out.getvalue().rstrip("\n")


def _solver_table(title: str, rows: list[SolverResult]) -> str:
    t = Table(title=title, title_justify="left")
    for col in ("controller", "Hz", "steps", "median ms", "p99 ms", "max ms", "p99 / sample time", "iters",
                "RMSE cm", "build s", "status"):
        t.add_column(col, justify="left" if col in ("controller", "status") else "right")
    for r in rows:
        status = ", ".join(f"{k} {v}" for k, v in sorted(r.statuses.items()))
        t.add_row(r.controller, f"{r.rate_hz:g}", str(r.horizon_steps), f"{r.median_ms:.3f}", f"{r.p99_ms:.3f}",
                  f"{r.max_ms:.2f}", f"{100 * r.budget_fraction_p99:.1f} %", f"{r.iterations_median:g}",
                  f"{r.rmse_cm:.3f}", f"{r.build_s:.2f}", status)
    return _render(t)


def _realtime_table(rows: list[RealtimeResult]) -> str:
    t = Table(title="lockstep flights (plant + companion over UDP, as a sweep flies them): real-time factor",
              title_justify="left")
    for col in ("controller", "flew", "Hz", "steps", "sim s", "wall s", "CPU s", "RTF", "RTF per core", "RMSE cm"):
        t.add_column(col, justify="left" if col in ("controller", "flew") else "right")
    for r in rows:
        rmse = f"{r.rmse_cm:.2f}" if r.rmse_cm is not None else ("FAILED " + r.error)[:60]
        t.add_row(r.controller, r.controller_flown or "?", f"{r.rate_hz:g}", str(r.horizon_steps), f"{r.sim_s:.1f}",
                  f"{r.wall_s:.1f}", f"{r.cpu_s:.1f}", f"{r.rtf:.2f}", f"{r.rtf_per_core:.2f}", rmse)
    return _render(t)


def _ratio_table(ratio: dict[str, dict[str, dict[str, float]]]) -> str:
    ours = list(dict.fromkeys(name for per in ratio.values() for name in per))
    t = Table(title="peer / ours (solve time: > 1 = ours faster; RMSE: > 1 = ours more accurate)",
              title_justify="left")
    t.add_column("peer")
    for name in ours:
        t.add_column(f"solve time / {name}", justify="right")
        t.add_column(f"RMSE / {name}", justify="right")
    for peer, per in ratio.items():
        cells = []
        for name in ours:
            r = per.get(name)
            cells += [f"{r['solve_time']:.1f}x", f"{r['rmse']:.2f}"] if r else ["", ""]
        t.add_row(peer, *cells)
    return _render(t)


def saturated_table(title: str, rows: list[SaturatedRow]) -> str:
    t = Table(title=title, title_justify="left")
    for col in ("case", "controller", "median ms", "p90 ms", "p99 ms", "max ms", "own median / p99 ms",
                "iters med / max", "capped", "unsolved", "cold restarts", "RMSE cm", "ours / acados median, p99",
                "ours / acados' own"):
        t.add_column(col, justify="left" if col in ("case", "controller") else "right")
    ratio = {(r[0], r[1]): r[2:] for r in ratio_to(rows)}
    for r in rows:
        q = ratio.get((r.case, r.controller))
        t.add_row(SATURATED_CASES[r.case].label, r.controller, f"{r.median_ms:.3f}", f"{r.p90_ms:.3f}",
                  f"{r.p99_ms:.3f}", f"{r.max_ms:.2f}", f"{r.own_median_ms:.3f} / {r.own_p99_ms:.3f}",
                  f"{r.iterations_median:g} / {r.iterations_max}", str(r.cap_hits), str(r.unsolved),
                  str(r.cold_restarts), f"{r.rmse_cm:.2f}", f"{q[0]:.2f}x, {q[1]:.2f}x" if q else "",
                  f"{q[2]:.2f}x, {q[3]:.2f}x" if q else "")
    return _render(t)

"""One sweep run on whatever executes it (a local worker process or a Dask worker): fly, summarise, report.

The job is plain data (the variant's YAML text and the output folder), so it pickles to any worker that has
the project installed. The variant is written to ``<out>/missions/<run_id>.yaml`` and flown by
``mpcflight.fly.fly_in_process`` with its own log under ``<out>/logs``: the plant and the companion as two
tasks on one event loop in the worker, over their own loopback UDP sockets, so a worker process imports
everything once and flies run after run (``fly``'s two processes cost two interpreter start-ups and a
wake-up of the other process per datagram). What the flight prints goes to ``<out>/output/<run_id>.txt``.
A worker flies one run at a time: a lockstep flight keeps one core busy.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import resource
import signal
import socket
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any

import psutil

from companion.mission.schema import parse_mission
from flightcore.fd_output import output_to
from mpcflight.analysis.summary import CONTROL_TOPIC
from mpcflight.analysis.tables import flown_controller
from mpcflight.fly import FlyOptions, fly_in_process
from mpcflight.logread import inspect

__all__ = ["fly_run", "init_worker", "kill_descendants", "preload"]

_ONE_FLIGHT = threading.Lock()  # fd redirection is per process: one flight at a time per worker process
RECORD_VERSION = 1
_MP_TRACKER = "multiprocessing.resource_tracker"


def kill_descendants(pid: int | None = None, spare: set[int] | frozenset[int] = frozenset()) -> int:
    """SIGKILL every process below ``pid`` (default: this one), deepest first, except the children in ``spare``
    and their own descendants (processes that were there before us); returns how many."""
    procs = []
    try:
        for child in psutil.Process(pid).children():
            with contextlib.suppress(psutil.Error):
                if child.pid in spare or _MP_TRACKER in " ".join(child.cmdline()):
                    continue  # multiprocessing's own bookkeeping process: it ends with us
                procs += [child, *child.children(recursive=True)]
    except psutil.NoSuchProcess:
        return 0
    for proc in reversed(procs):
        with contextlib.suppress(psutil.Error):
            proc.kill()
    psutil.wait_procs(procs, timeout=5.0)
    return len(procs)


def _on_term(signum: int, frame: Any) -> None:
    kill_descendants()
    os._exit(128 + signum)


def preload() -> None:
    """Import what a flight needs before the first run (a few seconds, once per worker process)."""

def init_worker() -> None:
    """Local worker start-up: die with the sweep, the flight with it (it flies in this process); then import
    the flight's modules once.

    The parent-death signal is SIGKILL, not a SIGTERM for ``_on_term``: the kernel may hand a process signal to
    any of the worker's threads, and a Python handler runs only when the main thread next runs bytecode, which
    never happens while it sits in the pool's blocking read between runs (a hard-killed sweep left its worker
    waiting there for ever).
    """
    signal.signal(signal.SIGTERM, _on_term)  # the pool's own terminate: take any child process along
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the sweep's to handle, not each worker's
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
            if os.getppid() == 1:  # the sweep died before we got here
                os._exit(1)
    preload()


def _cpu_s() -> float:
    """CPU seconds of this process and its waited-for children: the in-process flight's cost."""
    usages = (resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return sum(u.ru_utime + u.ru_stime for u in usages)


def fly_run(job: dict[str, Any]) -> dict[str, Any]:
    """Fly one run; the record holds the job's identity, the outcome and the flight's numbers. Never raises."""
    record: dict[str, Any] = {
        "version": RECORD_VERSION,
        "run_id": job["run_id"],
        "cell_id": job["cell_id"],
        "trial": job["trial"],
        "fingerprint": job["fingerprint"],
        "params": job["params"],
        "controller": job["controller"],
        "rate_hz": job["rate_hz"],
        "horizon_steps": job["horizon_steps"],
        "worker": f"{socket.gethostname()}:{os.getpid()}",
        "status": "failed",
        "error": "",
    }
    out_dir = Path(job["out_dir"])
    started = time.perf_counter()
    try:
        with _ONE_FLIGHT:
            record.update(_fly(job, out_dir))
    except Exception as exc:  # a worker must report, not die: the sweep goes on with the other runs
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc(limit=8)
    record["wall_s"] = record.get("wall_s", time.perf_counter() - started)
    record["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    return record


def _fly(job: dict[str, Any], out_dir: Path) -> dict[str, Any]:
    run_id = job["run_id"]
    for sub in ("missions", "logs", "output"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    mission_path = out_dir / "missions" / f"{run_id}.yaml"
    mission_path.write_text(job["mission_yaml"], encoding="utf-8")
    mission = parse_mission(job["mission_yaml"], str(mission_path))
    output = out_dir / "output" / f"{run_id}.txt"
    cpu0, t0 = _cpu_s(), time.perf_counter()
    with output_to(output):
        result = fly_in_process(mission, mission_path, FlyOptions(log_dir=out_dir / "logs", progress=False))
    wall, cpu = time.perf_counter() - t0, _cpu_s() - cpu0
    out: dict[str, Any] = {"wall_s": wall, "cpu_s": cpu, "output": str(output)}
    if result.log_path is None:
        out["error"] = f"the flight left no log (companion rc {result.companion_rc}); see {output}"
        return out
    out["log"] = str(result.log_path)
    if result.summary is None:
        out["error"] = f"the flight's log could not be summarised; see {output}"
        return out
    s = result.summary
    # Lockstep lasts until the companion's last control tick: after the companion exits the plant paces itself
    # on the wall clock until it is stopped, so the log's own span is not a property of the flight.
    control = inspect(result.log_path).topics.get(CONTROL_TOPIC)
    sim_s = control.last_ns * 1e-9 if control is not None and control.last_ns else s.duration_s
    out.update(
        sim_duration_s=sim_s,
        log_duration_s=s.duration_s,
        rtf=sim_s / wall if wall > 0 else None,
        rtf_per_core=sim_s / cpu if cpu > 0 else None,
        control_ticks=s.control_ticks,
        deadline_misses=s.deadline_misses,
        fallback_ticks=sum(s.fallbacks.values()),
        controller_flown=flown_controller(s) if s.controllers else "",
        log_complete=s.log_complete,
    )
    if s.track is not None:
        out.update(rmse_m=s.track.rmse_m, mean_m=s.track.mean_m, std_m=s.track.std_m, max_m=s.track.max_m,
                   track_samples=s.track.count, track_duration_s=s.track_duration_s)
    if (p := s.path_metrics) is not None:  # a path or closed-shape mission: seed 000's lap time and contour error
        out.update(laps=p.laps, lap_time_s=p.lap_time_mean_s, lap_times_s=list(p.lap_times_s),
                   contour_mean_m=p.contour_mean_m, contour_std_m=p.contour_std_m, contour_max_m=p.contour_max_m,
                   progress_mean_mps=p.progress_mean_mps, progress_max_mps=p.progress_max_mps)
    if (m := s.seed003) is not None:  # seed 003's metrics (its Tables I-III)
        out.update(global_error_m=m.global_error_m, step_error_m=m.step_error_m,
                   velocity_error_mps=m.velocity_error_mps, velocity_error_sum_mps=m.velocity_error_sum_mps,
                   completion_time_s=s.completion_time_s)
    if (g := s.gate_passes) is not None:
        out.update(gates_passed=g.passed, gates_total=g.total, gates_in_order=g.in_order,
                   gates_min_margin_m=g.min_margin_m)
    if (c := s.contouring) is not None:
        out.update(mpcc_contour_mean_m=c.contour_mean_m, mpcc_lag_mean_m=c.lag_mean_m, mpcc_done=c.done)
    if s.solve is not None:
        out.update(solve_mean_s=s.solve.mean_s, solve_p50_s=s.solve.p50_s, solve_p99_s=s.solve.p99_s,
                   solve_max_s=s.solve.max_s, solve_count=s.solve.count)
    if result.returncode != 0:
        rcs = f"companion rc {result.companion_rc}, plant rc {result.plant_rc}"
        out["error"] = f"the flight failed ({rcs}); see {output}"
    elif s.track is None:
        out["error"] = "no tracking phase in the log: no RMSE"
    else:
        out["status"] = "ok"
    if s.warnings:
        out["warnings"] = list(s.warnings)
    return out

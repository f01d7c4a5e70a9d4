"""Run-log costs: bytes and writer CPU per second of flight, and `analyze` on a one-hour log (time, peak RSS).

    python bench/bench_logs.py                 # everything: writer micro-benchmark, a real flight, one hour
    python bench/bench_logs.py --hours 0.1     # a shorter synthetic log
    python bench/bench_logs.py --no-flight     # skip the real lockstep flight

The one-hour log is synthetic: written by the processes' own writers (PlantLog, CompanionLog, through
tests/mpcflight/test_log_synth.py) at the real flight's rates (100 Hz truth and attitude loop, 40 Hz control, the
autopilot's telemetry), because a one-hour lockstep flight takes over half an hour here. Numbers measured on
a shared 2-core machine are pessimistic.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from tests.test_log_synth import (  # noqa: E402
    MODEL,
    Flight,
    Reference,
    Truth,
    _telemetry,
    write_flight,
)


def lissajous(hours: float) -> Flight:
    duration = hours * 3600.0
    w = np.array([0.27455, 0.5491, 0.27455])
    amp = np.array([1.2054, 1.2054, 0.4821])

    def ref(t: float) -> Reference:
        return Reference(np.array([0, 0, 1.5]) + amp * np.sin(w * t), amp * w * np.cos(w * t), "track")

    rng = np.random.default_rng(1)  # noise, so that the log compresses as a real flight's does

    def truth(t: float) -> Truth:
        r = ref(t)
        return Truth(r.pos_enu_m + rng.normal(0.0, 0.003, 3), r.vel_enu_mps + rng.normal(0.0, 0.01, 3),
                     rng.normal(0.0, 0.05, 3))

    return Flight(duration, truth=truth, reference=ref,
                  estimate_pos=lambda t, tr: tr.pos_enu_m + rng.normal(0, 0.002, 3),
                  disturbance=lambda t, tr: rng.normal([0.1, -0.05, 0.02], 0.04),
                  solve_time_s=lambda k: float(rng.gamma(4.0, 0.0004)))


def writer_cost(seconds: float = 20.0) -> dict[str, float]:
    """CPU the companion's writer spends per second of flight (one core = 1.0), at the real rates."""
    from companion.control.types import ControlOutput
    from companion.flight.log import CompanionLog

    with tempfile.TemporaryDirectory() as tmp:
        log = CompanionLog(Path(tmp) / "c.mcap", {"run": {"mission": "bench"}})
        ref = SimpleNamespace(pos_enu_m=[np.array([0.1, 0.2, 1.5])], vel_enu_mps=[np.zeros(3)],
                              acc_enu_mps2=[np.zeros(3)], yaw_rad=[0.0], phase=["track"])
        out = ControlOutput(np.array([0.01, -0.02, 0.3]), 15.2, 0.6, np.random.default_rng(0).normal(size=(71, 3)),
                            np.zeros((70, 3)), "solved", 6, 0.0016, controller="lmpc")
        ekf = SimpleNamespace(pos_enu_m=np.array([0.1, 0.2, 1.5]), vel_enu_mps=np.zeros(3), att_rad=np.zeros(3),
                              dist_enu_n=np.zeros(3), P=np.eye(12) * 1e-4, counters=SimpleNamespace(accepted=1),
                              model=MODEL)
        t0 = time.process_time()
        for i in range(int(seconds * 100)):  # 10 ms of flight per step
            t = i * 0.01
            for msg in _telemetry(i * 10_000):
                log.mavlink(t, msg)
            if i % 5 in (0, 2):  # 40 Hz ticks, near enough
                log.reference(t, t, ref)
                log.control(t, out, False, 0.0)
                log.estimate(t, ekf)
        log.close()
        cpu = time.process_time() - t0
        size = (Path(tmp) / "c.mcap").stat().st_size
    return {"companion_writer_cpu_per_flight_s": cpu / seconds, "companion_bytes_per_flight_s": size / seconds}


def real_flight(mission: Path) -> dict[str, float]:
    """A lockstep flight: merged log bytes per second of flight; the companion's CPU per second of flight."""
    import psutil

    from companion.mission.schema import load_mission
    from mpcflight.analysis.summary import summarize
    from mpcflight.fly import FlyOptions, fly

    cpu: dict[str, float] = {}

    def on_started(plant, companion, parts) -> None:
        def poll() -> None:
            proc = psutil.Process(companion.pid)
            while companion.poll() is None:
                try:
                    times = proc.cpu_times()
                    cpu["companion_cpu_s"] = times.user + times.system
                except psutil.Error:
                    return
                time.sleep(0.2)

        threading.Thread(target=poll, daemon=True).start()

    with tempfile.TemporaryDirectory() as tmp:
        opts = FlyOptions(log_dir=Path(tmp), progress=False, on_started=on_started)
        result = fly(load_mission(mission), mission, opts)
        assert result.log_path is not None
        s = summarize(result.log_path)
        size = result.log_path.stat().st_size
    return {"flight_s": s.duration_s, "merged_bytes_per_flight_s": size / s.duration_s,
            "companion_cpu_per_flight_s": cpu.get("companion_cpu_s", float("nan")) / s.duration_s}


_ANALYZE = """
import resource, sys, time
t0 = time.perf_counter()
from mpcflight.cli import main
rc = main(["analyze", sys.argv[1], "--no-recipe"])
print("BENCH", time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, rc)
"""


def analyze_cost(log: Path) -> tuple[float, float, str]:
    """Wall seconds and peak RSS (MB) of `mpcflight analyze LOG`, in a process of its own."""
    proc = subprocess.run([sys.executable, "-c", _ANALYZE, str(log)], cwd=REPO, capture_output=True, text=True)
    line = [x for x in proc.stdout.splitlines() if x.startswith("BENCH ")]
    if proc.returncode != 0 or not line or line[0].split()[3] != "0":
        raise SystemExit(f"analyze failed: {proc.stderr[-2000:]}")
    _, seconds, rss_kb, _ = line[0].split()
    return float(seconds), float(rss_kb) / 1024.0, proc.stdout


def one_hour(hours: float, keep: Path | None, existing: Path | None = None) -> dict[str, float]:
    write_s = float("nan")
    if existing is not None:
        log = existing
    else:
        tmp = Path(tempfile.mkdtemp()) if keep is None else keep
        t0 = time.perf_counter()
        log = write_flight(tmp, lissajous(hours))
        write_s = time.perf_counter() - t0
    analyze_s, rss_mb, out = analyze_cost(log)
    short = write_flight(Path(tempfile.mkdtemp()), lissajous(60.0 / 3600.0))
    short_s, short_rss_mb, _ = analyze_cost(short)
    size = log.stat().st_size
    print(out)
    return {"hours": hours, "log_bytes": size, "bytes_per_flight_s": size / (hours * 3600), "write_s": write_s,
            "analyze_s": analyze_s, "analyze_peak_rss_mb": rss_mb, "short_analyze_s": short_s,
            "short_peak_rss_mb": short_rss_mb}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--hours", type=float, default=1.0)
    p.add_argument("--no-flight", action="store_true")
    p.add_argument("--no-hour", action="store_true")
    p.add_argument("--mission", type=Path, default=REPO / "missions" / "default.yaml")
    p.add_argument("--keep", type=Path, help="keep the synthetic log in this folder")
    p.add_argument("--log", type=Path, help="analyse this (kept) long log instead of writing one")
    args = p.parse_args()
    if args.log is not None:
        args.no_flight = True
    w = writer_cost()
    print(f"companion writer: {w['companion_writer_cpu_per_flight_s'] * 1e3:.1f} ms CPU per second of flight, "
          f"{w['companion_bytes_per_flight_s'] / 1e3:.1f} kB per second of flight (its part alone)")
    if not args.no_flight:
        f = real_flight(args.mission)
        share = w["companion_writer_cpu_per_flight_s"] / f["companion_cpu_per_flight_s"]
        print(f"real lockstep flight ({args.mission.name}, {f['flight_s']:.1f} s): merged log "
              f"{f['merged_bytes_per_flight_s'] / 1e3:.1f} kB per second of flight; companion CPU "
              f"{f['companion_cpu_per_flight_s']:.3f} s per second of flight, of which the log writer "
              f"~{100 * share:.0f} %")
    if not args.no_hour:
        h = one_hour(args.hours, args.keep, args.log)
        print(f"{h['hours']:g} h synthetic log: {h['log_bytes'] / 1e6:.0f} MB ({h['bytes_per_flight_s'] / 1e3:.1f} "
              f"kB per second of flight), written in {h['write_s']:.0f} s; analyze {h['analyze_s']:.1f} s, "
              f"peak RSS {h['analyze_peak_rss_mb']:.0f} MB (a 60 s log: {h['short_analyze_s']:.1f} s, "
              f"{h['short_peak_rss_mb']:.0f} MB)")


if __name__ == "__main__":
    main()

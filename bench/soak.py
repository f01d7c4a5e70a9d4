"""Soak: a long real-time flight over a looping mission with faults injected at random (seeded).

Reports the RSS and CPU of both processes (plant, companion) at the start, every minute and at the end, then
deadline misses, fallbacks, faults started/ended, bytes logged and whether the log is complete. Not a test:

    .venv/bin/python bench/soak.py                    # 30 minutes
    .venv/bin/python bench/soak.py --minutes 1        # a quick try
    .venv/bin/python bench/soak.py --minutes 10 --seed 4 --faults-per-minute 3 --log-dir logs/soak

The mission is the paper's Lissajous (1) repeated to cover the time, with ``faults: {resume: true}`` so that a
fault the companion notices (stale state) ends in a resumed mission, not a landing. The random faults are
mild enough to be flown through (short link and sensor cuts, moderate loss, latency, gusts, a weak motor).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.mission.schema import Mission, load_mission
from mpcflight.analysis.summary import summarize
from mpcflight.fly import FlyOptions, fly

REPO = Path(__file__).resolve().parent.parent
LISSAJOUS_PERIOD_S = 2 * math.pi / 0.19051
_CLK_TCK = os.sysconf("SC_CLK_TCK")
_PAGE = os.sysconf("SC_PAGE_SIZE")


def random_fault(rng: random.Random, start_s: float) -> str:
    """One mild fault as a ``--fault`` spec starting at ``start_s`` (mission time)."""
    t = f"{start_s:.1f}"
    choices = [
        lambda: f"link_loss@{t}+{rng.uniform(0.1, 0.4):.2f}",
        lambda: f"packet_loss@{t}+{rng.uniform(1, 4):.1f}:loss_pct={rng.uniform(5, 25):.0f},"
                f"burst_len={rng.choice([1, 2, 4])}",
        lambda: f"latency@{t}+{rng.uniform(1, 4):.1f}:delay_ms={rng.uniform(5, 30):.0f},"
                f"jitter_ms={rng.uniform(0, 15):.0f}",
        lambda: f"duplicate@{t}+{rng.uniform(1, 4):.1f}:dup_pct={rng.uniform(5, 40):.0f}",
        lambda: f"reorder@{t}+{rng.uniform(1, 4):.1f}:reorder_pct={rng.uniform(5, 20):.0f},delay_ms=20",
        lambda: f"sensor_dropout@{t}+{rng.uniform(0.1, 0.3):.2f}:sensor={rng.choice(['mocap', 'attitude'])}",
        lambda: f"sensor_dropout@{t}+{rng.uniform(0.5, 2):.1f}:sensor={rng.choice(['flow', 'imu'])}",
        lambda: f"sensor_outliers@{t}+{rng.uniform(1, 3):.1f}:sensor=mocap,prob_pct=3,magnitude=0.3",
        lambda: f"sensor_bias@{t}+{rng.uniform(1, 3):.1f}:sensor=mocap,bias={rng.uniform(-0.05, 0.05):.3f}/0/0",
        lambda: f"wind_gust@{t}+{rng.uniform(1, 3):.1f}:peak_mps={rng.uniform(0.5, 2):.1f},"
                f"direction_ned={rng.uniform(-1, 1):.2f}/{rng.uniform(-1, 1):.2f}/0",
        lambda: f"weak_motor@{t}+{rng.uniform(1, 3):.1f}:rotor={rng.randrange(4)},"
                f"thrust_loss_pct={rng.uniform(5, 15):.0f}",
        lambda: f"attitude_slow@{t}+{rng.uniform(0.5, 2):.1f}:divisor=2",
        lambda: f"attitude_stuck@{t}+{rng.uniform(0.05, 0.15):.2f}",
    ]
    return rng.choice(choices)()


def soak_mission(minutes: float, seed: int, faults_per_minute: float, tmp: Path) -> tuple[Path, list[str]]:
    data = yaml.safe_load((REPO / "missions" / "lissajous_1.yaml").read_text())
    repeats = max(1, math.ceil(minutes * 60.0 / LISSAJOUS_PERIOD_S))
    data["name"] = f"soak_{minutes:g}min"
    data["trajectory"]["repeats"] = repeats
    data["start_hold_s"], data["end_hold_s"] = 2.0, 1.0
    data["plant"] = {**data.get("plant", {}), "seed": seed}
    if "faults" in Mission.model_fields:  # the companion resumes the mission once a fault clears
        data["faults"] = {"resume": True}
    rng = random.Random(seed)
    track_s = repeats * LISSAJOUS_PERIOD_S
    n = max(1, round(faults_per_minute * minutes))
    starts = sorted(rng.uniform(8.0, 8.0 + track_s - 5.0) for _ in range(n))
    faults = [random_fault(rng, t) for t in starts]
    path = tmp / f"{data['name']}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path, faults


def _proc_sample(pid: int) -> tuple[float, float] | None:
    """(RSS MiB, CPU seconds user+system) of a live process from /proc."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        rss_pages = int(Path(f"/proc/{pid}/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return None
    return rss_pages * _PAGE / 2**20, (int(stat[11]) + int(stat[12])) / _CLK_TCK


class Sampler(threading.Thread):
    def __init__(self, period_s: float) -> None:
        super().__init__(daemon=True)
        self.period_s = period_s
        self.procs: dict[str, int] = {}
        self.rows: list[dict] = []
        self.stop_event = threading.Event()
        self._t0 = time.monotonic()

    def started(self, plant, companion, parts: Path) -> None:
        self.procs = {"plant": plant.pid, "companion": companion.pid}
        self._t0 = time.monotonic()
        time.sleep(10.0)  # past the imports and the recipe: the start figure is the flying process
        self.sample("start")
        self.start()

    def sample(self, label: str) -> None:
        row: dict = {"label": label, "wall_s": time.monotonic() - self._t0}
        for name, pid in self.procs.items():
            s = _proc_sample(pid)
            if s is not None:
                row[name] = {"rss_mib": s[0], "cpu_s": s[1]}
        if len(row) > 2:
            self.rows.append(row)
            parts = [f"{name} RSS {v['rss_mib']:7.1f} MiB CPU {v['cpu_s']:7.1f} s"
                     for name, v in row.items() if isinstance(v, dict)]
            print(f"[soak] {label:>6} t={row['wall_s']:7.1f} s  " + "  ".join(parts), flush=True)

    def run(self) -> None:
        k = 1
        while not self.stop_event.wait(self.period_s * k - (time.monotonic() - self._t0)):
            self.sample(f"{k} min" if self.period_s == 60.0 else f"#{k}")
            k += 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--faults-per-minute", type=float, default=2.0)
    p.add_argument("--log-dir", type=Path, default=REPO / "logs" / "soak")
    p.add_argument("--sample-s", type=float, default=60.0, help="sampling period of RSS / CPU")
    args = p.parse_args(argv)
    if not args.minutes > 0:
        p.error("--minutes must be > 0")
    with tempfile.TemporaryDirectory() as tmp:
        path, faults = soak_mission(args.minutes, args.seed, args.faults_per_minute, Path(tmp))
        mission = load_mission(path)
        mission = mission.model_copy(update={"plant": {**mission.plant, "faults": faults}})
        print(f"[soak] {args.minutes:g} min real time, {len(faults)} faults (seed {args.seed}):", flush=True)
        for f in faults:
            print(f"[soak]   {f}")
        sampler = Sampler(args.sample_s)
        opts = FlyOptions(realtime=True, log_dir=args.log_dir, progress=False, keep_parts=True,
                          on_started=sampler.started)
        t0 = time.monotonic()
        last: dict = {}

        def final_sample() -> None:  # just before the processes exit: the last figure of each
            while not sampler.stop_event.is_set():
                if sampler.procs:
                    row = {n: _proc_sample(pid) for n, pid in sampler.procs.items()}
                    if all(row.values()):
                        last.update(row)
                time.sleep(1.0)

        tail = threading.Thread(target=final_sample, daemon=True)
        tail.start()
        result = fly(mission, path, opts)
        sampler.stop_event.set()
        wall_s = time.monotonic() - t0
    for name, s in last.items():
        print(f"[soak]    end {name} RSS {s[0]:7.1f} MiB CPU {s[1]:7.1f} s")
    report: dict = {"wall_s": wall_s, "companion_rc": result.companion_rc, "samples": sampler.rows,
                    "end": {n: {"rss_mib": s[0], "cpu_s": s[1]} for n, s in last.items()}}
    if result.log_path is not None:
        s = summarize(result.log_path)
        report.update(log=str(result.log_path), log_bytes=result.log_path.stat().st_size,
                      log_complete=s.log_complete, flight_s=s.duration_s, deadline_misses=s.deadline_misses,
                      fallbacks=dict(s.fallbacks), control_ticks=s.control_ticks)
        parts = sorted((args.log_dir / ".parts").glob(f"{mission.name}-*"))
        if parts and (parts[-1] / "plant_stats.json").exists():
            stats = json.loads((parts[-1] / "plant_stats.json").read_text())
            report["faults_started"], report["faults_ended"] = stats["faults"]["started"], stats["faults"]["ended"]
            report["plant_wall_overruns"] = stats["wall_overruns"]
    first = sampler.rows[0] if sampler.rows else {}
    for name in ("plant", "companion"):
        if name in first and name in report["end"]:
            a, b = first[name], report["end"][name]
            cpu_pct = 100 * (b["cpu_s"] - a["cpu_s"]) / max(1e-9, wall_s - first["wall_s"])
            report[f"{name}_rss_growth_mib"] = b["rss_mib"] - a["rss_mib"]
            report[f"{name}_cpu_pct"] = cpu_pct
    print(json.dumps({k: v for k, v in report.items() if k != "samples"}, indent=2, default=str))
    return 0 if result.companion_rc == 0 and report.get("log_complete") else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""What LOCAL_POSITION_NED's two sources give: d(pos)/dt - vel (cm/s), position error against the truth, z offset.

Run: ``.venv/bin/python bench/bench_local_position.py [--seconds 60] [--seed 0] [--conditions FILE]``.

1. The plant flown in-process (free-running): the emulated autopilot takes off to 2.5 m and holds, with
   ``sensors.local_position.source: estimator`` (or the conditions given). Every 10 ms block records what
   LOCAL_POSITION_NED would carry from each source (the estimator's output; mocap's position with flow's
   velocity) and the truth, then the figures are taken at 50 Hz (every 2nd block, the companion's rate).
2. The same estimator on an agile Lissajous truth (peak acceleration ~4 m/s^2), where its velocity lag adds up.
3. The z origin offset over seeds 0..99.

PX4 SITL SIH, measured for issue 13: 5-14 cm/s rms, peaks 0.7 m/s, z at rest -0.39 .. +0.39 m.
Prints numbers, asserts nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import socket
import sys
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from plant.config import PlantConfig, load_plant_config, plant_config_from_mapping
from plant.sensors.estimator import FusedPositionOutput, inconsistency_mps
from plant.sensors.sensors import SensorsConfig, SensorSuite
from plant.sim import PlantSim, SimOptions

EVERY = 2  # blocks per LOCAL_POSITION_NED sample: 50 Hz


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Recorder:
    """The sim's sensor suite, recording after every update what each source would put in LOCAL_POSITION_NED."""

    def __init__(self, suite: Any) -> None:
        self.suite = suite
        self.rows: list[list[float]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.suite, name)

    def update_floats(self, t_s: float, state: list[float], sf: list[float]) -> None:
        self.suite.update_floats(t_s, state, sf)
        fused = self.suite.local_position()
        mocap, flow = self.suite.latest_values("mocap", t_s), self.suite.latest_values("flow", t_s)
        if fused is None or mocap is None or flow is None:
            return
        self.rows.append([t_s, *state[0:6], *fused[1], *fused[2], *mocap[1][0], *flow[1][1]])


def fly(cfg: PlantConfig, seconds: float) -> np.ndarray:
    """Take off and hold for ``seconds`` of plant time; one row per block (t, truth pos, vel, fused pos, vel,
    mocap pos, flow vel)."""
    opts = SimOptions(duration_s=seconds, speed_factor=math.inf, offboard_port=_free_port(),
                      offboard_local_port=_free_port(), gcs_port=0)
    sim = PlantSim(cfg, opts)
    recorder = _Recorder(sim.sensors)
    sim.sensors = recorder  # type: ignore[assignment]

    async def run() -> None:
        await sim.endpoint.open()
        try:
            assert sim.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), (1, 191))[0] == 0
            nan = math.nan
            assert sim.command(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, nan, nan, nan), (1, 191))[0] == 0
            await sim._loop()
        finally:
            sim.endpoint.close()

    asyncio.run(run())
    return np.array(recorder.rows)


def _line(name: str, d: np.ndarray) -> str:
    rms = np.sqrt(np.mean(d**2, axis=0)) * 100.0
    peak = np.max(np.linalg.norm(d, axis=1))
    return (f"  {name:<34} rms x {rms[0]:5.1f}  y {rms[1]:5.1f}  z {rms[2]:5.1f} cm/s   "
            f"3-D rms {np.sqrt(np.mean(np.sum(d**2, axis=1))) * 100:5.1f} cm/s   peak {peak:4.2f} m/s")


def report_flight(rows: np.ndarray, hold_from_s: float) -> None:
    rows = rows[::EVERY]
    t = rows[:, 0]
    hold = t >= hold_from_s
    truth_p, truth_v = rows[:, 1:4], rows[:, 4:7]
    sources = {"estimator": (rows[:, 7:10], rows[:, 10:13]), "mocap + flow": (rows[:, 13:16], rows[:, 16:19])}
    print(f"flown plant, take-off then hold, {t[-1]:.0f} s at 50 Hz (figures over t >= {hold_from_s:.0f} s):")
    for name, (p, v) in sources.items():
        print(_line(f"{name}: d(pos)/dt - vel", inconsistency_mps(t[hold], p[hold], v[hold])))
        print(_line(f"{name}: same over 0.2 s windows", inconsistency_mps(t[hold], p[hold], v[hold], window_s=0.2)))
        err = p[hold] - truth_p[hold]
        off = err.mean(axis=0)
        wander = err - off
        vel_rms = np.sqrt(np.mean((v[hold] - truth_v[hold]) ** 2, axis=0))
        print(f"  {name:<34} pos - truth: mean {np.round(off, 3).tolist()} m, std "
              f"{np.round(wander.std(axis=0) * 100, 1).tolist()} cm, max |wander| "
              f"{np.max(np.abs(wander)) * 100:.1f} cm; vel - truth rms {np.round(vel_rms * 100, 1).tolist()} cm/s")


def report_agile(cfg: SensorsConfig, seed: int, seconds: float) -> None:
    """The estimator on a Lissajous truth: x = A sin(w t), y = A sin(2 w t) / 2 (peak acceleration A (2w)^2 / 2)."""
    suite = SensorSuite(cfg, seed)
    amp, w = 1.5, 1.15  # peak |a| ~4 m/s^2 on y
    ts, out = [], []
    for k in range(round(seconds / 0.01) + 1):
        t = k * 0.01
        p = [amp * math.sin(w * t), 0.5 * amp * math.sin(2 * w * t), -1.5]
        v = [amp * w * math.cos(w * t), amp * w * math.cos(2 * w * t), 0.0]
        suite.update_floats(t, [*p, *v, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, -9.80665])
        if k % EVERY == 0:
            fused = suite.local_position()
            assert fused is not None
            ts.append(t)
            out.append([*fused[1], *fused[2]])
    o = np.array(out)
    print(f"estimator on an agile Lissajous (peak acceleration {amp * (2 * w) ** 2 / 2:.1f} m/s^2), {seconds:.0f} s:")
    print(_line("estimator: d(pos)/dt - vel", inconsistency_mps(np.array(ts), o[:, 0:3], o[:, 3:6])))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="plant seconds flown")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--conditions", type=Path, help="conditions file (default: the estimator source alone)")
    args = ap.parse_args(argv)
    if args.conditions:
        cfg = load_plant_config(args.conditions)
    else:
        cfg = plant_config_from_mapping({"seed": args.seed, "sensors": {"local_position": {"source": "estimator"}}})
    if cfg.sensors.local_position.source != "estimator":
        print("the conditions' sensors.local_position.source is not estimator", file=sys.stderr)
        return 2
    report_flight(fly(cfg, args.seconds), hold_from_s=8.0)
    report_agile(cfg.sensors, cfg.seed, args.seconds)
    offsets = [FusedPositionOutput(cfg.sensors.local_position, seed).z_offset_m for seed in range(100)]
    print(f"z origin offset over seeds 0..99: min {min(offsets):+.3f} m, max {max(offsets):+.3f} m, "
          f"seed {cfg.seed}: {FusedPositionOutput(cfg.sensors.local_position, cfg.seed).z_offset_m:+.3f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())

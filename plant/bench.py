"""`python -m plant.bench`: the plant's real-time factor free-running with no companion, and per-step costs.

The vehicle is armed and taken off by the emulated autopilot, then holds, so the attitude and position loops,
the sensors and the MAVLink streams all do their full work (nobody listens on the ports).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import socket
import statistics
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from plant.config import plant_config_from_mapping
from plant.sim import AUTOPILOT_PERIOD_US, PlantSim, SimOptions


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _whole_plant(sim_seconds: float) -> tuple[float, PlantSim]:
    opts = SimOptions(duration_s=sim_seconds, speed_factor=math.inf, offboard_port=_free_port(),
                      offboard_local_port=_free_port(), gcs_port=0)  # fmt: skip
    sim = PlantSim(plant_config_from_mapping({}), opts)
    await sim.endpoint.open()
    assert sim.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), (1, 191))[0] == 0
    assert sim.command(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, math.nan, math.nan, math.nan), (1, 191))[0] == 0
    t0 = time.perf_counter()
    try:
        await sim._loop()
    finally:
        sim.endpoint.close()
    return time.perf_counter() - t0, sim


def _per_call_us(fn, n: int) -> tuple[float, float]:
    samples = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        samples.append((time.perf_counter_ns() - t0) / 1e3)
    return statistics.median(samples), float(np.percentile(samples, 99))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m plant.bench", description=__doc__)
    p.add_argument("--seconds", type=float, default=60.0, help="simulated seconds for the whole-plant run")
    args = p.parse_args(argv)

    wall, sim = asyncio.run(_whole_plant(args.seconds))
    alt = -sim.vehicle.state.pos_ned_m[2]
    print(f"whole plant, free-running, no companion: {args.seconds:.0f} s simulated in {wall:.2f} s wall "
          f"-> real-time factor {args.seconds / wall:.0f}x (one core); altitude at end {alt:.2f} m")  # fmt: skip

    state = sim.vehicle.state
    motor = sim.stack.internals.motor_cmd.copy()
    dt_s = AUTOPILOT_PERIOD_US * 1e-6
    med, p99 = _per_call_us(lambda: sim.vehicle.step(motor, dt_s), 3000)
    print(f"physics, one 10 ms step (RK4 substeps at {1 / sim.vehicle.physics_dt_s:.0f} Hz): "
          f"median {med:.1f} us, p99 {p99:.1f} us")  # fmt: skip
    med, p99 = _per_call_us(lambda: sim.stack.update(sim.t_us, state, False), 3000)
    print(f"autopilot tick (commander, land detector, position + attitude loop, mixer): "
          f"median {med:.1f} us, p99 {p99:.1f} us")  # fmt: skip
    med, p99 = _per_call_us(lambda: sim.sensors.update(sim.t_us * 1e-6, state, sim.vehicle.specific_force_frd_mps2),
                            3000)  # fmt: skip
    print(f"sensors update: median {med:.1f} us, p99 {p99:.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Cost of the sensor suite per physics block: ``python bench/bench_sensors.py [--blocks N] [--dt-ms 10]``.

Prints microseconds per ``SensorSuite.update`` with the default configuration (mocap 100 Hz, flow 50 Hz,
IMU and attitude 250 Hz) on a moving, rotating vehicle, and the samples taken per block.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from flightcore.frames import wxyz_from_euler_zyx
from plant.dynamics.multirotor import VehicleState
from plant.sensors.sensors import SensorsConfig, SensorSuite


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--blocks", type=int, default=5000)
    ap.add_argument("--dt-ms", type=float, default=10.0)
    args = ap.parse_args()
    dt = args.dt_ms * 1e-3
    suite = SensorSuite(SensorsConfig(), seed=0)
    sf = np.array([0.0, 0.0, -9.80665])
    states = []
    for k in range(args.blocks + 1):
        t = k * dt
        q = wxyz_from_euler_zyx(0.1 * np.sin(t), 0.1 * np.cos(t), 0.2 * t)
        states.append(VehicleState(np.array([np.sin(t), np.cos(t), -2.0]), np.array([np.cos(t), -np.sin(t), 0.0]),
                                   q, np.array([0.1, -0.1, 0.2]), np.zeros(4)))
    t0 = time.perf_counter()
    for k, st in enumerate(states):
        suite.update(k * dt, st, sf)
    elapsed = time.perf_counter() - t0
    taken = sum(suite.counts(n)[0] for n in suite.names)
    per_update_us = elapsed / len(states) * 1e6
    share = elapsed / (len(states) * dt) * 100.0
    print(f"blocks={len(states)} dt={args.dt_ms:g} ms  {per_update_us:.1f} us/update  "
          f"{taken / len(states):.2f} samples/update  ({share:.2f} % of real time)")


if __name__ == "__main__":
    main()

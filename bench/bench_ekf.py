"""Cost of the EKF's operations on this machine: ``python bench/bench_ekf.py``.

Prints microseconds per call for the sensor mix the companion sees (mocap + IMU at 100 Hz, velocity at
50 Hz, setpoints at 50 Hz), in order and with positions arriving late (re-filtering), so the budget next to
the MPC can be checked. Numbers, not assertions: speed depends on the machine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from companion.estimation.ekf import DisturbanceEKF
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel


def _bench_model() -> VehicleModel:
    return VehicleModel.model_validate(
        {
            "name": "bench_quad",
            "mass_kg": 1.55,
            "hover_thrust": 0.6,
            "roll": {"tau_s": 0.12, "gain": 1.0},
            "pitch": {"tau_s": 0.12, "gain": 1.0},
            "yaw": {"tau_s": 0.3, "gain": 1.0},
            "drag_lin_n_per_mps": (0.25, 0.25, 0.3),
            "limits": {"max_thrust_n": 25.0},
        }
    )


def _stream(seconds: float, pos_delay_s: float, seed: int = 0) -> list[tuple[float, float, str, np.ndarray]]:
    """(arrival time, stamp, kind, value) of a hover's messages, positions arriving ``pos_delay_s`` late."""
    rng = np.random.default_rng(seed)
    events = []
    for k in range(1, round(seconds * 100) + 1):
        t = k * 0.01
        events.append((t + pos_delay_s, t, "pos", np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.002, 3)))
        events.append((t, t, "att", rng.normal(0, 0.0087, 3)))
        if k % 2 == 0:
            events.append((t, t, "vel", rng.normal(0, 0.05, 3)))
            events.append((t, t, "input", np.array([0.0, 0.0, 0.0])))
    events.sort(key=lambda e: e[0])
    return events


def run(seconds: float = 5.0) -> dict[str, float]:
    model = _bench_model()
    hover_n = model.mass_kg * GRAVITY_MPS2
    results = {}
    for label, delay in (("in order", 0.0), ("positions 20 ms late", 0.02), ("positions 100 ms late", 0.1)):
        ekf = DisturbanceEKF(model)
        ekf.initialize(0.0, np.array([0.0, 0.0, 1.0]))
        events = _stream(seconds, delay)
        start = time.perf_counter()
        for _, stamp, kind, value in events:
            if kind == "input":
                ekf.set_input(stamp, value, hover_n)
            elif kind == "pos":
                ekf.update_position(stamp, value)
            elif kind == "vel":
                ekf.update_velocity(stamp, value)
            else:
                ekf.update_attitude(stamp, value)
        elapsed = time.perf_counter() - start
        results[label] = elapsed / len(events) * 1e6
        results[f"{label}: CPU share of real time"] = elapsed / seconds
        results[f"{label}: messages dropped"] = ekf.counters.late_dropped
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated flight time per case")
    args = parser.parse_args()
    for label, value in run(args.seconds).items():
        if ":" in label:
            print(f"  {label:45s} {value:8.3f}")
        else:
            print(f"{label:47s} {value:8.1f} us/message")


if __name__ == "__main__":
    main()

"""Per-call cost of the emulated autopilot's control laws (one tick of each), printed in microseconds.

    python bench/bench_autopilot.py [--airframe default_quad] [--calls 5000]

The 100 Hz loop budget is 10 ms of simulated time; in lockstep these costs add directly to each tick. Each figure
is the best of 30 short runs, so a shared machine's other work mostly drops out; the backend (compiled C or
CasADi VM) is printed with it.
"""

from __future__ import annotations

import argparse
import timeit

import numpy as np

from flightcore import codegen
from flightcore.frames import wxyz_from_euler_zyx
from plant.autopilot import attitude_control
from plant.autopilot.attitude_control import ATTITUDE_DEFAULTS, AttitudeController
from plant.autopilot.position_control import POSITION_DEFAULTS, PositionController
from plant.dynamics.airframe import load_airframe


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python bench/bench_autopilot.py", description=__doc__.splitlines()[0])
    parser.add_argument("--airframe", default="default_quad")
    parser.add_argument("--calls", type=int, default=5000)
    args = parser.parse_args(argv)
    airframe = load_airframe(args.airframe)
    att = AttitudeController(ATTITUDE_DEFAULTS, airframe)
    pos = PositionController(POSITION_DEFAULTS)
    q = wxyz_from_euler_zyx(0.1, 0.05, 0.3)
    q_sp = wxyz_from_euler_zyx(0.0, 0.1, 0.2)
    omega = np.array([0.1, -0.05, 0.02])
    torque = np.array([0.1, 0.1, 0.1])
    pos_sp, vel_sp, here, vel = np.zeros(3), np.full(3, np.nan), np.array([0.1, 0.0, -1.0]), np.zeros(3)
    cases = {
        "AttitudeController.update": lambda: att.update(q_sp, 0.6, q, omega, 0.01),
        "AttitudeController.update_rates": lambda: att.update_rates(omega, 0.6, omega, 0.01),
        "Mixer.mix": lambda: att.mixer.mix(0.6, torque),
        "PositionController.update": lambda: pos.update(pos_sp, vel_sp, 0.0, here, vel, 0.01),
    }
    backend = "compiled C" if codegen.is_compiled(attitude_control.step_function(att.mixer.n_rotors)) else "CasADi VM"
    number = max(1, args.calls // 30)
    for name, fn in cases.items():
        per_call_us = 1e6 * min(timeit.repeat(fn, number=number, repeat=30)) / number
        print(f"{name:34s} {per_call_us:8.1f} us/call  ({backend})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Cost of the plant's vehicle physics alone: microseconds per 10 ms ``Multirotor.step`` and real-time factor.

Run: ``.venv/bin/python bench/bench_physics.py [--airframe default_quad] [--seconds 60]``.
The flight is a hover with a small random motor dither (so rates and drag are exercised), at 500 Hz substeps.
Prints numbers, asserts nothing: targets live in the report, not in tests.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from plant.dynamics.airframe import load_airframe
from plant.dynamics.multirotor import Multirotor, is_compiled, step_function
from plant.dynamics.wind import DrydenConfig, WindConfig, WindModel

STEP_S = 0.01


def run(af_name: str, sim_seconds: float, compiled: bool, wind: WindModel | None) -> tuple[float, ...]:
    """(median, mean, p99 us per step, real-time factor) over ``sim_seconds`` of dithered hover."""
    af = load_airframe(af_name)
    mr = Multirotor(af, wind=wind, pos_ned_m=(0.0, 0.0, -50.0), compiled=compiled)
    st = mr.state
    st.rotor_speed_radps[:] = np.sqrt(af.hover_thrust_norm) * af.rotor_speed_max_radps
    mr.set_state(st)
    rng = np.random.default_rng(0)
    n_steps = round(sim_seconds / STEP_S)
    cmds = np.sqrt(af.hover_thrust_norm) + 0.002 * rng.standard_normal((n_steps, af.n_rotors))
    times = np.empty(n_steps)
    clock = time.perf_counter
    wall0 = clock()
    for i in range(n_steps):
        t0 = clock()
        mr.step(cmds[i], STEP_S)
        times[i] = clock() - t0
    wall = clock() - wall0
    us = times * 1e6
    return statistics.median(us), float(us.mean()), float(np.percentile(us, 99)), sim_seconds / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--airframe", default="default_quad")
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per case")
    args = ap.parse_args()
    af = load_airframe(args.airframe)

    t0 = time.perf_counter()
    fun = step_function(af.n_rotors, 5)
    print(f"step function for {af.n_rotors} rotors, 5 RK4 substeps: {fun.class_name()} "
          f"({'compiled C' if is_compiled(fun) else 'CasADi VM'}), ready in {time.perf_counter() - t0:.2f} s "
          "(includes a compile on a cold cache)")

    gusts = WindConfig(
        mean_ned_mps=(3.0, 1.0, 0.0),
        gusts=DrydenConfig(sigma_uvw_mps=(1.0, 1.0, 0.5), length_uvw_m=(30.0, 30.0, 10.0)),
    )
    cases = [
        ("compiled, no wind", True, None),
        ("compiled, mean + Dryden wind", True, WindModel(gusts, seed=1)),
        ("CasADi VM, no wind", False, None),
    ]
    for label, compiled, wind in cases:
        seconds = args.seconds if compiled else args.seconds / 4
        med, mean, p99, rtf = run(args.airframe, seconds, compiled, wind)
        print(f"{label:30s}: {med:6.1f} us median, {mean:6.1f} mean, {p99:6.1f} p99 per 10 ms step "
              f"-> physics alone {rtf:7.0f}x real time")

    mr = Multirotor(af)
    buf_eval = mr._evaluator(5)  # the bare native call, no Python around it
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        buf_eval()
    print(f"bare step-function call (5 substeps): {(time.perf_counter() - t0) / n * 1e6:.2f} us")


if __name__ == "__main__":
    main()

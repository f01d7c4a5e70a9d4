"""`python bench/bench_plant.py`: the plant's real-time factor free-running with no companion, and where the time goes.

The vehicle is armed and taken off by the emulated autopilot, then holds, so the attitude and position loops,
the sensors and the MAVLink streams all do their full work (nobody listens on the ports). Printed:

* the real-time factor on the wall clock and on the process's CPU time (on a shared machine the CPU-time
  figure is the steadier one; both are pessimistic while other work runs);
* a second, instrumented run: CPU microseconds per 10 ms block spent in each component inside the loop (thread
  CPU time, so time lost to other processes does not count; each timed call adds about half a clock read,
  ~0.3-0.5 us, to its component), the rest being the loop itself, asyncio and the timers;
* per-call costs of the main steps in isolation (median and p99).

``--profile out.prof`` also writes a cProfile of an uninstrumented run (``python -m pstats out.prof``).
``--opcodes`` also counts the Python bytecodes the loop executes per block (and where): unlike any time, that
count does not depend on what else the machine is doing, so it shows a change in the plant's own Python work
on a loaded machine (native calls and system calls count as the one bytecode that makes them; see
``count_opcodes``).
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import math
import os
import socket
import statistics
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from plant import sim as sim_module
from plant.config import plant_config_from_mapping
from plant.link import mavlink_endpoint
from plant.sim import AUTOPILOT_PERIOD_US, PlantSim, SimOptions


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _armed_sim(sim_seconds: float) -> PlantSim:
    opts = SimOptions(duration_s=sim_seconds, speed_factor=math.inf, offboard_port=_free_port(),
                      offboard_local_port=_free_port(), gcs_port=0)
    return PlantSim(plant_config_from_mapping({}), opts)


async def _fly(sim: PlantSim, before: Callable[[], None] | None = None) -> tuple[float, float]:
    """Arm, take off, run the loop to the end; (wall s, CPU s) of the loop."""
    await sim.endpoint.open()
    assert sim.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), (1, 191))[0] == 0
    assert sim.command(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, math.nan, math.nan, math.nan), (1, 191))[0] == 0
    if before is not None:
        before()
    wall0, cpu0 = time.perf_counter(), time.process_time()
    try:
        await sim._loop()
    finally:
        sim.endpoint.close()
    return time.perf_counter() - wall0, time.process_time() - cpu0


class _Timers:
    """Wraps bound methods / module functions with timers that accumulate per label."""

    def __init__(self) -> None:
        self.total_s: dict[str, float] = defaultdict(float)
        self.calls: Counter[str] = Counter()
        self._restore: list[Callable[[], None]] = []

    def wrap(self, owner: Any, name: str, label: str) -> None:
        original = getattr(owner, name)
        total, calls, clock = self.total_s, self.calls, time.thread_time

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = clock()
            try:
                return original(*args, **kwargs)
            finally:
                total[label] += clock() - t0
                calls[label] += 1

        setattr(owner, name, timed)
        if isinstance(owner, type) or hasattr(owner, "__file__"):  # a module: put the original back afterwards
            self._restore.append(lambda: setattr(owner, name, original))

    def wrap_items(self, mapping: dict[Any, Callable[..., Any]], label: str) -> None:
        """Every function in ``mapping`` (e.g. the telemetry framers by message id) timed under ``label``."""
        for key, original in list(mapping.items()):
            holder = type("_Holder", (), {"fn": staticmethod(original)})
            self.wrap(holder, "fn", label)
            mapping[key] = holder.fn
            self._restore.append(lambda key=key, original=original: mapping.__setitem__(key, original))

    def restore(self) -> None:
        for undo in self._restore:
            undo()


# (label, indent): top-level components sum to the loop's work; indented ones are parts of the one above.
_COMPONENTS = [
    ("autopilot tick (FlightStack.update)", 0),
    ("land detector", 1),
    ("commander", 1),
    ("position loop + attitude cascade + mixer (one native call)", 1),
    ("position loop (alone)", 1),
    ("attitude cascade + mixer (alone)", 1),
    ("physics (Multirotor.step)", 0),
    ("sensors (SensorSuite.update)", 0),
    ("telemetry snapshot (sim._refresh_snapshot)", 0),  # the state fields; the sensor values below, on demand
    ("MAVLink streams (publish_due)", 0),
    ("stream schedule", 1),
    ("sensor values the due messages read (sim._snapshot_for)", 1),
    ("build + pack frames (telemetry framers)", 1),
    ("sendto (UdpLink.send_frame)", 1),  # the socket's sendto: publish sends straight to it, as send_frame does
]


class _TimedSocket:
    """A link's socket with a ``sendto`` the timers can wrap (a socket's own attributes cannot be replaced)."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock
        self.sendto = sock.sendto

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sock, name)


def _instrument(sim: PlantSim, timers: _Timers) -> None:
    stack = sim.stack
    timers.wrap(stack, "update", "autopilot tick (FlightStack.update)")
    timers.wrap(stack.land_detector, "update", "land detector")
    timers.wrap(stack.commander, "update", "commander")
    if stack.cascade is not None:
        for method in ("update", "update_floats"):
            timers.wrap(stack.cascade, method, "position loop + attitude cascade + mixer (one native call)")
    timers.wrap(stack.position, "update", "position loop (alone)")
    timers.wrap(stack.attitude, "update", "attitude cascade + mixer (alone)")
    timers.wrap(sim.vehicle, "step", "physics (Multirotor.step)")
    timers.wrap(sim.sensors, "update_floats", "sensors (SensorSuite.update)")
    timers.wrap(sim, "_refresh_snapshot", "telemetry snapshot (sim._refresh_snapshot)")
    timers.wrap(sim, "_snapshot_for", "sensor values the due messages read (sim._snapshot_for)")
    timers.wrap(sim.endpoint, "publish_due", "MAVLink streams (publish_due)")
    for link in sim.endpoint.links:
        timers.wrap(link.streams, "due", "stream schedule")
        if link._sock is not None:  # streamed frames go straight to the socket: time its sendto
            link._sock = _TimedSocket(link._sock)
            timers.wrap(link._sock, "sendto", "sendto (UdpLink.send_frame)")
    timers.wrap_items(mavlink_endpoint.telemetry._FRAMERS, "build + pack frames (telemetry framers)")


def count_opcodes(sim_seconds: float, top: int = 0) -> tuple[float, float, list[tuple[str, float]]]:
    """(bytecodes per block, Python calls per block, the ``top`` functions by bytecodes per block) of the loop.

    Only this repository's code is counted (not asyncio's or the libraries' Python), and the loop's two
    wall-clock paced parts are pinned for the count (a yield to asyncio every block, heartbeats on the plant clock
    only), so the same code gives the same count on any machine at any load."""
    ops: Counter[Any] = Counter()
    calls: Counter[Any] = Counter()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ours: dict[str, bool] = {}

    def local(frame: Any, event: str, arg: Any) -> Any:
        if event == "opcode":
            ops[frame.f_code] += 1
        return local

    def start(frame: Any, event: str, arg: Any) -> Any:
        path = frame.f_code.co_filename
        mine = ours.get(path)
        if mine is None:
            mine = ours[path] = os.path.abspath(path).startswith(root + os.sep) and "site-packages" not in path
        if not mine:
            return None
        calls[frame.f_code] += 1
        frame.f_trace_opcodes = True
        return local

    sim = _armed_sim(sim_seconds)
    pinned = sim_module.WALL_HEARTBEAT_S, sim_module.FREE_RUN_YIELD_S
    sim_module.WALL_HEARTBEAT_S, sim_module.FREE_RUN_YIELD_S = math.inf, 0.0
    try:
        asyncio.run(_fly(sim, lambda: sys.settrace(start)))
    finally:
        sys.settrace(None)
        sim_module.WALL_HEARTBEAT_S, sim_module.FREE_RUN_YIELD_S = pinned
    blocks = sim_seconds * 1e6 / AUTOPILOT_PERIOD_US
    where = [(f"{code.co_name} ({os.path.relpath(code.co_filename, root)}:{code.co_firstlineno})", n / blocks)
             for code, n in ops.most_common(top)]
    return sum(ops.values()) / blocks, sum(calls.values()) / blocks, where


def _per_call_us(fn: Callable[[], object], n: int) -> tuple[float, float]:
    samples = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        samples.append((time.perf_counter_ns() - t0) / 1e3)
    return statistics.median(samples), float(np.percentile(samples, 99))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python bench/bench_plant.py", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0, help="simulated seconds for the whole-plant run")
    p.add_argument("--profile", metavar="PATH", help="also write a cProfile of a whole-plant run to PATH")
    p.add_argument("--opcodes", action="store_true",
                   help="also count the Python bytecodes per block (a figure the machine's load does not change)")
    p.add_argument("--repeat", type=int, default=1, metavar="N",
                   help="whole-plant runs; the fastest is reported (other work on the machine only slows runs down)")
    args = p.parse_args(argv)
    if args.repeat < 1:
        p.error("--repeat must be at least 1")
    blocks = args.seconds * 1e6 / AUTOPILOT_PERIOD_US
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"load average before: {load} (other work on the machine makes every figure below pessimistic)")

    runs = []
    for _ in range(args.repeat):
        sim = _armed_sim(args.seconds)
        runs.append(asyncio.run(_fly(sim)))
    wall, cpu = min(w for w, _ in runs), min(c for _, c in runs)
    alt = -sim.vehicle.state.pos_ned_m[2]
    best = f"best of {args.repeat}: " if args.repeat > 1 else ""
    print(f"whole plant, free-running, no companion: {args.seconds:.0f} s simulated in {best}{wall:.2f} s wall, "
          f"{cpu:.2f} s CPU -> real-time factor {args.seconds / wall:.0f}x wall, {args.seconds / cpu:.0f}x CPU "
          f"(one core; {wall / blocks * 1e6:.0f} us wall, {cpu / blocks * 1e6:.0f} us CPU per 10 ms block); "
          f"altitude at end {alt:.2f} m")

    timed = _armed_sim(args.seconds)
    timers = _Timers()
    try:
        _, cpu_t = asyncio.run(_fly(timed, lambda: _instrument(timed, timers)))
    finally:
        timers.restore()
    print(
        f"where the time goes (instrumented run, {cpu_t / blocks * 1e6:.0f} CPU us per block), CPU us per 10 ms block:"
    )
    top = 0.0
    for label, indent in _COMPONENTS:
        per_block = timers.total_s[label] / blocks * 1e6
        top += per_block if indent == 0 else 0.0
        print(f"  {'  ' * indent}{label:<{62 - 2 * indent}s} {per_block:7.1f}   "
              f"({timers.calls[label] / blocks:.2f} calls/block)")
    print(f"  {'rest: loop, asyncio, timers':<62s} {cpu_t / blocks * 1e6 - top:7.1f}")

    state = sim.vehicle.state
    motor = sim.stack.internals.motor_cmd.copy()
    dt_s = AUTOPILOT_PERIOD_US * 1e-6
    clock = {"t_us": sim.t_us}

    def autopilot_tick() -> None:
        clock["t_us"] += AUTOPILOT_PERIOD_US
        sim.stack.update(clock["t_us"], state, False)

    def sensors_block() -> None:
        clock["t_us"] += AUTOPILOT_PERIOD_US
        sim.sensors.update_floats(clock["t_us"] * 1e-6, sim.vehicle.state_floats(), sim.vehicle.specific_force_floats())

    med, p99 = _per_call_us(lambda: sim.vehicle.step(motor, dt_s), 3000)
    print(f"physics, one 10 ms step (RK4 substeps at {1 / sim.vehicle.physics_dt_s:.0f} Hz): "
          f"median {med:.1f} us, p99 {p99:.1f} us")
    med, p99 = _per_call_us(autopilot_tick, 3000)
    print(f"autopilot tick (commander, land detector, position + attitude loop, mixer): "
          f"median {med:.1f} us, p99 {p99:.1f} us")
    q_sp, thrust = sim.stack.internals.q_sp_frd_ned.copy(), sim.stack.internals.thrust_sp_norm
    med, p99 = _per_call_us(lambda: sim.stack.attitude.update(q_sp, thrust, state.q_frd_ned, state.omega_frd_radps,
                                                              dt_s), 3000)
    print(f"attitude loop alone (attitude P, rate PID, mixer; one native call): median {med:.1f} us, p99 {p99:.1f} us")
    if sim.stack.cascade is not None:
        hold = sim.stack.commander.hold_position_ned_m.copy()
        nan3 = np.full(3, np.nan)
        med, p99 = _per_call_us(lambda: sim.stack.cascade.update(hold, nan3, 0.0, state.pos_ned_m, state.vel_ned_mps,
                                                                 state.q_frd_ned, state.omega_frd_radps, dt_s),
                                3000)
        print(f"position + attitude loop (hold; one native call): median {med:.1f} us, p99 {p99:.1f} us")
    med, p99 = _per_call_us(sensors_block, 3000)
    per_block = sum(getattr(sim.cfg.sensors, name).rate_hz for name in sim.sensors.names) / 100.0
    print(f"sensors, one 10 ms block (~{per_block:.1f} samples): "
          f"median {med:.1f} us, p99 {p99:.1f} us")

    if args.opcodes:
        seconds = min(args.seconds, 3.0)  # tracing every bytecode is ~50x slower; the per-block count is steady
        per_block, calls, where = count_opcodes(seconds, top=12)
        print(f"Python work ({seconds:.0f} s traced): {per_block:.0f} bytecodes and {calls:.0f} Python calls "
              "per block; most bytecodes per block:")
        for name, n in where:
            print(f"  {n:7.1f}  {name}")

    if args.profile:
        prof_sim = _armed_sim(args.seconds)
        profiler = cProfile.Profile()
        asyncio.run(_fly(prof_sim, profiler.enable))
        profiler.disable()
        profiler.dump_stats(args.profile)
        print(f"profile written to {args.profile} (python -m pstats {args.profile})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

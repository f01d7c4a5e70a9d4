"""`fly`: the plant and the companion as two processes talking MAVLink over loopback UDP, one log per run.

Lockstep by default (deterministic for the mission's seeds, as fast as both can compute); ``realtime`` runs on
the wall clock. Each process writes its own MCAP part; they are merged into ``logs/<mission>-<stamp>.mcap``.

``fly_in_process`` is the same lockstep flight for sweeps: the plant and the companion as two asyncio tasks on
one event loop in the calling process, still two MAVLink endpoints on their own loopback UDP sockets, the same
log and the same numbers for the same seeds, without two interpreter start-ups per run and without the two
processes waking each other for every datagram (a 15 s Table I flight: about 5 s instead of 12 s of wall time).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import yaml

from companion.flight.companion import Companion, CompanionOptions, FlightOutcome
from companion.mission.schema import Mission, plant_problems
from flightcore import px4
from flightcore.signing import SigningKeyError, load_signing_key
from mpcflight.analysis.summary import FlightSummary, print_summary
from mpcflight.logread import LogError, merge_logs
from mpcflight.reporting import load_mission_or_report, report_outcome
from plant.config import PlantConfigError, check_plant_block, load_plant_config
from plant.preflight import build_airframe
from plant.sim import PlantSim, SimOptions

PORT_ATTEMPTS = 3  # an in-process flight whose picked port was taken meanwhile flies again on new ones


class PortTaken(OSError):
    """A UDP port picked free (``free_udp_port``) was bound by someone else before this flight's socket bound it.

    Picking a port and binding it are two steps, and other processes (a sweep's other workers, any program
    sending UDP) get ports from the same pool in between: about one flight in a few hundred of a two-worker
    Table I sweep lost that race. Nothing has flown yet when it happens, so ``fly_in_process`` flies again.
    """


@dataclass
class FlyOptions:
    realtime: bool = False
    log_dir: Path = Path("logs")
    gcs: bool = False  # also stream to a ground station on 14550 (QGroundControl)
    progress: bool = True
    keep_parts: bool = False
    python: str = sys.executable
    signing_key_file: Path | None = None  # MAVLink 2 signing on both processes' links
    # called once both processes run: (plant, companion, the folder their log parts go to); tests use it
    on_started: Callable[[subprocess.Popen, subprocess.Popen, Path], None] | None = None


@dataclass
class FlyResult:
    returncode: int
    log_path: Path | None
    companion_rc: int
    plant_rc: int
    summary: FlightSummary | None = None  # the merged log's numbers, as printed (None: no log, or unreadable)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def check_plant_conditions(mission: Mission, conditions: Path) -> str | None:
    """What ``python -m plant --conditions FILE --check`` says of the conditions (schema, airframe, mismatch),
    in this process instead of an interpreter start-up; the message names the mission's plant block."""
    try:
        build_airframe(load_plant_config(conditions))
    except (PlantConfigError, ValueError, OSError) as exc:
        return f"plant: {exc}".replace(str(conditions), f"{mission.source_path}: plant")
    return None


def _check_signing_key(opts: FlyOptions) -> str | None:
    if opts.signing_key_file is None:
        return None
    try:
        load_signing_key(opts.signing_key_file)
    except SigningKeyError as exc:
        return f"fly: {exc}"
    return None


def _env() -> dict[str, str]:
    root = str(Path(__file__).resolve().parent.parent)
    env = dict(os.environ)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _prepare(mission: Mission, opts: FlyOptions) -> tuple[str, Path, Path] | None:
    """The run's name, its parts folder and the plant conditions file; None after printing why it cannot fly
    (and then no parts folder is left behind: nothing flew)."""
    problem = _check_signing_key(opts)
    if problem:
        print(problem, file=sys.stderr)
        return None
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_name = f"{mission.name}-{stamp}-{os.getpid()}"
    parts = opts.log_dir / ".parts" / run_name
    try:
        parts.mkdir(parents=True, exist_ok=True)
        conditions = parts / "plant_conditions.yaml"
        conditions.write_text(yaml.safe_dump(mission.plant or {}, sort_keys=False))
    except OSError as exc:
        print(f"fly: cannot write --log-dir {opts.log_dir}: {exc.strerror or exc}", file=sys.stderr)
        _remove_parts(parts)
        return None
    problem = check_plant_conditions(mission, conditions)
    if problem:
        print(problem, file=sys.stderr)
        _remove_parts(parts)
        return None
    return run_name, parts, conditions


def _remove_parts(parts: Path) -> None:
    """A run's parts folder (``.parts`` stays: another run may be creating its own in it right now)."""
    shutil.rmtree(parts, ignore_errors=True)


def _plant_block_refused(mission: Mission) -> bool:
    """The mission's plant block judged before anything is created, its problems printed at their lines in the
    mission's file (as ``mpcflight check`` prints them)."""
    problems = plant_problems(mission, check_plant_block)
    for problem in problems:
        print(problem, file=sys.stderr)
    return bool(problems)


def fly(mission: Mission, mission_path: Path, opts: FlyOptions) -> FlyResult:
    if _plant_block_refused(mission):
        return FlyResult(2, None, 2, 2)
    prepared = _prepare(mission, opts)
    if prepared is None:
        return FlyResult(2, None, 2, 2)
    run_name, parts, conditions = prepared

    client_port, plant_port = free_udp_port(), free_udp_port()
    rate = mission.controller.pair("lmpc" if mission.controller.type == "auto" else mission.controller.type)[0]
    plant_cmd = [opts.python, "-m", "plant", "--conditions", str(conditions), "--offboard-port", str(client_port),
                 "--offboard-local-port", str(plant_port), "--gcs-port", "14550" if opts.gcs else "0",
                 "--log", str(parts / "plant.mcap"), "--stats", str(parts / "plant_stats.json")]
    if not opts.realtime:
        plant_cmd += ["--lockstep", "--lockstep-period-us", str(round(1e6 / rate))]
    # --no-summary: the merged log's summary is printed here, after the flight
    companion_cmd = [opts.python, "-m", "mpcflight", "run", str(mission_path), "--url",
                     f"udpin:127.0.0.1:{client_port}", "--log", str(parts / "companion.mcap"),
                     "--no-summary"]
    if not opts.realtime:
        companion_cmd.append("--lockstep")
    if not opts.progress:
        companion_cmd.append("--no-progress")
    if opts.signing_key_file is not None:
        plant_cmd += ["--signing-key", str(opts.signing_key_file)]
        companion_cmd += ["--signing-key", str(opts.signing_key_file)]

    with open(parts / "plant_output.txt", "w") as plant_out:
        plant = subprocess.Popen(plant_cmd, env=_env(), stdout=plant_out, stderr=subprocess.STDOUT)
    companion = subprocess.Popen(companion_cmd, env=_env())
    if opts.on_started is not None:
        opts.on_started(plant, companion, parts)
    try:
        companion_rc = companion.wait()
    except KeyboardInterrupt:  # the companion got the same Ctrl-C: let it land the vehicle first
        companion_rc = _wait_after_interrupt(companion)
    finally:
        plant_rc = _stop(plant)
    return _finish(run_name, parts, opts, companion_rc, plant_rc)


def _finish(run_name: str, parts: Path, opts: FlyOptions, companion_rc: int, plant_rc: int) -> FlyResult:
    """Merge the two parts into the run's log, print its summary (kept in the result: read the log once)."""
    out = opts.log_dir / f"{run_name}.mcap"
    try:
        merge_logs([parts / "plant.mcap", parts / "companion.mcap"], out)
    except LogError as exc:
        print(f"fly: could not merge the run's logs ({exc}); parts kept in {parts}", file=sys.stderr)
        return FlyResult(1, None, companion_rc, plant_rc)
    summary = print_summary(out, "fly")
    print(f"log: {out}")
    if not opts.keep_parts and companion_rc == 0:
        shutil.rmtree(parts, ignore_errors=True)
    return FlyResult(0 if companion_rc == 0 else 1, out, companion_rc, plant_rc, summary)


def fly_in_process(mission: Mission, mission_path: Path, opts: FlyOptions) -> FlyResult:
    """A lockstep flight with the plant and the companion as two tasks on one event loop in this process.

    Each side is the code its process runs (``plant.sim.PlantSim``, ``companion.flight.companion.Companion``) on
    its own MAVLink endpoint and loopback UDP sockets on fresh ports, so the log and the numbers are those of ``fly``
    for the same seeds. For sweeps: a worker process imports everything once and flies run after run. No
    signal handlers are installed (any thread may call this; there is no vehicle to land), ``on_started`` is
    not called, and a real-time flight needs ``fly``'s two processes.
    """
    if opts.realtime:
        raise ValueError("fly_in_process flies lockstep only: a real-time flight needs fly()'s two processes")
    prepared = _prepare(mission, opts)
    if prepared is None:
        return FlyResult(2, None, 2, 2)
    run_name, parts, conditions = prepared
    with _flight_logging():
        companion_rc, plant_rc = asyncio.run(_fly_tasks(mission_path, conditions, parts, opts))
    return _finish(run_name, parts, opts, companion_rc, plant_rc)


@contextlib.contextmanager
def _flight_logging() -> Iterator[None]:
    """The two processes' logging set-up (plant at INFO, the companion at WARNING) to this process's stderr."""
    saved = []
    for name, level, fmt in (("plant", logging.INFO, "plant %(levelname)s %(message)s"),
                             ("companion", logging.WARNING, "%(name)s %(levelname)s %(message)s"),
                             ("pymavlink", logging.WARNING, "%(name)s %(levelname)s %(message)s")):
        logger = logging.getLogger(name)
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(fmt))
        saved.append((logger, handler, logger.level, logger.propagate))
        logger.addHandler(handler)
        logger.setLevel(level)
        logger.propagate = False
    try:
        yield
    finally:
        for logger, handler, level, propagate in saved:
            logger.removeHandler(handler)
            logger.setLevel(level)
            logger.propagate = propagate


async def _fly_tasks(mission_path: Path, conditions: Path, parts: Path, opts: FlyOptions) -> tuple[int, int]:
    """Plant and companion as ``python -m plant --lockstep`` and ``mpcflight run --lockstep`` would run them;
    their return codes."""
    mission = load_mission_or_report(mission_path)  # as the companion process reads it
    if mission is None:
        return 2, 0
    key = load_signing_key(opts.signing_key_file) if opts.signing_key_file is not None else None
    for attempt in range(1, PORT_ATTEMPTS + 1):
        try:
            return await _fly_once(mission, conditions, parts, opts, key)
        except PortTaken as exc:
            if attempt == PORT_ATTEMPTS:
                print(f"fly: {exc} ({attempt} attempts, each on new ports)", file=sys.stderr)
                return 1, 2
            print(f"fly: {exc}; flying again on new ports", file=sys.stderr)
    raise AssertionError("unreachable")


def _port_taken(exc: BaseException | None) -> bool:
    """Whether ``exc`` (or what caused it) is a bind that found its address in use."""
    while exc is not None:
        if isinstance(exc, OSError) and exc.errno == errno.EADDRINUSE:
            return True
        exc = exc.__cause__
    return False


async def _fly_once(mission: Mission, conditions: Path, parts: Path, opts: FlyOptions, key: bytes | None
                    ) -> tuple[int, int]:
    """One attempt of ``_fly_tasks`` on fresh ports; ``PortTaken`` if either side could not bind its port."""
    client_port, plant_port = free_udp_port(), free_udp_port()
    rate = mission.controller.pair("lmpc" if mission.controller.type == "auto" else mission.controller.type)[0]
    sim = PlantSim(load_plant_config(conditions), SimOptions(
        lockstep=True, lockstep_period_us=round(1e6 / rate), offboard_port=client_port, offboard_local_port=plant_port,
        gcs_port=px4.GCS_PORT if opts.gcs else 0, log_path=parts / "plant.mcap", signing_key=key))
    plant_task = asyncio.create_task(_plant_rc(sim, parts / "plant_stats.json"), name="plant")
    companion_task = asyncio.create_task(_companion_rc(mission, CompanionOptions(
        url=f"udpin:127.0.0.1:{client_port}", lockstep=True, log_path=parts / "companion.mcap",
        progress=opts.progress, signing_key=key)), name="companion")
    await asyncio.wait({plant_task, companion_task}, return_when=asyncio.FIRST_COMPLETED)
    if not companion_task.done():  # the plant ended first (its sockets): the companion has no one to fly
        companion_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await companion_task
        plant_rc = plant_task.result()  # PortTaken goes up from here
        print("companion: the plant stopped before the flight ended", file=sys.stderr)
        return 1, plant_rc
    sim.stop()
    plant_rc = await plant_task
    return companion_task.result(), plant_rc  # the plant has stopped when the companion's PortTaken goes up


async def _plant_rc(sim: PlantSim, stats_path: Path) -> int:
    """The plant's run to its stop, as ``plant.cli`` (an unusable socket is rc 2), with its stats file."""
    try:
        await sim.run()
    except OSError as exc:
        if _port_taken(exc):
            raise PortTaken(errno.EADDRINUSE, f"plant: {exc}") from exc
        print(f"plant: {exc}", file=sys.stderr)
        return 2
    stats_path.write_text(json.dumps(sim.stats(), default=str, indent=2))
    return 0


async def _companion_rc(mission: Mission, copts: CompanionOptions) -> int:
    """The companion's flight and its return code, as ``mpcflight run`` (an exception is a crash: rc 1)."""
    try:
        outcome = await Companion(mission, copts).run()
    except TimeoutError as exc:
        print(f"companion: {exc}", file=sys.stderr)
        outcome = FlightOutcome(False, str(exc))
    except Exception as exc:
        if _port_taken(exc):
            raise PortTaken(errno.EADDRINUSE, f"companion: {exc}") from exc
        traceback.print_exc()
        return 1
    return report_outcome(outcome)


def _wait_after_interrupt(proc: subprocess.Popen) -> int:
    while True:
        try:
            return proc.wait()
        except KeyboardInterrupt:
            proc.send_signal(signal.SIGTERM)


def _stop(proc: subprocess.Popen, timeout_s: float = 15.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()
    return proc.returncode

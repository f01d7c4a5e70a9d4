"""`fly`: the plant and the companion as two processes talking MAVLink over loopback UDP, one log per run.

Lockstep by default (deterministic for the mission's seeds, as fast as both can compute); ``realtime`` runs on
the wall clock. Each process writes its own MCAP part; they are merged into ``logs/<mission>-<stamp>.mcap``.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import yaml

from companion.mission.schema import Mission

PLANT_START_TIMEOUT_S = 60.0  # a first run on a machine compiles the physics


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


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _check_plant_conditions(mission: Mission, conditions: Path, opts: FlyOptions) -> str | None:
    proc = subprocess.run([opts.python, "-m", "plant", "--conditions", str(conditions), "--check"],
                          capture_output=True, text=True, env=_env())  # fmt: skip
    if proc.returncode != 0:
        text = (proc.stderr or proc.stdout).strip().replace(str(conditions), f"{mission.source_path}: plant")
        return text
    return None


def _check_signing_key(opts: FlyOptions) -> str | None:
    from flightcore.signing import SigningKeyError, load_signing_key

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


def fly(mission: Mission, mission_path: Path, opts: FlyOptions) -> FlyResult:
    from companion.analysis.summary import format_summary, summarize
    from flightcore.logread import LogError, merge_logs

    stamp = time.strftime("%Y%m%d-%H%M%S")
    opts.log_dir.mkdir(parents=True, exist_ok=True)
    run_name = f"{mission.name}-{stamp}-{os.getpid()}"
    parts = opts.log_dir / ".parts" / run_name
    parts.mkdir(parents=True, exist_ok=True)
    conditions = parts / "plant_conditions.yaml"
    conditions.write_text(yaml.safe_dump(mission.plant or {}, sort_keys=False))
    problem = _check_signing_key(opts) or _check_plant_conditions(mission, conditions, opts)
    if problem:
        print(problem, file=sys.stderr)
        return FlyResult(2, None, 2, 2)

    client_port, plant_port = free_udp_port(), free_udp_port()
    rate = mission.controller.pair("lmpc" if mission.controller.type == "auto" else mission.controller.type)[0]
    plant_cmd = [opts.python, "-m", "plant", "--conditions", str(conditions), "--offboard-port", str(client_port),
                 "--offboard-local-port", str(plant_port), "--gcs-port", "14550" if opts.gcs else "0",
                 "--log", str(parts / "plant.mcap"), "--stats", str(parts / "plant_stats.json")]  # fmt: skip
    if not opts.realtime:
        plant_cmd += ["--lockstep", "--lockstep-period-us", str(round(1e6 / rate))]
    companion_cmd = [opts.python, "-m", "companion", "run", str(mission_path), "--url",
                     f"udpin:127.0.0.1:{client_port}", "--log", str(parts / "companion.mcap")]  # fmt: skip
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
    out = opts.log_dir / f"{run_name}.mcap"
    try:
        merge_logs([parts / "plant.mcap", parts / "companion.mcap"], out)
    except LogError as exc:
        print(f"fly: could not merge the run's logs ({exc}); parts kept in {parts}", file=sys.stderr)
        return FlyResult(1, None, companion_rc, plant_rc)
    try:
        print(format_summary(summarize(out)))
    except (LogError, ValueError) as exc:
        print(f"fly: could not summarise {out}: {exc}", file=sys.stderr)
    print(f"log: {out}")
    if not opts.keep_parts and companion_rc == 0:
        shutil.rmtree(parts, ignore_errors=True)
    return FlyResult(0 if companion_rc == 0 else 1, out, companion_rc, plant_rc)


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

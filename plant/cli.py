"""`python -m plant`: a PX4-SITL-like vehicle on the default ports, on the ground, disarmed."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import signal
import sys
from collections.abc import Callable
from pathlib import Path

from flightcore import px4
from flightcore.cli_args import (
    count,
    finite_float,
    float_range,
    parse_args,
    port,
    port_or_off,
    positive_float,
    writable_file,
)
from flightcore.signing import SigningKeyError, load_signing_key
from plant.autopilot.ardupilot.params import copter_param_table
from plant.autopilot.params import ParamError, ParamTable
from plant.config import PlantConfig, PlantConfigError, load_plant_config, plant_config_from_mapping
from plant.preflight import build_airframe, check_faults
from plant.sim import PlantSim, SimOptions


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m plant", description=__doc__)
    p.add_argument("--conditions", type=Path, help="plant conditions YAML (airframe, wind, sensors, seed, ...)")
    p.add_argument("--airframe", help="airframe name (plant/airframes/<name>.yaml) or path; overrides the file")
    p.add_argument("--seed", type=count, help="random seed for sensors and wind; overrides the file")
    p.add_argument("--lockstep", action="store_true", help="sim clock is the master (see docs/architecture.md)")
    p.add_argument("--lockstep-period-us", type=_param("SIM_LKS_PER_US"), metavar="US",
                   help="control period the plant waits at (SIM_LKS_PER_US, 1000..1000000)")
    p.add_argument("--lockstep-timeout", type=positive_float, default=2.0, metavar="S",
                   help="wall seconds (> 0) to wait for a setpoint")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (loopback by default)")
    p.add_argument("--remote-host", help="where to send (default: --host, or 127.0.0.1 when binding 0.0.0.0)")
    p.add_argument("--offboard-port", type=port, default=px4.OFFBOARD_PORT,
                   help="remote port of the API link (1..65535)")
    p.add_argument("--gcs-port", type=port_or_off, default=px4.GCS_PORT,
                   help="remote port of the GCS link (1..65535; 0: off)")
    p.add_argument("--offboard-local-port", type=port, default=14580)
    p.add_argument("--gcs-local-port", type=port, default=18570)
    p.add_argument("--log", type=writable_file, help="write the plant's MCAP run log here")
    p.add_argument("--duration", type=positive_float, metavar="S",
                   help="stop after this many seconds (> 0) of plant time")
    p.add_argument("--speed", type=float_range(0.0, lo_open=True, allow_inf=True), default=1.0,
                   help="real time only: run this many times faster (> 0; inf: as fast as the CPU allows)")
    p.add_argument("--clock-rate", type=finite_float, metavar="R",
                   help="real time: plant seconds per wall second, as PX4 SITL's 0.85-0.99 (conditions clock.rate)")
    p.add_argument("--clock-jitter", type=finite_float, metavar="STD",
                   help="relative std of that rate, redrawn every --clock-period (clock.jitter)")
    p.add_argument("--clock-period", type=finite_float, metavar="S",
                   help="plant seconds per rate draw (clock.period_s)")
    p.add_argument("--clock-step-jitter-ms", type=finite_float, metavar="MS",
                   help="std of each pacing step's wall-time jitter (clock.step_jitter_ms)")
    p.add_argument("--position-source", choices=("mocap", "estimator"),
                   help="LOCAL_POSITION_NED from mocap or a PX4-EKF2-like estimator (sensors.local_position.source)")
    p.add_argument("--check", action="store_true", help="validate the conditions and exit")
    p.add_argument("--stats", type=writable_file, help="write link and timing statistics as JSON on exit")
    p.add_argument("--signing-key", type=Path, metavar="FILE",
                   help="MAVLink 2 signing key file (32 raw bytes or 64 hex): sign all, accept only signed")
    p.add_argument("--allow-source", type=parse_source, action="append", default=[], metavar="SYS:COMP",
                   help="obey commands and setpoints only from this system:component (repeatable; default: any)")
    p.add_argument("--fault", action="append", default=[], metavar="KIND@START+DURATION[:key=value,...]",
                   help="inject a fault (repeatable; added to the conditions' faults, docs/faults.md), "
                        "e.g. packet_loss@2+3:loss_pct=30")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                   help="personality: PX4 SITL (UDP 14540/14550) or ArduCopter SITL (TCP --tcp-port)")
    p.add_argument("--tcp-port", type=port, default=5760, help="ardupilot: TCP port to serve MAVLink on (5760)")
    p.add_argument("--origin-delay", type=_param("SIM_ORIGIN_S", ardupilot=True), metavar="S",
                   help="ardupilot: EKF origin (position, arming in position modes) S s after the first connection "
                        "(default 42, SIM_ORIGIN_S; the EKF-ready delay, 25 s, is capped at it)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _param(name: str, ardupilot: bool = False) -> Callable[[str], float]:
    """An option that sets a parameter: refused at parse time by the parameter's own type and range, not by
    a ParamError once the vehicle is built (the tables are imported only when the option is given)."""

    def parse(text: str) -> float:
        spec = copter_param_table().spec(name) if ardupilot else ParamTable().spec(name)
        try:
            value = float(text)
            typed = int(value) if spec.is_int and value.is_integer() else value
            spec.coerce(typed)
        except ValueError as exc:  # ParamError is one
            detail = str(exc) if isinstance(exc, ParamError) else f"expected a number, got {text!r}"
            raise argparse.ArgumentTypeError(detail) from None
        return typed

    return parse


def parse_source(text: str) -> tuple[int, int]:
    """``SYS:COMP`` -> (system, component), each 1..255."""
    try:
        sys_text, comp_text = text.split(":")
        source = (int(sys_text), int(comp_text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected SYS:COMP, e.g. 1:191") from None
    if not all(1 <= v <= 255 for v in source):
        raise argparse.ArgumentTypeError(f"{text!r}: system and component ids are 1..255")
    return source


def resolve_config(args: argparse.Namespace) -> PlantConfig:
    cfg = load_plant_config(args.conditions) if args.conditions else plant_config_from_mapping({})
    overrides = {}
    if args.airframe:
        overrides["airframe"] = args.airframe
    if args.seed is not None:
        overrides["seed"] = args.seed
    clock = {name: value for name, value in (("rate", args.clock_rate), ("jitter", args.clock_jitter),
             ("period_s", args.clock_period), ("step_jitter_ms", args.clock_step_jitter_ms)) if value is not None}
    if clock:  # over the file's clock section, field by field
        overrides["clock"] = cfg.clock.model_dump() | clock
    if args.position_source:
        sensors = cfg.sensors.model_dump()
        sensors["local_position"]["source"] = args.position_source
        overrides["sensors"] = sensors
    if args.fault:  # merged after the file's own list: "#i" in errors and events counts across both
        overrides["faults"] = [*cfg.model_dump()["faults"], *args.fault]
    if overrides:
        cfg = plant_config_from_mapping(cfg.model_dump() | overrides, "command line")
    return cfg


def main(argv: list[str] | None = None) -> int:
    args = parse_args(build_parser(), argv)
    if isinstance(args, int):
        return args  # argparse printed why (a bad argument: 2)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="plant %(levelname)s %(message)s")
    if not args.verbose:  # pymavlink logs every refused signature at INFO: a flood must not flood the log
        logging.getLogger("pymavlink").setLevel(logging.WARNING)
    try:
        cfg = resolve_config(args)
        airframe = build_airframe(cfg)  # airframe errors surface here, before any socket opens
        check_faults(cfg, airframe)
        signing_key = load_signing_key(args.signing_key) if args.signing_key else None
    except (PlantConfigError, SigningKeyError, ValueError, OSError) as exc:
        print(f"plant: {exc}", file=sys.stderr)
        return 2
    if args.check:
        faults = f", {len(cfg.faults)} fault(s)" if cfg.faults else ""
        print(f"plant: conditions OK (airframe {cfg.airframe}, seed {cfg.seed}{faults})")
        return 0
    opts = SimOptions(
        lockstep=args.lockstep, lockstep_timeout_s=args.lockstep_timeout, duration_s=args.duration,
        host=args.host, remote_host=args.remote_host, offboard_port=args.offboard_port, gcs_port=args.gcs_port,
        offboard_local_port=args.offboard_local_port, gcs_local_port=args.gcs_local_port,
        log_path=args.log, speed_factor=args.speed, lockstep_period_us=args.lockstep_period_us,
        signing_key=signing_key, allowed_sources=tuple(args.allow_source),
        autopilot=args.autopilot, tcp_port=args.tcp_port, origin_delay_s=args.origin_delay,
    )
    return asyncio.run(_run(cfg, opts, args.stats))


async def _run(cfg: PlantConfig, opts, stats_path: Path | None) -> int:
    sim = PlantSim(cfg, opts)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, sim.stop)
    mode = "lockstep" if opts.lockstep else "real time"
    if opts.autopilot == "ardupilot":
        logging.getLogger("plant").info("%s vehicle (%s), ArduCopter on TCP %s:%d", cfg.airframe, mode, opts.host,
                                        opts.tcp_port)
    else:
        logging.getLogger("plant").info(
            "%s vehicle (%s) on %s: offboard -> %d, gcs -> %d", cfg.airframe, mode, opts.host,
            opts.offboard_port, opts.gcs_port,
        )
    try:
        await sim.run()
    except OSError as exc:
        print(f"plant: {exc}", file=sys.stderr)
        return 2
    if stats_path is not None:
        try:
            stats_path.parent.mkdir(parents=True, exist_ok=True)
            stats_path.write_text(json.dumps(sim.stats(), default=str, indent=2))
        except OSError as exc:
            print(f"plant: cannot write --stats {stats_path}: {exc.strerror or exc}", file=sys.stderr)
            return 2
    return 0

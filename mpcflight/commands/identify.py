"""`mpcflight identify LOG... [--out model.yaml]`: the companion's vehicle model fitted from flight logs.

Exit status: 0 every parameter identified; 1 some refused (their values are the base model's, the header and
the table say why); 2 no log readable or nothing identified.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from companion.model.vehicle_model import VehicleModel, VehicleModelError, load_vehicle_model
from flightcore.cli_args import float_range, writable_file
from mpcflight.commands import VERBS
from mpcflight.identify.model_fit import identify, model_yaml, report_lines, to_json
from mpcflight.identify.project_log import log_vehicle_model
from mpcflight.identify.readers import read_flight
from mpcflight.identify.series import IdentifyError


def run(args: argparse.Namespace) -> int:
    series = []
    for path in args.logs:
        try:
            series.append(read_flight(path))
        except IdentifyError as exc:
            print(f"identify: {exc}", file=sys.stderr)
    if not series:
        return 2
    try:
        if args.base is not None:
            base = load_vehicle_model(args.base)
        else:
            logged = next((m for m in (log_vehicle_model(s.source) for s in series if s.log_format == "mcap")
                           if m is not None), None)
            base = VehicleModel.model_validate(logged) if logged is not None else load_vehicle_model("default_quad")
    except (VehicleModelError, ValueError) as exc:
        print(f"identify: --base: {exc}", file=sys.stderr)
        return 2
    ident = identify(series, base, args.mass_kg, args.dead_time, args.name, args.drag_speed)
    for line in report_lines(ident):
        print(line)
    if len(ident.refused) == len(ident.results):
        print("identify: nothing could be identified from these logs", file=sys.stderr)
        return 2
    if args.out is not None:
        try:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(model_yaml(ident), encoding="utf-8")
        except OSError as exc:
            print(f"identify: --out {args.out}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        print(f"model: {args.out}")
    if args.json is not None:
        try:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(to_json(ident), indent=2), encoding="utf-8")
        except OSError as exc:
            print(f"identify: --json {args.json}: {exc.strerror or exc}", file=sys.stderr)
            return 2
    return 1 if ident.refused else 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("identify", help=VERBS["identify"],
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("logs", type=Path, nargs="+", help="flight logs: .mcap (fly/run), .ulg, .bin, .tlog")
    p.add_argument("--out", type=writable_file, help="write the model YAML here (missions load it as vehicle_model)")
    p.add_argument("--json", type=writable_file, help="write the fit report as JSON")
    p.add_argument("--base", help="model whose values are kept for what the logs cannot identify "
                                  "(default: the model the log was flown with, else default_quad)")
    p.add_argument("--mass-kg", type=float_range(0.0, 100.0, lo_open=True, unit="kg"),
                   help="the vehicle's weighed mass, (0, 100] kg (the logs give drag per kg only)")
    p.add_argument("--name", help="name of the written model")
    p.add_argument("--dead-time", action="store_true",
                   help="write the attitude's and the thrust's dead times (the companion predicts through them) "
                        "instead of a first-order lag of tau + dead time")
    p.add_argument("--drag-speed", type=float_range(0.1, 20.0, unit="m/s"), default=1.0, metavar="MPS",
                   help="the linear drag written is the fitted drag's secant at this speed, 0.1..20 m/s (default 1)")
    p.set_defaults(func=run)

"""`mpcflight` (also `python -m mpcflight`): fly missions, run the companion, plan, analyse, sweep."""

from __future__ import annotations

import argparse
import importlib
import logging

from flightcore.cli_args import parse_args
from mpcflight.commands import VERBS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mpcflight", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)
    for verb in VERBS:
        try:
            module = importlib.import_module(f"mpcflight.commands.{verb}")
        except ModuleNotFoundError as exc:
            if exc.name != f"mpcflight.commands.{verb}":
                raise
            continue  # a verb whose module is not there yet
        module.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parse_args(build_parser(), argv)
    if isinstance(args, int):
        return args  # argparse printed why (a bad argument: 2)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(name)s %(levelname)s %(message)s")
    return args.func(args)

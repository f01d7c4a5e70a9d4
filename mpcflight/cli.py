"""`mpcflight` (also `python -m mpcflight`): fly missions, run the companion, plan, analyse, sweep."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Collection, Sequence

from flightcore.cli_args import parse_args
from mpcflight.commands import VERBS


def chosen_verb(argv: Sequence[str]) -> str | None:
    """The verb of a command line (its first word that is one), or None (``--help``, a typo)."""
    return next((word for word in argv if word in VERBS), None)


def build_parser(loaded: Collection[str] = tuple(VERBS)) -> argparse.ArgumentParser:
    """The whole CLI; the verbs in ``loaded`` get their full parser (their module is imported), the others only
    their help line."""
    p = argparse.ArgumentParser(prog="mpcflight", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)
    for name, help_line in VERBS.items():
        if name in loaded:
            importlib.import_module(f"mpcflight.commands.{name}").register(sub)
        else:
            sub.add_parser(name, help=help_line)
    return p


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else argv
    verb = chosen_verb(words)
    args = parse_args(build_parser(() if verb is None else (verb,)), words)
    if isinstance(args, int):
        return args  # argparse printed why (a bad argument: 2)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(name)s %(levelname)s %(message)s")
    return args.func(args)

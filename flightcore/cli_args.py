"""argparse types shared by `mpcflight` and `python -m plant`: bad numbers and paths refused at parse time.

A value refused here ends the command before anything runs or is written: argparse prints the usage and one
line, ``prog: error: argument --speed: must be > 0, got 0``, and exits 2. NaN and infinities are refused
unless an option says what infinity means. Output paths are probed (a file created and removed in the folder
that would hold them) so that a log or report that cannot be written fails before a flight, not after it.
The two processes must not import each other, so their shared types live here.
"""

from __future__ import annotations

import argparse
import errno
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = [
    "count",
    "existing_file",
    "finite_float",
    "float_range",
    "int_range",
    "non_negative_float",
    "parse_args",
    "path_problem",
    "port",
    "port_or_off",
    "positive_float",
    "positive_int",
    "writable_dir",
    "writable_file",
]


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def _describe(lo: float, hi: float, lo_open: bool, hi_open: bool, unit: str) -> str:
    """"> 0 s", "in [0.1, 20] m/s", "" (any number): the range as the messages state it."""
    suffix = f" {unit}" if unit else ""
    if math.isinf(lo) and math.isinf(hi):
        return ""
    if math.isinf(hi):
        return f"{'>' if lo_open else '>='} {lo:g}{suffix}"
    if math.isinf(lo):
        return f"{'<' if hi_open else '<='} {hi:g}{suffix}"
    return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}{suffix}"


def float_range(lo: float = -math.inf, hi: float = math.inf, *, lo_open: bool = False, hi_open: bool = False,
                unit: str = "", allow_inf: bool = False) -> Callable[[str], float]:
    """A float type in [lo, hi] (``lo_open``/``hi_open``: the bound itself excluded); finite unless
    ``allow_inf`` (then also +inf, for options where it means "unbounded")."""
    desc = _describe(lo, hi, lo_open, hi_open, unit)

    def parse(text: str) -> float:
        value = _number(text)
        if value == math.inf and allow_inf:
            return value
        if not math.isfinite(value):
            what = f"{desc or 'a number'} (or inf)" if allow_inf else f"a finite number{' ' + desc if desc else ''}"
            raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
        if (value <= lo if lo_open else value < lo) or (value >= hi if hi_open else value > hi):
            raise argparse.ArgumentTypeError(f"must be {desc}, got {text}")
        return value

    return parse


def finite_float(text: str) -> float:
    """Any finite number (ranges checked where the value is used, e.g. by a conditions schema)."""
    return float_range()(text)


def positive_float(text: str) -> float:
    """A finite number > 0 (durations, periods, rates)."""
    return float_range(0.0, lo_open=True)(text)


def non_negative_float(text: str) -> float:
    """A finite number >= 0 (delays)."""
    return float_range(0.0)(text)


def int_range(lo: int | None = None, hi: int | None = None, *, what: str = "") -> Callable[[str], int]:
    """An integer type in lo..hi (either end open when None); ``what`` names the kind in the message."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            kind = f"{what} " if what else ""
            if hi is None:
                raise argparse.ArgumentTypeError(f"must be {kind}>= {lo}, got {text}")
            if lo is None:
                raise argparse.ArgumentTypeError(f"must be {kind}<= {hi}, got {text}")
            raise argparse.ArgumentTypeError(f"must be {kind}in {lo}..{hi}, got {text}")
        return value

    return parse


count = int_range(0)  # solves, trials: 0 allowed where it means "none"
positive_int = int_range(1)
port = int_range(1, 65535, what="a port")
port_or_off = int_range(0, 65535, what="a port")  # 0: that link is off


def _probe_dir(folder: Path) -> str | None:
    """Why no file can be created in the existing ``folder`` (None: one can); the probe file is removed."""
    try:
        fd, name = tempfile.mkstemp(prefix=".write-probe-", dir=folder)
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    os.unlink(name)
    return None


def _nearest_existing(path: Path) -> Path:
    path = path.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def path_problem(path: Path, *, directory: bool) -> str | None:
    """Why ``path`` (a file, or with ``directory`` a folder, created with its missing parents) cannot be
    written, as the OS says it (``No such file or directory``); None if it can. Creates nothing that stays."""
    if path.exists():
        if directory:
            return _probe_dir(path) if path.is_dir() else os.strerror(errno.ENOTDIR)
        if path.is_dir():
            return os.strerror(errno.EISDIR)
        try:
            with open(path, "ab"):
                pass
        except OSError as exc:
            return exc.strerror or str(exc)
        return None
    ancestor = _nearest_existing(path if directory else path.parent)
    if not ancestor.is_dir():
        return os.strerror(errno.ENOTDIR)
    return _probe_dir(ancestor)


def _writable(text: str, directory: bool) -> Path:
    path = Path(text)
    problem = path_problem(path, directory=directory)
    if problem is not None:
        raise argparse.ArgumentTypeError(f"cannot write {path}: {problem}")
    return path


def writable_file(text: str) -> Path:
    """An output file that can be created (its folder too): checked now, written later."""
    return _writable(text, directory=False)


def writable_dir(text: str) -> Path:
    """An output folder that exists or can be created, and files in it."""
    return _writable(text, directory=True)


def existing_file(text: str) -> Path:
    """An input file that is there and readable."""
    path = Path(text)
    if not path.is_file():
        problem = os.strerror(errno.EISDIR) if path.is_dir() else os.strerror(errno.ENOENT)
        raise argparse.ArgumentTypeError(f"cannot read {path}: {problem}")
    if not os.access(path, os.R_OK):
        raise argparse.ArgumentTypeError(f"cannot read {path}: {os.strerror(errno.EACCES)}")
    return path


def parse_args(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace | int:
    """The parsed arguments, or the exit code argparse chose (2 after its one-line error, 0 after --help):
    returned, not raised, so that ``main(argv)`` called in-process answers with a code as the command does."""
    try:
        return parser.parse_args(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)

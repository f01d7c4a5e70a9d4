"""Which reader a log needs, by its first bytes (a renamed file still reads) and then its suffix."""

from __future__ import annotations

from pathlib import Path

from mpcflight.identify import autopilot_logs
from mpcflight.identify.project_log import read_project_log
from mpcflight.identify.series import FlightSeries, IdentifyError

_MCAP_MAGIC = b"\x89MCAP"
_ULOG_MAGIC = b"ULog\x01\x12\x35"
_DATAFLASH_HEAD = b"\xa3\x95\x80"  # a DataFlash log opens with its FMT-of-FMT record
FORMATS = ("mcap (mpcflight fly/run)", "ulg (PX4)", "bin (ArduPilot DataFlash)", "tlog (MAVLink telemetry)")


def log_format(path: Path) -> str:
    try:
        with path.open("rb") as f:
            head = f.read(8)
    except FileNotFoundError:
        raise IdentifyError(f"{path}: no such log file") from None
    except OSError as exc:
        raise IdentifyError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if not head:
        raise IdentifyError(f"{path}: empty file")
    if head.startswith(_MCAP_MAGIC):
        return "mcap"
    if head.startswith(_ULOG_MAGIC):
        return "ulog"
    if head.startswith(_DATAFLASH_HEAD):
        return "dataflash"
    suffix = path.suffix.lower()
    if suffix == ".tlog":
        return "tlog"
    known = {".mcap": "mcap", ".ulg": "ulog", ".bin": "dataflash"}
    if suffix in known:
        raise IdentifyError(f"{path}: not a {known[suffix]} file (its first bytes are {head[:8]!r})")
    raise IdentifyError(f"{path}: unknown log format (readable: {', '.join(FORMATS)})")


def read_flight(path: str | Path) -> FlightSeries:
    """Any supported log as a FlightSeries; IdentifyError (naming the file) for anything unreadable."""
    path = Path(path)
    fmt = log_format(path)
    if fmt == "mcap":
        return read_project_log(path)
    reader = {"ulog": autopilot_logs.read_ulog, "dataflash": autopilot_logs.read_dataflash,
              "tlog": autopilot_logs.read_tlog}[fmt]
    return reader(path)

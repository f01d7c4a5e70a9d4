"""MAVLink stream names and rates as a mission or a profile gives them: a message name and a rate >= 0 Hz.

Shared because the mission schema judges a mission's ``stream_rates_hz`` and the companion's autopilot profiles
ask for the same streams; both must agree on what a valid one is.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from pymavlink.dialects.v20 import ardupilotmega as mavlink2


def stream_message_id(name: str) -> int:
    """The MAVLink message id of a stream name; ValueError naming it if there is no such message."""
    msg_id = getattr(mavlink2, f"MAVLINK_MSG_ID_{name}", None)
    if msg_id is None:
        raise ValueError(f"stream {name!r} is not a MAVLink message name")
    return int(msg_id)


def check_stream_rate(name: str, rate_hz: object) -> float:
    """The rate as a float; ValueError naming the stream if it is not finite and >= 0 Hz (0 stops the stream)."""
    if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz >= 0.0):
        raise ValueError(f"stream rate for {name} must be finite and >= 0 Hz, got {rate_hz!r}")
    return float(rate_hz)


def check_stream_rates(rates_hz: Mapping[str, float]) -> None:
    """Raise ValueError naming the stream if a rate override is not a MAVLink message at a finite rate >= 0."""
    for name, rate_hz in rates_hz.items():
        check_stream_rate(name, rate_hz)
    for name in rates_hz:
        stream_message_id(name)

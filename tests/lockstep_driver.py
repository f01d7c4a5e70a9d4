"""Drive a real plant in lockstep and keep every message it sent, tagged with the plant time it was sent at.

In lockstep the plant runs one physics block up to each control instant, publishes the streams due in it, sends
the tick marker (SYSTEM_TIME stamped with the instant) and waits for the answer. With the control period equal
to the 10 ms block, every streamed message that arrives between marker k-1 and marker k was built at the
instant of marker k: the send time of each message is known exactly, on the plant clock, whatever the wall
clock did. (A command sent while answering marker k-1 is executed at that marker's instant; its COMMAND_ACK
and STATUSTEXT arrive before marker k, so they carry the instant of marker k.)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4
from tests.plant_harness import MavClient, level_q

PERIOD_US = 10_000  # = the plant's block (its 100 Hz autopilot tick): one block per control instant


@dataclass
class Received:
    t_block_us: int | None  # the instant of the block that sent it (None: the frozen clock before the first tick)
    msg: Any

    @property
    def kind(self) -> str:
        return self.msg.get_type()


# control(t_s, received so far) -> (q, thrust) answering the marker at t_s; it may send commands meanwhile
Control = Callable[[float, list[Received]], tuple[list[float], float]]


def idle(_t_s: float, _rx: list[Received] | None = None) -> tuple[list[float], float]:
    return level_q(), 0.0


def latest(received: list[Received], kind: str) -> Any:
    """The newest message of ``kind`` received so far (None if none)."""
    return next((r.msg for r in reversed(received) if r.kind == kind), None)


def once(t_s: float, at_s: float, done: set, what: str = "") -> bool:
    """True the first time the plant time ``t_s`` reaches ``at_s`` for ``what`` (``done`` remembers which fired)."""
    if (what, at_s) in done or t_s < at_s - 1e-6:
        return False
    done.add((what, at_s))
    return True


def fly(client: MavClient, until_s: float, control: Control = idle, period_us: int = PERIOD_US,
        silence_s: float = 5.0) -> list[Received]:
    """Answer every tick marker up to ``until_s`` of plant time with ``control``'s setpoint; every message the
    plant sent meanwhile, in order, with the instant of the block that sent it."""
    client.wait_heartbeat()
    client.send_attitude(level_q(), 0.0, time_boot_ms=0)  # the first setpoint starts the clock
    out: list[Received] = []
    last_tick_ms: int | None = None
    while True:
        msg = client.next_message(silence_s)
        assert msg is not None, f"the plant went silent at t = {last_tick_ms} ms"
        from_autopilot = msg.get_srcSystem() == px4.AUTOPILOT_SYSID and msg.get_srcComponent() == px4.AUTOPILOT_COMPID
        if msg.get_type() == "SYSTEM_TIME" and from_autopilot:  # in lockstep every SYSTEM_TIME here is a marker
            stamp = int(msg.time_boot_ms)
            if last_tick_ms is not None and stamp <= last_tick_ms:
                continue
            last_tick_ms = stamp
            out.append(Received(stamp * 1000, msg))
            if stamp * 1e-3 >= until_s - 1e-9:
                return out
            q, thrust = control(stamp * 1e-3, out)
            client.send_attitude(q, thrust, time_boot_ms=stamp)
            continue
        t_block = None if last_tick_ms is None else last_tick_ms * 1000 + period_us
        out.append(Received(t_block, msg))


def send_command(client: MavClient, cmd: int, *params: float) -> None:
    """COMMAND_LONG to the autopilot without waiting (its ACK comes in the message stream)."""
    p = [*params, *[0.0] * (7 - len(params))]
    with client._lock:
        client.conn.mav.command_long_send(px4.AUTOPILOT_SYSID, px4.AUTOPILOT_COMPID, cmd, 0, *p)


def arm(client: MavClient, on: bool = True) -> None:
    send_command(client, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if on else 0.0)


def set_mode(client: MavClient, custom_mode: int) -> None:
    main, sub = px4.decode_custom_mode(custom_mode)
    send_command(client, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)


def acks(received: list[Received], cmd: int) -> list[tuple[int | None, int]]:
    """(block instant after which it arrived, result) of every COMMAND_ACK of ``cmd``."""
    return [(r.t_block_us, r.msg.result) for r in received if r.kind == "COMMAND_ACK" and r.msg.command == cmd]

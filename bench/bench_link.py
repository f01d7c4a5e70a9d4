"""``python bench/bench_link.py``: link-layer costs on this machine, printed (never asserted in tests).

* decode: MAVLink state message -> ENU measurement, per message
* setpoint: ENU command -> SET_ATTITUDE_TARGET bytes on a UDP socket, per call
* loopback: how many state messages per second the asyncio reader takes from a UDP blaster on 127.0.0.1
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import threading
import time

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.link.connection import MavlinkLink
from companion.link.measurements import MeasurementDecoder, attitude_target_from_enu


def _state_frames(n: int) -> list[bytes]:
    """Wire bytes of n rounds of the three state streams, stamps increasing."""
    enc = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = []
    for k in range(n):
        t_ms = 1000 + k
        frames.append(enc.attitude_quaternion_encode(t_ms, 0.99, 0.01, 0.1, 0.0, 0.1, 0.2, 0.3).pack(enc))
        frames.append(enc.local_position_ned_encode(t_ms, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(enc))
        frames.append(
            enc.highres_imu_encode(t_ms * 1000, 0, 0, -9.8, 0.1, 0.2, 0.3, 0, 0, 0, 0, 0, 0, 0, 0x3F).pack(
                enc
            )
        )
    return frames


def bench_decode(n: int) -> float:
    frames = _state_frames(n)
    parser = mavlink2.MAVLink(None)
    msgs = [parser.parse_char(f) for f in frames]
    decoder = MeasurementDecoder()
    t = time.perf_counter()
    for msg in msgs:
        decoder.decode(msg)
    return (time.perf_counter() - t) / len(msgs) * 1e6


async def bench_setpoint(n: int) -> float:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    port = sink.getsockname()[1]
    async with MavlinkLink(f"udpout:127.0.0.1:{port}") as link:
        # lock the link onto an "autopilot": answer the link's first heartbeat from the sink socket
        enc = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        sink.settimeout(2.0)
        _, link_addr = await asyncio.to_thread(sink.recvfrom, 512)
        sink.sendto(enc.heartbeat_encode(2, 12, 0, 0, 3).pack(enc), link_addr)
        await link.wait_heartbeat(2.0)
        t = time.perf_counter()
        for k in range(n):
            q, thrust = attitude_target_from_enu(np.array([0.01, 0.02, 1.0]), 0.5)
            link.send_attitude_target(k, q, thrust)
        per_call_us = (time.perf_counter() - t) / n * 1e6
    sink.close()
    return per_call_us


async def bench_loopback(rounds: int) -> tuple[float, int, int]:
    frames = _state_frames(rounds)
    async with MavlinkLink("udpin:127.0.0.1:0") as link:
        decoder = MeasurementDecoder()
        link.subscribe("*", decoder.decode)
        dest = link.local_address
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        def blast() -> None:
            for i, frame in enumerate(frames):
                # at most 128 in flight: we measure the reader, not the kernel dropping a full socket buffer
                while i - link.stats.rx_messages > 128:
                    time.sleep(0.0002)
                tx.sendto(frame, dest)

        t = time.perf_counter()
        sender = threading.Thread(target=blast)
        sender.start()
        while sender.is_alive() or link.stats.rx_messages < len(frames):
            await asyncio.sleep(0.005)
            if time.perf_counter() - t > 30.0 or (not sender.is_alive() and time.perf_counter() - t > 5.0):
                break
        elapsed = time.perf_counter() - t
        sender.join()
        tx.close()
        return link.stats.rx_messages / elapsed, link.stats.rx_messages, len(frames)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python bench/bench_link.py", description=__doc__)
    p.add_argument("--n", type=int, default=10000, help="messages / calls per measurement")
    args = p.parse_args(argv)
    print(f"decode                 {bench_decode(args.n // 3):8.1f} us / message")
    print(f"ENU -> setpoint -> UDP {asyncio.run(bench_setpoint(args.n)):8.1f} us / call")
    rate, got, sent = asyncio.run(bench_loopback(args.n // 3))
    print(f"loopback reader        {rate:8.0f} messages / s ({got} of {sent} received and decoded)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``python -m mpcflight.probe [URL]``: what the companion sees of an autopilot, before flying it.

Connects, waits for the autopilot's HEARTBEAT, picks its profile, optionally configures it (parameter
requirements and stream rates), then listens for a few seconds and prints message rates, the measurements'
decoder statistics, link statistics and command / parameter round-trip times. Changes nothing on the
vehicle unless ``--configure`` is given.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import time
from collections import Counter

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.link.autopilot import (
    AutopilotConfigError,
    UnsupportedAutopilotError,
    configure_autopilot,
    select_profile,
)
from companion.link.connection import DEFAULT_URL, CommandTimeoutError, LinkError, MavlinkLink
from companion.link.measurements import MeasurementDecoder


async def probe(url: str, *, duration_s: float, configure: bool, rtt_samples: int, timeout_s: float) -> int:
    async with MavlinkLink(url) as link:
        print(f"listening on {url} ...")
        info = await link.wait_heartbeat(timeout_s)
        print(f"autopilot: sys {info.system_id} comp {info.component_id}, {info}")
        try:
            profile = select_profile(info)
        except UnsupportedAutopilotError as exc:
            print(f"unsupported: {exc}")
            return 3
        print(f"profile: {profile.name}; mode {profile.mode_name(info)}; armed {profile.armed(info)}")
        print(f"thrust: {profile.thrust_semantics}")
        if configure:
            try:
                report = await configure_autopilot(link, profile)
            except AutopilotConfigError as exc:
                print(f"NOT READY: {exc}")
                return 4
            print(f"configured: params {report.params}, writes {report.param_writes}")
            print(f"stream results: {report.stream_results}")

        decoder = MeasurementDecoder()
        counts: Counter[str] = Counter()

        def on_msg(msg: object) -> None:
            counts[msg.get_type()] += 1  # type: ignore[attr-defined]
            decoder.decode(msg)

        unsubscribe = link.subscribe("*", on_msg)
        t0 = time.monotonic()
        await asyncio.sleep(duration_s)
        elapsed_s = time.monotonic() - t0
        unsubscribe()
        print(f"\nmessage rates over {elapsed_s:.1f} s:")
        for name, n in sorted(counts.items()):
            print(f"  {name:<24} {n / elapsed_s:8.1f} Hz")
        print(f"decoder: {decoder.stats}")

        rtts_ms = []
        for _ in range(rtt_samples):
            t = time.perf_counter()
            await link.command_long(
                mavlink2.MAV_CMD_REQUEST_MESSAGE, [mavlink2.MAVLINK_MSG_ID_HEARTBEAT] + [0] * 6
            )
            rtts_ms.append((time.perf_counter() - t) * 1e3)
        if rtts_ms:
            print(
                f"COMMAND_LONG -> COMMAND_ACK: median {statistics.median(rtts_ms):.2f} ms, "
                f"max {max(rtts_ms):.2f} ms over {len(rtts_ms)}"
            )
        s = link.stats
        print(
            f"link: rx {s.rx_messages} (unknown {s.rx_unknown}), bad {s.rx_bad} {dict(s.rx_bad_reasons)}, "
            f"errors {s.rx_errors}, tx {s.tx_messages}; events {[e.kind.value for e in link.events]}"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mpcflight.probe", description=__doc__)
    p.add_argument("url", nargs="?", default=DEFAULT_URL, help=f"pymavlink connection string ({DEFAULT_URL})")
    p.add_argument("--duration", type=float, default=3.0, help="seconds to listen")
    p.add_argument("--configure", action="store_true", help="apply the profile's params and stream rates")
    p.add_argument("--rtt-samples", type=int, default=20, help="command round trips to time")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for a heartbeat")
    args = p.parse_args(argv)
    try:
        return asyncio.run(
            probe(
                args.url,
                duration_s=args.duration,
                configure=args.configure,
                rtt_samples=args.rtt_samples,
                timeout_s=args.timeout,
            )
        )
    except (LinkError, TimeoutError, CommandTimeoutError) as exc:
        print(f"probe: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

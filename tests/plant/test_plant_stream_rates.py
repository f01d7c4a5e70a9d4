"""The onboard link's streams at the rates of plant/link/streams.py (PX4's onboard defaults), counted on the plant
clock: in lockstep, where the instant each message was sent at is known exactly, and SYSTEM_TIME (replaced by
the tick markers in lockstep) in real time by its own stamps. Not judged on the wall clock, so not flaky."""

from __future__ import annotations

import itertools
import time
from collections import Counter

import pytest
from pymavlink.dialects.v20 import common as mavlink

from plant.link.streams import ONBOARD_RATES_HZ
from tests import lockstep_driver as ls
from tests.plant_harness import MavClient, running_plant

pytestmark = pytest.mark.slow
T0_S, T1_S = 0.5, 10.5  # the counting window (t0, t1] of plant time, after the streams' start
NOT_STREAMS = {"HEARTBEAT", "SYSTEM_TIME", "PARAM_VALUE", "COMMAND_ACK", "STATUSTEXT"}


def test_every_onboard_stream_runs_at_its_table_rate_in_plant_time(tmp_path):
    with running_plant(tmp_path, "--lockstep", "--lockstep-period-us", str(ls.PERIOD_US), log=False) as plant:
        client = MavClient(plant.client_port)
        try:
            wall0 = time.monotonic()
            rx = ls.fly(client, T1_S)
            wall_s = time.monotonic() - wall0
        finally:
            client.close()
    window = [r for r in rx if r.t_block_us is not None and T0_S < r.t_block_us * 1e-6 <= T1_S + 1e-9]
    counts = Counter(r.kind for r in window)
    duration = T1_S - T0_S
    expected = {mavlink.mavlink_map[msg_id].msgname: rate for msg_id, rate in ONBOARD_RATES_HZ.items()
                if msg_id != mavlink.MAVLINK_MSG_ID_SYSTEM_TIME}
    assert set(counts) - NOT_STREAMS == set(expected), "exactly the table's streams"
    for name, rate in expected.items():
        assert abs(counts[name] - rate * duration) <= 1, f"{name}: {counts[name]} in {duration} s at {rate} Hz"
    # SYSTEM_TIME on this link is the tick marker in lockstep: one per control instant (10 ms).
    assert counts["SYSTEM_TIME"] == round(duration / (ls.PERIOD_US * 1e-6))
    # HEARTBEAT: 1 Hz on the plant clock, and at least 1 Hz of wall time when the plant runs slower than that.
    beats = counts["HEARTBEAT"]
    assert beats >= duration - 1, beats
    if wall_s < 0.9 * duration:
        assert beats <= duration + 1, (beats, wall_s)


def test_system_time_streams_at_1_hz_of_plant_time_in_real_time(tmp_path):
    assert ONBOARD_RATES_HZ[mavlink.MAVLINK_MSG_ID_SYSTEM_TIME] == 1.0
    with running_plant(tmp_path, log=False) as plant:
        client = MavClient(plant.client_port)
        try:
            client.wait_heartbeat()
            stamps = []
            deadline = time.monotonic() + 10.0
            while len(stamps) < 4 and time.monotonic() < deadline:
                msg = client.recv("SYSTEM_TIME", 3.0)
                if msg is not None:
                    stamps.append(msg.time_boot_ms)
        finally:
            client.close()
    assert len(stamps) == 4, stamps
    assert [b - a for a, b in itertools.pairwise(stamps)] == [1000, 1000, 1000], stamps

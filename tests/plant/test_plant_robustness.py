"""Garbled, truncated, wrong-CRC and unknown frames are counted and ignored; the plant keeps serving."""

from __future__ import annotations

import json
import random
import socket
import time

from pymavlink.dialects.v20 import common as mavlink

from tests.plant_harness import MavClient, running_plant


def test_garbage_is_counted_and_ignored(tmp_path):
    with running_plant(tmp_path, log=False) as p:
        client = MavClient(p.client_port)
        client.wait_heartbeat()
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
        good = mav.command_long_encode(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)
        rng = random.Random(7)
        wrong_crc = bytearray(good)
        wrong_crc[-2] ^= 0x5A
        unknown = bytearray(b"\xfd\x04\x00\x00\x01\x01\xbf\x39\x30\x00abcd\x00\x00")
        frames = [bytes(wrong_crc), good[: len(good) // 2], bytes(unknown), b"\x00" * 40, b"\xfd" * 3]
        frames += [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))) for _ in range(200)]
        for frame in frames:
            raw.sendto(frame, ("127.0.0.1", p.plant_port))
        time.sleep(0.5)
        # Still answering: a parameter read and a command ack after the flood.
        assert client.param("MPC_THR_HOVER") is not None
        assert client.command(31999) == mavlink.MAV_RESULT_UNSUPPORTED
        assert p.proc.poll() is None, "plant still running"
        raw.close()
        client.close()
    stats = json.loads(p.stats_path.read_text())["links"]["offboard"]
    assert stats["rx_bad"] >= 3
    assert stats["rx_unknown"] >= 1

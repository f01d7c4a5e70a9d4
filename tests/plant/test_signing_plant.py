"""MAVLink 2 signing and source filtering on a real plant process, with pymavlink clients as attackers would
write them: signed commands are obeyed; unsigned, tampered, wrong-key and replayed ones are refused and counted
(plant --stats); with --allow-source only the configured system/component is obeyed."""

from __future__ import annotations

import json
import struct
import subprocess
import sys

import psutil
from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4, signing
from tests.fuzz_support import x25
from tests.plant_harness import REPO, MavClient, level_q, running_plant

KEY = bytes(range(7, 39))
WRONG_KEY = bytes(range(60, 92))
NO_ACK_WAIT_S = 1.5  # an accepted command is acked within milliseconds; this is plenty on a loaded machine


def _encoder(key: bytes | None, compid: int = px4.COMPANION_COMPID, link_id: int = 9) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=compid)
    if key is not None:
        signing.enable_signing(mav, key, link_id=link_id)
    return mav


def _command(mav: mavlink.MAVLink, cmd: int, *params: float) -> bytes:
    p = [*params, *[0.0] * (7 - len(params))]
    return mav.command_long_encode(1, 1, cmd, 0, *p).pack(mav)


def _fix_crc(frame: bytearray) -> bytearray:
    """Recompute the CRC after an edit, as an attacker who knows the protocol (not the key) would."""
    length = frame[1]
    msg_id = int.from_bytes(frame[7:10], "little")
    end = 10 + length
    crc = x25(bytes(frame[1:end]) + bytes([mavlink.mavlink_map[msg_id].crc_extra]))
    frame[end : end + 2] = struct.pack("<H", crc)
    return frame


def _acked(client: MavClient, cmd: int, timeout_s: float) -> int | None:
    ack = client.recv("COMMAND_ACK", timeout_s, lambda m: m.command == cmd)
    return None if ack is None else ack.result


def _armed(client: MavClient) -> bool:
    mode = client.heartbeat_mode()
    assert mode is not None, "no heartbeat"
    return mode[0]


def test_signed_link_obeys_signed_and_refuses_the_rest(tmp_path):
    key_file = tmp_path / "link.key"
    signing.write_signing_key(key_file, KEY)
    with running_plant(tmp_path, "--signing-key", str(key_file), log=False) as p:
        client = MavClient(p.client_port)
        try:
            client.wait_heartbeat()  # pymavlink has switched to its MAVLink 2 parser by now
            client.conn.setup_signing(KEY, sign_outgoing=True)  # and verifies what it receives too
            client.drain()
            hb = client.wait_heartbeat()  # the client now refuses unsigned frames: this one verified
            assert hb._signed, "the plant signs what it sends"
            # Signed: obeyed.
            assert client.command(31010) == mavlink.MAV_RESULT_UNSUPPORTED
            client.drain()
            # Unsigned: an arm from a client without the key is not even acknowledged, and nothing arms.
            plain = _encoder(None)
            client.conn.write(_command(plain, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))
            client.conn.write(_command(plain, 31001))
            assert _acked(client, 31001, NO_ACK_WAIT_S) is None
            assert not _armed(client)
            # Tampered: one payload byte flipped after signing, with the CRC left, and with the CRC fixed up.
            signer = _encoder(KEY)
            for cmd, fix in ((31002, False), (31003, True)):
                frame = bytearray(_command(signer, cmd, 1.0))
                frame[10] ^= 0x01  # param1's lowest byte
                client.conn.write(bytes(_fix_crc(frame) if fix else frame))
                assert _acked(client, cmd, NO_ACK_WAIT_S) is None, f"tampered command {cmd} was obeyed"
            # Wrong key.
            client.conn.write(_command(_encoder(WRONG_KEY), 31004))
            assert _acked(client, 31004, NO_ACK_WAIT_S) is None
            # Replayed: the same signed bytes twice (same link id, same timestamp) are obeyed once.
            replay = _command(signer, 31005)
            client.conn.write(replay)
            assert _acked(client, 31005, 5.0) == mavlink.MAV_RESULT_UNSUPPORTED
            client.conn.write(replay)
            assert _acked(client, 31005, NO_ACK_WAIT_S) is None
            # The genuine stream was not disturbed by any of it: a signed arm works.
            assert client.arm() == mavlink.MAV_RESULT_ACCEPTED
            assert client.arm(False) == mavlink.MAV_RESULT_ACCEPTED
        finally:
            client.close()
    stats = json.loads(p.stats_path.read_text())
    assert stats["signing"] is True
    link = stats["links"]["offboard"]
    assert link["rx_unsigned"] == 2
    assert link["rx_bad_signature"] == 2  # CRC-fixed tampering and the wrong key
    assert link["rx_bad"] >= 1  # the tampered frame with its old CRC
    assert link["rx_replayed"] == 1
    assert link["rx_by_type"]["COMMAND_LONG"] == 4  # 31010, 31005 once, arm, disarm: nothing refused got in


def test_allow_source_obeys_only_the_configured_component(tmp_path):
    with running_plant(tmp_path, "--allow-source", "1:191", log=False) as p:
        client = MavClient(p.client_port)  # 1:191, the companion's id
        try:
            client.wait_heartbeat()
            # Nothing listens beyond loopback unless --host says so.
            bound = {c.laddr.ip for c in psutil.Process(p.proc.pid).net_connections(kind="udp")}
            assert bound == {"127.0.0.1"}, bound
            stranger = _encoder(None, compid=190)
            client.conn.write(_command(stranger, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))
            client.conn.write(_command(stranger, 31020))
            for _ in range(3):
                client.conn.write(stranger.set_attitude_target_encode(0, 1, 1, 0b111, level_q(), 0, 0, 0, 0.5)
                                  .pack(stranger))
            assert _acked(client, 31020, NO_ACK_WAIT_S) is None
            assert not _armed(client)
            client.send_attitude(level_q(), 0.5)
            assert client.command(31021) == mavlink.MAV_RESULT_UNSUPPORTED
            assert client.arm() == mavlink.MAV_RESULT_ACCEPTED
            assert client.arm(False) == mavlink.MAV_RESULT_ACCEPTED
            # Reads stay open to everyone, as on PX4 (a ground station may watch).
            client.conn.write(stranger.param_request_read_encode(1, 1, b"MPC_THR_HOVER", -1).pack(stranger))
            assert client.recv("PARAM_VALUE", 5.0, lambda m: m.param_id == "MPC_THR_HOVER") is not None
        finally:
            client.close()
    link = json.loads(p.stats_path.read_text())["links"]["offboard"]
    assert link["rx_foreign_source"] == 5  # arm, 31020, three setpoints
    assert link["setpoints_accepted"] == 1


def _plant_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "plant", "--check", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


def test_plant_cli_refuses_bad_key_files_and_sources(tmp_path):
    missing = tmp_path / "missing.key"
    out = _plant_cli("--signing-key", str(missing))
    assert out.returncode == 2 and f"plant: {missing}: cannot read the signing key" in out.stderr
    short = tmp_path / "short.key"
    short.write_text("abcd")
    out = _plant_cli("--signing-key", str(short))
    assert out.returncode == 2 and "32 raw bytes or 64 hex characters" in out.stderr
    out = _plant_cli("--allow-source", "1-191")
    assert out.returncode == 2 and "expected SYS:COMP" in out.stderr
    out = _plant_cli("--allow-source", "1:0")
    assert out.returncode == 2 and "1..255" in out.stderr
    good = tmp_path / "good.key"
    signing.write_signing_key(good)
    assert _plant_cli("--signing-key", str(good), "--allow-source", "1:191").returncode == 0


def test_companion_run_refuses_a_bad_key_file_before_connecting(tmp_path):
    missing = tmp_path / "missing.key"
    out = subprocess.run([sys.executable, "-m", "mpcflight", "run", str(REPO / "missions" / "hover.yaml"),
                          "--url", "udpin:127.0.0.1:0", "--signing-key", str(missing), "--no-progress"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert f"companion: {missing}: cannot read the signing key" in out.stderr

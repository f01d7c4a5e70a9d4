"""MAVLink 2 signing, shared part: the key file format and the guarded parser both processes use.

Signed frames are checked against the MAVLink 2 signing spec directly (SHA-256 over secret + frame, first
48 bits), independently of pymavlink's signing code.
"""

from __future__ import annotations

import hashlib
import logging
import os
import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightcore import signing
from flightcore.signing import SigningKeyError, load_signing_key, parse_signing_key, write_signing_key

KEY = bytes(range(1, 33))
OTHER = bytes(range(101, 133))


# ---------------------------------------------------------------------------------------------- key files
def test_raw_and_hex_key_files(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    raw.chmod(0o600)
    assert load_signing_key(raw) == KEY
    hexed = tmp_path / "hex.key"
    hexed.write_text("  " + KEY.hex().upper() + "\n")
    hexed.chmod(0o600)
    assert load_signing_key(hexed) == KEY


def test_written_key_file_is_private_hex_and_reads_back(tmp_path):
    path = tmp_path / "new.key"
    key = write_signing_key(path)
    assert len(key) == 32 and key != bytes(32)
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert path.read_text().strip() == key.hex()
    assert load_signing_key(path) == key
    with pytest.raises(FileExistsError):  # never overwrites a key
        write_signing_key(path)
    assert write_signing_key(tmp_path / "given.key", KEY) == KEY


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"", "32 raw bytes or 64 hex characters, got 0 bytes"),
        (b"abc", "got 3 bytes"),
        (KEY + b"x", "got 33 bytes"),
        (b"g" * 64, "not hexadecimal"),
        (bytes(32), "all-zero key"),
        (b"00" * 32, "all-zero key"),
        ("é".encode() * 32, "not hexadecimal"),
    ],
)
def test_bad_key_files_name_the_file(tmp_path, content, match):
    path = tmp_path / "bad.key"
    path.write_bytes(content)
    with pytest.raises(SigningKeyError, match=match) as err:
        load_signing_key(path)
    assert str(path) in str(err.value)


def test_missing_directory_or_huge_key_file(tmp_path):
    with pytest.raises(SigningKeyError, match="cannot read the signing key"):
        load_signing_key(tmp_path / "nope.key")
    with pytest.raises(SigningKeyError, match="not a regular file"):
        load_signing_key(tmp_path)
    big = tmp_path / "big.key"
    big.write_bytes(b"0" * 10_000)
    with pytest.raises(SigningKeyError, match="too large"):
        load_signing_key(big)


def test_world_readable_key_file_warns(tmp_path, caplog):
    path = tmp_path / "open.key"
    path.write_text(KEY.hex())
    path.chmod(0o644)
    with caplog.at_level(logging.WARNING, logger="flightcore.signing"):
        assert load_signing_key(path) == KEY
    assert any("chmod 600" in r.getMessage() and "644" in r.getMessage() for r in caplog.records)
    caplog.clear()
    path.chmod(0o600)
    with caplog.at_level(logging.WARNING, logger="flightcore.signing"):
        load_signing_key(path)
    assert not caplog.records


def test_parse_signing_key_alone():
    assert parse_signing_key(KEY.hex().encode()) == KEY
    with pytest.raises(SigningKeyError, match="<key>"):
        parse_signing_key(b"short")


# --------------------------------------------------------------------------------------- guarded parser
def _signer(key: bytes, link_id: int = 0, timestamp: int | None = None) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    signing.enable_signing(mav, key, link_id=link_id, initial_timestamp=timestamp)
    return mav


def _receiver(reasons: list[str]) -> mavlink.MAVLink:
    mav = signing.guarded(mavlink.MAVLink)(None, srcSystem=1, srcComponent=1)
    mav.robust_parsing = True
    signing.enable_signing(mav, KEY, on_reject=reasons.append)
    return mav


def _frame(mav: mavlink.MAVLink, command: int = 31000) -> bytes:
    return mav.command_long_encode(1, 1, command, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)


def _accepted(rx: mavlink.MAVLink, frame: bytes) -> list[str]:
    return [m.get_type() for m in rx.parse_buffer(frame) or [] if m.get_type() != "BAD_DATA"]


def test_signed_frames_follow_the_spec():
    frame = _frame(_signer(KEY, link_id=7, timestamp=123_456_789))
    assert frame[0] == 0xFD and frame[2] & 0x01  # MAVLINK_IFLAG_SIGNED
    link_id, t_low, t_high = struct.unpack_from("<BIH", frame, len(frame) - 13)
    assert (link_id, t_low | t_high << 32) == (7, 123_456_789)
    assert frame[-6:] == hashlib.sha256(KEY + frame[:-6]).digest()[:6]


def test_guard_accepts_signed_and_names_each_refusal():
    reasons: list[str] = []
    rx = _receiver(reasons)
    good = _signer(KEY)
    assert _accepted(rx, _frame(good)) == ["COMMAND_LONG"]
    unsigned = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    assert _accepted(rx, _frame(unsigned)) == []
    assert _accepted(rx, _frame(_signer(OTHER, link_id=3))) == []
    replay = _frame(good)
    assert _accepted(rx, replay) == ["COMMAND_LONG"]
    assert _accepted(rx, replay) == []
    assert reasons == [signing.UNSIGNED, signing.BAD_SIGNATURE, signing.REPLAYED]


def test_a_forged_frame_cannot_poison_the_stream_clock():
    """pymavlink alone would store the forged frame's huge timestamp and then refuse every genuine frame."""
    reasons: list[str] = []
    rx = _receiver(reasons)
    good = _signer(KEY)
    assert _accepted(rx, _frame(good)) == ["COMMAND_LONG"]
    forged = bytearray(_frame(_signer(OTHER, link_id=good.signing.link_id, timestamp=2**47)))
    assert _accepted(rx, bytes(forged)) == []
    assert _accepted(rx, _frame(good)) == ["COMMAND_LONG"]  # the genuine stream goes on
    assert reasons == [signing.BAD_SIGNATURE]


def test_plain_pymavlink_is_poisoned_by_the_same_frame():
    """The weakness the guard exists for, shown on pymavlink's own parser (if pymavlink fixes it, drop the
    guard)."""
    rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rx.robust_parsing = True
    signing.enable_signing(rx, KEY)
    good = _signer(KEY)
    assert _accepted(rx, _frame(good)) == ["COMMAND_LONG"]
    assert _accepted(rx, _frame(_signer(OTHER, link_id=good.signing.link_id, timestamp=2**47))) == []
    assert _accepted(rx, _frame(good)) == []


def test_stale_new_stream_is_a_replay():
    reasons: list[str] = []
    rx = _receiver(reasons)
    old = _signer(KEY, timestamp=signing.signing_timestamp() - 2 * signing.NEW_STREAM_WINDOW)
    assert _accepted(rx, _frame(old)) == []
    assert reasons == [signing.REPLAYED]


def test_enable_signing_checks_its_arguments():
    mav = mavlink.MAVLink(None)
    with pytest.raises(SigningKeyError):
        signing.enable_signing(mav, b"short")
    with pytest.raises(ValueError, match="link_id"):
        signing.enable_signing(mav, KEY, link_id=256)

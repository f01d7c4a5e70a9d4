"""MAVLink 2 message signing shared by both processes: the key file, and pymavlink's signing made safe to use.

Key file: the 32-byte secret either as exactly 32 raw bytes or as 64 hex characters (surrounding whitespace
ignored), the form ``write_signing_key`` produces. The same file goes to the plant and the companion
(``--signing-key FILE``); it should be readable by its owner only, and loading it warns otherwise.

pymavlink checks signatures but leaves two things to its users, which :class:`SignatureGuard` adds:

* ``check_signature`` stores a stream's timestamp *before* it compares the signature, so one forged frame
  with a huge timestamp would make every genuine frame of that stream look replayed (a one-packet denial of
  service). The guard puts the old timestamp back when a check fails, as the C library does.
* a refused frame becomes ``BAD_DATA "Invalid signature"`` whatever the cause; the guard reports why
  (:data:`UNSIGNED`, :data:`BAD_SIGNATURE`, :data:`REPLAYED`) so that links can count each.
"""

from __future__ import annotations

import functools
import logging
import os
import secrets
import stat
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

KEY_BYTES = 32
_MAX_KEY_FILE_BYTES = 4096  # a key file is 32 or ~65 bytes; anything this big is the wrong file
SIGNING_EPOCH_UNIX_S = 1420070400  # MAVLink signing timestamps count from 2015-01-01 00:00 UTC
TIMESTAMP_UNITS_PER_S = 100_000  # in units of 10 microseconds
# A stream we have not heard yet is accepted if its timestamp is at most this far behind ours (pymavlink's
# and the C library's one minute).
NEW_STREAM_WINDOW = 60 * TIMESTAMP_UNITS_PER_S
SIGNATURE_REJECTED = "Invalid signature"  # pymavlink's BAD_DATA reason for a refused frame

UNSIGNED = "unsigned"
BAD_SIGNATURE = "bad_signature"
REPLAYED = "replayed"

_IFLAG_SIGNED = 0x01
_MAVLINK2_MAGIC = 0xFD
_SIGNATURE_TAIL = struct.Struct("<BIH")  # link id, timestamp low 32 bits, high 16 bits (then 6 signature bytes)


class SigningKeyError(ValueError):
    """A signing key file that cannot be used; the message names the file and what is wrong."""


def parse_signing_key(data: bytes, source: str = "<key>") -> bytes:
    """The 32-byte secret in a key file's contents (32 raw bytes, or 64 hex characters)."""
    if len(data) == KEY_BYTES:
        key = bytes(data)
    else:
        text = data.strip()
        if len(text) != 2 * KEY_BYTES:
            raise SigningKeyError(
                f"{source}: a signing key file holds 32 raw bytes or 64 hex characters, got {len(data)} bytes"
            )
        try:
            key = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            raise SigningKeyError(f"{source}: 64 characters but not hexadecimal (0-9, a-f)") from None
    if key == bytes(KEY_BYTES):
        raise SigningKeyError(f"{source}: an all-zero key switches MAVLink signing off; generate a real one")
    return key


def key_file_warning(path: str | Path) -> str | None:
    """Why the key file's permissions are too open (group or others may read it), or None."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    if mode & 0o077:
        return f"{path}: signing key is accessible by group or others (mode {stat.S_IMODE(mode):03o}); chmod 600 it"
    return None


def load_signing_key(path: str | Path) -> bytes:
    """Read a key file; SigningKeyError with the file name on any problem, a logged warning if it is readable
    by others."""
    p = Path(path)
    try:
        st = os.stat(p)
    except OSError as exc:
        raise SigningKeyError(f"{p}: cannot read the signing key: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):  # a FIFO or a device would block or never end
        raise SigningKeyError(f"{p}: not a regular file")
    try:
        with open(p, "rb") as fh:
            data = fh.read(_MAX_KEY_FILE_BYTES + 1)
    except OSError as exc:
        raise SigningKeyError(f"{p}: cannot read the signing key: {exc.strerror or exc}") from None
    if len(data) > _MAX_KEY_FILE_BYTES:
        raise SigningKeyError(f"{p}: too large for a signing key file (more than {_MAX_KEY_FILE_BYTES} bytes)")
    key = parse_signing_key(data, str(p))
    warning = key_file_warning(p)
    if warning:
        log.warning("%s", warning)
    return key


def write_signing_key(path: str | Path, key: bytes | None = None) -> bytes:
    """Create a key file (64 hex characters, mode 600) with ``key`` or a fresh random one; never overwrites."""
    key = secrets.token_bytes(KEY_BYTES) if key is None else parse_signing_key(key, "key")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(key.hex() + "\n")
    return key


def signing_timestamp(unix_s: float | None = None) -> int:
    """MAVLink signing time for a wall-clock instant (now by default): 10 µs units since 2015."""
    now = time.time() if unix_s is None else unix_s
    return int(max(now - SIGNING_EPOCH_UNIX_S, 0.0) * TIMESTAMP_UNITS_PER_S)


def frame_is_signed(msgbuf: bytes | bytearray) -> bool:
    return len(msgbuf) > 2 and msgbuf[0] == _MAVLINK2_MAGIC and bool(msgbuf[2] & _IFLAG_SIGNED)


class SignatureGuard:
    """Mix in before a pymavlink dialect's ``MAVLink`` class (see :func:`guarded`)."""

    signing: Any  # pymavlink's MAVLinkSigning, set by the MAVLink class
    on_signature_reject: Callable[[str], None] | None = None

    def _rejected(self, reason: str) -> None:
        if self.on_signature_reject is not None:
            self.on_signature_reject(reason)

    def check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        link_id, t_low, t_high = _SIGNATURE_TAIL.unpack_from(msgbuf, len(msgbuf) - 13)
        timestamp = t_low | t_high << 32
        stream = (link_id, src_system, src_component)
        streams = self.signing.stream_timestamps
        last = streams.get(stream)
        if (last is not None and timestamp <= last) or (
            last is None and timestamp + NEW_STREAM_WINDOW < self.signing.timestamp
        ):
            self._rejected(REPLAYED)
            return False
        ok = super().check_signature(msgbuf, src_system, src_component)  # type: ignore[misc]
        if not ok:  # only a frame that verifies may move the stream's clock
            if last is None:
                streams.pop(stream, None)
            else:
                streams[stream] = last
            self._rejected(BAD_SIGNATURE)
        return ok

    def decode(self, msgbuf: bytearray) -> Any:
        try:
            return super().decode(msgbuf)  # type: ignore[misc]
        except Exception as exc:
            if (
                getattr(exc, "message", None) == SIGNATURE_REJECTED
                and self.signing.secret_key is not None
                and not frame_is_signed(msgbuf)
            ):
                self._rejected(UNSIGNED)
            raise


@functools.cache
def guarded(mavlink_cls: type) -> type:
    """``mavlink_cls`` (a dialect's ``MAVLink``) with :class:`SignatureGuard` in front, made once per class."""
    return type(f"Guarded{mavlink_cls.__name__}", (SignatureGuard, mavlink_cls), {})


def enable_signing(
    mav: Any,
    key: bytes,
    *,
    link_id: int = 0,
    on_reject: Callable[[str], None] | None = None,
    initial_timestamp: int | None = None,
) -> None:
    """Sign everything ``mav`` sends and accept only frames signed with ``key`` (no unsigned exceptions),
    as pymavlink's ``mavfile.setup_signing`` does for a connection. ``on_reject(reason)`` hears each refusal
    when ``mav`` is a :func:`guarded` class."""
    if not isinstance(key, bytes) or len(key) != KEY_BYTES:
        raise SigningKeyError(f"signing key must be {KEY_BYTES} bytes")
    if not 0 <= link_id <= 255:
        raise ValueError(f"link_id must be 0..255, got {link_id}")
    signing = mav.signing
    signing.secret_key = key
    signing.sign_outgoing = True
    signing.allow_unsigned_callback = None
    signing.link_id = link_id
    signing.timestamp = signing_timestamp() if initial_timestamp is None else int(initial_timestamp)
    if isinstance(mav, SignatureGuard):
        mav.on_signature_reject = on_reject

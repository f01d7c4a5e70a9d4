"""What the fuzz suite (tests/test_fuzz_*.py) shares: its example budget, and MAVLink frame building.

CI runs a fixed budget (each test's ``max_examples``, together over 10,000 cases); ``HYPOTHESIS_PROFILE=long``
multiplies every budget by ``LONG_FACTOR`` for the longer run reported in the closing note. Hypothesis'
global profile (tests/conftest.py) only drops the per-example deadline, for every property test.

Frames are packed here by hand from the MAVLink 2 wire format (header, payload, X.25 CRC with the
message's CRC_EXTRA), not with the code under test, so any payload bytes can be framed correctly.
"""

from __future__ import annotations

import copy
import os
import struct

from hypothesis import HealthCheck, Phase, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
LONG_FACTOR = 10
SCALE = LONG_FACTOR if PROFILE == "long" else 1
# No per-example deadline: how long an example takes depends on what else the machine runs (a loaded two-core
# laptop or CI runner took 12.5 s for one that takes 0.3 s alone). A hang is pytest-timeout's to catch, and the
# speed of the parsers is measured by benchmarks, not here.
DEADLINE = None


def fuzz_settings(max_examples: int, **overrides: object) -> settings:
    """Settings for one fuzz test: ``max_examples`` in CI, LONG_FACTOR times that with the long profile."""
    return settings(
        max_examples=max_examples * SCALE,
        deadline=DEADLINE,
        phases=[Phase.explicit, Phase.reuse, Phase.generate, Phase.shrink],  # "explain" costs minutes
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
        **overrides,
    )


# ------------------------------------------------------------------------------------------ MAVLink frames
MAGIC_V2 = 0xFD
KNOWN_IDS = sorted(mavlink.mavlink_map)


def x25(data: bytes) -> int:
    """CRC-16/MCRF4XX as MAVLink uses it (written from the spec, independent of pymavlink)."""
    crc = 0xFFFF
    for byte in data:
        tmp = byte ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def frame_v2(msg_id: int, payload: bytes, *, seq: int = 0, sysid: int = 1, compid: int = 191,
             crc_extra: int | None = None) -> bytes:
    """An unsigned MAVLink 2 frame with a correct CRC for any payload (up to 255 bytes)."""
    if crc_extra is None:
        crc_extra = mavlink.mavlink_map[msg_id].crc_extra if msg_id in mavlink.mavlink_map else 0
    header = struct.pack("<BBBBBBB", MAGIC_V2, len(payload), 0, 0, seq & 0xFF, sysid, compid)
    header += struct.pack("<I", msg_id)[:3]
    body = header + payload
    return body + struct.pack("<H", x25(body[1:] + bytes([crc_extra])))


def payload_size(msg_id: int) -> int:
    return mavlink.mavlink_map[msg_id].unpacker.size


@st.composite
def framed_payloads(draw: st.DrawFn, ids: list[int] | None = None) -> bytes:
    """A correctly framed message of a known id whose payload is arbitrary bytes: every field can be NaN,
    infinite, huge or out of its enum; MAVLink 2 lets the payload be shorter than the message (zero tail)."""
    msg_id = draw(st.sampled_from(ids or KNOWN_IDS))
    size = payload_size(msg_id)
    payload = draw(st.binary(min_size=0, max_size=min(size, 255)))
    sysid = draw(st.integers(0, 255))
    compid = draw(st.integers(0, 255))
    return frame_v2(msg_id, payload, seq=draw(st.integers(0, 255)), sysid=sysid, compid=compid)


ABSURD_FLOATS = st.one_of(
    st.sampled_from([0.0, -0.0, 1.0, -1.0, 0.5, 1.0 + 1e-3, -1e-6, float("nan"), float("inf"), float("-inf"),
                     3.4e38, -3.4e38, 1e-45, 1e30, 65535.0, 2.0**31, -(2.0**31), 2.0**32]),
    st.floats(width=32, allow_nan=True, allow_infinity=True),
    st.floats(-10.0, 10.0, width=32),
)


@st.composite
def mutated(draw: st.DrawFn, data: bytes) -> bytes:
    """``data`` with a few edits: bit flips, byte overwrites, a cut, a duplicated or deleted span, inserts."""
    buf = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "byte", "truncate", "delete", "duplicate", "insert"]))
        if not buf:
            buf += draw(st.binary(min_size=1, max_size=8))
            continue
        i = draw(st.integers(0, len(buf) - 1))
        if kind == "flip":
            buf[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == "byte":
            buf[i] = draw(st.integers(0, 255))
        elif kind == "truncate":
            del buf[i:]
        elif kind == "delete":
            del buf[i : i + draw(st.integers(1, 16))]
        elif kind == "duplicate":
            j = min(len(buf), i + draw(st.integers(1, 64)))
            buf[j:j] = buf[i:j]
        else:
            buf[i:i] = draw(st.binary(min_size=1, max_size=16))
    return bytes(buf)


# ------------------------------------------------------------------------------- documents (YAML files)
NASTY_VALUES: list[object] = [
    None, True, False, 0, -1, 1, 2**31, 2**63, -(2**63), 10**30, 1e308, -1e308, 1e-320, float("nan"),
    float("inf"), float("-inf"), 0.0, -0.0, "", "x", "nan", "1e3", "default_quad", "../../etc/passwd", "/dev/null",
    "/", ".", "\x00", "é" * 3, [], {}, [1, 2], [[1, 2, 3]], {"a": 1}, [None], [float("nan")] * 3, [1e308] * 3,
]
NASTY_TOKENS = [".nan", ".inf", "-.inf", "1e400", "-1e400", "1e308", "0", "-1", "~", "null", "true", "[]", "{}",
                "'x'", "0x7fffffffffffffff", "1_000", "!!binary AAAA", "&a 1", "*a", "? x", "- 1", ":", "'", '"',
                "{", "[", "\t", "%YAML 1.1", "---", "...", "!!python/object:os.system 'true'"]


def tree_paths(node: object, prefix: tuple = ()) -> list[tuple]:
    """Every path (keys and indexes) from the root of a YAML-like tree, the root's () first."""
    out = [prefix]
    if isinstance(node, dict):
        for key, value in node.items():
            out += tree_paths(value, (*prefix, key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            out += tree_paths(value, (*prefix, i))
    return out


def _get(node: object, path: tuple) -> object:
    for key in path:
        node = node[key]  # type: ignore[index]
    return node


nasty = st.sampled_from(NASTY_VALUES).map(copy.deepcopy)  # a copy: later edits must not change the list


@st.composite
def mutated_tree(draw: st.DrawFn, doc: object) -> object:
    """A deep copy of a parsed YAML document with a few structural edits: a value replaced by something
    nasty (wrong type, NaN, huge, path-like), scaled or negated, a key deleted or added, a list grown."""
    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, 3))):
        paths = tree_paths(doc)
        path = draw(st.sampled_from(paths))
        kind = draw(st.sampled_from(["replace", "replace", "scale", "delete", "add", "grow", "wrap"]))
        if not path:
            if kind in ("replace", "wrap"):
                doc = draw(nasty) if kind == "replace" else [doc]
            continue
        parent, key = _get(doc, path[:-1]), path[-1]
        value = parent[key]  # type: ignore[index]
        if kind == "replace":
            parent[key] = draw(st.one_of(nasty, st.floats(), st.integers(), st.text(max_size=20)))  # type: ignore[index]
        elif kind == "scale" and isinstance(value, int | float) and not isinstance(value, bool):
            parent[key] = value * draw(st.sampled_from([-1, 0, 1e-9, 1e3, 1e9, 1e30, 1e300]))  # type: ignore[index]
        elif kind == "delete":
            del parent[key]  # type: ignore[attr-defined]
        elif kind == "add" and isinstance(parent, dict):
            parent[draw(st.sampled_from(["x", "extra", "name", "type", "0", "duration_s"]))] = draw(nasty)
        elif kind == "grow" and isinstance(value, list) and value:
            parent[key] = value * draw(st.integers(2, 60))  # type: ignore[index]
        elif kind == "wrap":
            parent[key] = [value]  # type: ignore[index]
    return doc


@st.composite
def mutated_text(draw: st.DrawFn, text: str) -> str:
    """YAML text with line and token edits: lines deleted, duplicated, swapped or re-indented, a scalar
    replaced by a nasty token, or raw byte-level damage decoded back to text."""
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        if not lines:
            lines = [draw(st.sampled_from(NASTY_TOKENS))]
            continue
        i = draw(st.integers(0, len(lines) - 1))
        kind = draw(st.sampled_from(["delete", "duplicate", "swap", "indent", "token", "token", "bytes"]))
        if kind == "delete":
            del lines[i]
        elif kind == "duplicate":
            lines.insert(i, lines[i])
        elif kind == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        elif kind == "indent":
            lines[i] = " " * draw(st.integers(0, 6)) + lines[i].lstrip()
        elif kind == "token":
            line = lines[i]
            cut = line.find(":")
            token = draw(st.sampled_from(NASTY_TOKENS))
            lines[i] = f"{line[: cut + 1]} {token}" if cut >= 0 else token
        else:
            raw = draw(mutated(lines[i].encode()))
            lines[i] = raw.decode("utf-8", "replace")
    return "\n".join(lines) + "\n"

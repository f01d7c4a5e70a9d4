"""Fuzzing run logs as ``analyze`` and ``fly`` receive them: MCAP files written by our own writer (zstd and
uncompressed chunks, JSON and Foxglove protobuf channels, a merged log), then truncated, bit-flipped, overwritten
with random chunks, spliced; and well-formed files whose messages are arbitrary JSON. ``inspect``,
``read_messages``, ``merge_logs`` and ``summarize`` either work or raise LogError with the file's name."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import event, given
from hypothesis import strategies as st
from mcap.writer import CompressionType, Writer

from flightcore.runlog import RunLog, infer_schema
from mpcflight.analysis.summary import (
    CONTROL_TOPIC,
    ESTIMATE_TOPIC,
    REFERENCE_TOPIC,
    TRUTH_TOPIC,
    FlightSummary,
    summarize,
)
from mpcflight.logread import LogError, inspect, merge_logs, read_messages
from tests.fuzz_support import fuzz_settings, mutated, mutated_tree

PHASES = ("start_hold", "track", "end_hold")
EXAMPLES = {
    TRUTH_TOPIC: {"t_s": 0.0, "pos_ned_m": [0.0, 0.0, -1.0]},
    REFERENCE_TOPIC: {"t_s": 0.0, "pos_enu_m": [0.0, 0.0, 1.0], "vel_enu_mps": [0.0, 0.0, 0.0], "phase": "track"},
    CONTROL_TOPIC: {"t_s": 0.0, "solve_time_s": 0.002, "deadline_miss": False, "controller": "lmpc",
                    "fallback_level": 0, "fallback_reason": ""},
    ESTIMATE_TOPIC: {"t_s": 0.0, "pos_enu_m": [0.0, 0.0, 1.0]},
    "/plant/events": {"t_s": 0.0, "kind": "mode", "message": "Offboard"},
}


def _write_flight(path, compression: CompressionType, chunk_size: int, protobuf: bool) -> None:
    """A small flight with what summarize reads (truth, reference, control, estimate, events)."""
    with RunLog(path, profile="mpcflight", metadata={"run": {"seed": "1"}}, chunk_size=chunk_size,
                compression=compression) as log:
        for topic, example in EXAMPLES.items():
            log.register(topic, infer_schema(topic.strip("/").replace("/", "_"), example))
        if protobuf:
            from flightcore.foxglove import FoxgloveCodec, log_line
            from foxglove import messages as fm

            log.register("/plant/log", FoxgloveCodec(fm.Log))
        log.attach("mission.yaml", b"name: fuzz\n", "application/yaml")
        for k in range(60):
            t = k * 0.05
            t_ns = round(t * 1e9)
            z = 1.0 + 0.01 * math.sin(t)
            log.log(TRUTH_TOPIC, t_ns, {"t_s": t, "pos_ned_m": [0.001 * k, 0.0, -z]})
            log.log(REFERENCE_TOPIC, t_ns, {"t_s": t, "pos_enu_m": [0.0, 0.001 * k, 1.0],
                                            "vel_enu_mps": [0.0, 0.02, 0.0], "phase": PHASES[k * 3 // 60]})
            log.log(CONTROL_TOPIC, t_ns, {"t_s": t, "solve_time_s": 0.001 + 1e-5 * k, "deadline_miss": k == 7,
                                          "controller": "lmpc", "fallback_level": int(k == 9),
                                          "fallback_reason": "fuzz" if k == 9 else ""})
            log.log(ESTIMATE_TOPIC, t_ns, {"t_s": t, "pos_enu_m": [0.0, 0.0, z]})
            if k % 20 == 0:
                log.log("/plant/events", t_ns, {"t_s": t, "kind": "mode", "message": f"step {k}"})
                if protobuf:
                    log.log("/plant/log", t_ns, log_line(t_ns, "plant.mode", f"step {k}"))


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    """The seed logs' bytes: zstd chunks, uncompressed small chunks, a merge of two parts."""
    d = tmp_path_factory.mktemp("fuzz_log_seeds")
    try:
        import foxglove  # noqa: F401

        protobuf = True
    except ImportError:
        protobuf = False
    _write_flight(d / "zstd.mcap", CompressionType.ZSTD, 4096, protobuf)
    _write_flight(d / "plain.mcap", CompressionType.NONE, 2048, False)
    _write_flight(d / "other.mcap", CompressionType.ZSTD, 1 << 20, False)
    merge_logs([d / "zstd.mcap", d / "other.mcap"], d / "merged.mcap")
    out = {name: (d / f"{name}.mcap").read_bytes() for name in ("zstd", "plain", "merged")}
    for data in out.values():  # the seeds themselves are good
        assert len(data) > 0
    assert isinstance(summarize(d / "merged.mcap"), FlightSummary)
    return out


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz_logs")


@st.composite
def damaged(draw: st.DrawFn, data: bytes) -> bytes:
    """Cut anywhere, flip bits, overwrite a random run, or splice two places of the file."""
    kind = draw(st.sampled_from(["truncate", "flips", "chunk", "splice", "edits"]))
    buf = bytearray(data)
    if kind == "truncate":
        return bytes(buf[: draw(st.integers(0, len(buf)))])
    if kind == "flips":
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(buf) - 1))
            buf[i] ^= 1 << draw(st.integers(0, 7))
        return bytes(buf)
    if kind == "chunk":
        i = draw(st.integers(0, len(buf) - 1))
        junk = draw(st.binary(min_size=1, max_size=64))
        buf[i : i + len(junk)] = junk
        return bytes(buf)
    if kind == "splice":
        i, j = sorted(draw(st.lists(st.integers(0, len(buf)), min_size=2, max_size=2)))
        return bytes(buf[:i] + buf[j:] + buf[i:j])
    return draw(mutated(bytes(buf)))


def _contract(label: str, fn, source: str) -> object | None:
    try:
        out = fn()
    except LogError as exc:
        assert str(exc).strip(), "empty LogError"
        assert source in str(exc) or str(exc).startswith("merge_logs"), str(exc)
        event(f"{label}: LogError")
        return None
    event(f"{label}: ok")
    return out


@fuzz_settings(500)
@given(data=st.data(), name=st.sampled_from(["zstd", "plain", "merged"]))
def test_damaged_logs_read_or_fail_with_log_error(data, name, seeds, scratch):
    raw = data.draw(damaged(seeds[name]))
    path = scratch / "damaged.mcap"
    path.write_bytes(raw)
    info = _contract("inspect", lambda: inspect(path), str(path))
    messages = _contract("read_messages", lambda: list(read_messages(path)), str(path))
    if info is not None and messages is not None:
        assert all(isinstance(m.data, dict) for m in messages)
    merged = scratch / "merged_out.mcap"
    if _contract("merge_logs", lambda: merge_logs([path, scratch / "missing.mcap"], merged), str(path)) is not None:
        # whatever survived the merge reads back as a finished log
        assert inspect(merged).complete
    summary = _contract("summarize", lambda: summarize(path), str(path))
    if summary is not None:
        assert isinstance(summary, FlightSummary)


# ------------------------------------------------------------------ well-formed files, arbitrary content
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=8,
)
TOPICS = [TRUTH_TOPIC, REFERENCE_TOPIC, CONTROL_TOPIC, ESTIMATE_TOPIC, "/plant/events", "/companion/events"]
EXAMPLES = {**EXAMPLES, "/companion/events": EXAMPLES["/plant/events"]}


@st.composite
def records(draw: st.DrawFn, mixed: bool) -> tuple[str, int, bytes]:
    """A message on a summary topic: a real one with a few fields damaged (JSON allows NaN), or (``mixed``)
    now and then any JSON value or any bytes."""
    topic = draw(st.sampled_from(TOPICS))
    t_ns = draw(st.one_of(st.integers(0, 10**10), st.integers(0, 2**64 - 1)))
    kind = draw(st.sampled_from(["damaged", "damaged", "damaged", "json", "bytes"] if mixed else ["damaged"]))
    if kind == "damaged":
        payload = json.dumps(draw(mutated_tree(EXAMPLES[topic]))).encode()
    elif kind == "json":
        payload = json.dumps(draw(json_values)).encode()
    else:
        payload = draw(st.binary(max_size=40))
    return topic, t_ns, payload


@fuzz_settings(300)
@given(messages=st.booleans().flatmap(lambda mixed: st.lists(records(mixed), max_size=30)),
       encoding=st.sampled_from(["json"] * 6 + ["protobuf", "cbor", ""]))
def test_arbitrary_messages_in_a_wellformed_log(messages, encoding, scratch):
    path = scratch / "content.mcap"
    with open(path, "wb") as fh:
        writer = Writer(fh, compression=CompressionType.NONE)
        writer.start(profile="", library="fuzz")
        schema = writer.register_schema("fuzz", "jsonschema", b"{}")
        channels = {t: writer.register_channel(t, encoding, schema) for t in TOPICS}
        for topic, t_ns, payload in messages:
            writer.add_message(channels[topic], t_ns, payload, t_ns)
        writer.finish()
    _contract("read_messages", lambda: list(read_messages(path)), str(path))
    summary = _contract("summarize", lambda: summarize(path), str(path))
    if summary is not None:
        assert math.isfinite(summary.duration_s)


@pytest.mark.parametrize("bad", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_json_numbers_are_skipped_and_counted(bad, scratch):
    """JSON (as Python writes it) allows NaN and Infinity: such a sample is skipped and counted, not a crash
    (found by the fuzz test above in CI)."""
    path = scratch / "non_finite.mcap"
    with open(path, "wb") as fh:
        writer = Writer(fh, compression=CompressionType.NONE)
        writer.start(profile="", library="fuzz")
        schema = writer.register_schema("fuzz", "jsonschema", b"{}")
        truth = writer.register_channel(TRUTH_TOPIC, "json", schema)
        ref = writer.register_channel(REFERENCE_TOPIC, "json", schema)
        for k in range(4):
            t_ns = k * 50_000_000
            x = bad if k == 1 else "0.0"
            writer.add_message(truth, t_ns, f'{{"t_s": {k * 0.05}, "pos_ned_m": [0.0, 0.0, -1.0]}}'.encode(), t_ns)
            writer.add_message(ref, t_ns, (f'{{"t_s": {k * 0.05}, "pos_enu_m": [{x}, 0.0, 1.0], '
                                           f'"vel_enu_mps": [0.0, 0.0, 0.0], "phase": "track"}}').encode(), t_ns)
        writer.finish()
    summary = summarize(path)
    assert summary.track is not None and summary.track.count == 3
    assert any("1 samples with null or non-finite values skipped" in w for w in summary.warnings)

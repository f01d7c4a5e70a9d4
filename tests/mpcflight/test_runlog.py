"""Run log (MCAP) writing, reading, inspecting and merging, including killed writers and damaged files."""

from __future__ import annotations

import io
import json
import math
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from flightcore.runlog import (
    JsonCodec,
    MavlinkJsonCodec,
    McapWriter,
    RunLog,
    install_signal_handlers,
    mavlink_payload,
    mavlink_schema,
    to_json_bytes,
)
from mpcflight import logread
from mpcflight.logread import LogError, inspect, merge_logs, read_messages, register_decoder

REPO = Path(__file__).resolve().parents[2]


def _mcap_reader_messages(path: Path) -> list[tuple[str, str, str, int, int, dict]]:
    """Independent read-back with the mcap library's own (summary-based) reader."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        return [
            (
                ch.topic,
                sc.name,
                sc.encoding + "/" + ch.message_encoding,
                m.log_time,
                m.publish_time,
                json.loads(m.data),
            )
            for sc, ch, m in reader.iter_messages(log_time_order=False)
        ]


def _run_child(code: str, *args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def test_round_trip_of_typed_payloads(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    schema = {"title": "Truth", "type": "object", "properties": {"pos_ned_m": {"type": "array"}}}
    with RunLog(path) as log:
        log.register("/truth", schema)
        log.log(
            "/truth",
            1_500_000_000,
            {
                "pos_ned_m": np.array([1.0, -2.5, np.nan]),
                "count": np.int64(7),
                "gain": np.float32(0.5),
                "flag": np.bool_(True),
                "nested": {"inf": [1, np.inf, -np.inf], "matrix": np.eye(2)},
                "name": "hover",
                "none": None,
            },
        )
        log.log("/free", 2_000_000_000, {"x": 1.25, "ok": False, "v": (1, 2)})

    expected_truth = {
        "pos_ned_m": [1.0, -2.5, None],
        "count": 7,
        "gain": 0.5,
        "flag": True,
        "nested": {"inf": [1, None, None], "matrix": [[1.0, 0.0], [0.0, 1.0]]},
        "name": "hover",
        "none": None,
    }
    expected_free = {"x": 1.25, "ok": False, "v": [1, 2]}
    messages = list(read_messages(path))
    assert [(m.topic, m.log_time_ns, m.schema_name) for m in messages] == [
        ("/truth", 1_500_000_000, "Truth"),
        ("/free", 2_000_000_000, "/free"),
    ]
    assert messages[0].data == expected_truth
    assert messages[1].data == expected_free
    # the library's own reader agrees: JSON Schema + JSON, log_time == publish_time
    assert _mcap_reader_messages(path) == [
        ("/truth", "Truth", "jsonschema/json", 1_500_000_000, 1_500_000_000, expected_truth),
        ("/free", "/free", "jsonschema/json", 2_000_000_000, 2_000_000_000, expected_free),
    ]


def test_inferred_schema_describes_the_first_message(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with RunLog(path) as log:
        log.log(
            "/est", 0, {"t_s": 0, "pos_enu_m": np.zeros(3), "phase": "track", "ok": True, "d": {"f": 1.0}}
        )
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    (schema,) = summary.schemas.values()
    body = json.loads(schema.data)
    assert schema.name == "/est" and body["title"] == "/est"
    props = body["properties"]
    assert props["t_s"] == {"type": "number"}
    assert props["pos_enu_m"] == {"type": "array", "items": {"type": "number"}}
    assert props["phase"] == {"type": "string"} and props["ok"] == {"type": "boolean"}
    assert props["d"] == {"type": "object", "properties": {"f": {"type": "number"}}}


def test_metadata_attachments_and_inspect(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with RunLog(path, profile="mpcflight", metadata={"run": {"seed": "42", "mode": "lockstep"}}) as log:
        log.add_metadata("vehicle", {"mass_kg": 1.55, "name": "quad"})
        log.attach("mission.yaml", b"name: hover\n", "application/yaml", t_ns=5)
        for i in range(30):
            log.log("/a", 1_000_000_000 + i * 10_000_000, {"i": i})
        log.log("/b", 3_000_000_000, {"k": "x"})
    info = inspect(path)
    assert info.complete and info.truncated_at_byte is None and info.bytes_lost == 0
    assert info.profile == "mpcflight"
    assert info.metadata == {
        "run": {"seed": "42", "mode": "lockstep"},
        "vehicle": {"mass_kg": "1.55", "name": "quad"},
    }
    assert info.attachments == ["mission.yaml"]
    assert {t: i.message_count for t, i in info.topics.items()} == {"/a": 30, "/b": 1}
    assert info.message_count == 31
    assert (info.start_ns, info.end_ns) == (1_000_000_000, 3_000_000_000)
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert [(a.name, a.media_type, a.data, a.log_time) for a in reader.iter_attachments()] == [
            ("mission.yaml", "application/yaml", b"name: hover\n", 5)
        ]


def test_bad_input_is_named(tmp_path: Path) -> None:
    with RunLog(tmp_path / "run.mcap") as log:
        with pytest.raises(ValueError, match="title"):
            log.register("/x", {"type": "object"})
        log.register("/x", {"title": "X"})
        log.register("/x", {"title": "X"})  # same again is fine
        with pytest.raises(ValueError, match="already registered"):
            log.register("/x", {"title": "Other"})
        with pytest.raises(TypeError, match=r"'/y'.*field 'outer\.inner\[1\]'.*object"):
            log.log("/y", 0, {"outer": {"inner": [1.0, object()]}})
        with pytest.raises(TypeError, match="t_ns"):
            log.log("/x", 1.5, {"a": 1})  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="t_ns"):
            log.log("/x", -1, {"a": 1})
        with pytest.raises(TypeError, match=r"'vehicle'.*'mass'"):
            log.add_metadata("vehicle", {"mass": [1.0]})  # type: ignore[dict-item]
        with pytest.raises(TypeError, match="must be a dict"):
            log.log("/z", 0, [1, 2])  # type: ignore[arg-type]
        with pytest.raises(TypeError, match="'/x': message must be a dict"):
            log.log("/x", 0, [1, 2])  # type: ignore[arg-type]
        log.log("/x", 10, {"a": 1})
    assert [m.data for m in read_messages(tmp_path / "run.mcap")] == [{"a": 1}]


class _TextCodec:
    """Stand-in for a later protobuf/Foxglove codec: another schema and message encoding."""

    schema_name = "Line"
    schema_encoding = "text-schema"
    schema_data = b"one utf-8 line"
    message_encoding = "x-text"

    def encode(self, msg: object) -> bytes:
        return str(msg).encode()


def test_other_encodings_plug_in_on_both_sides(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(logread, "_DECODERS", dict(logread._DECODERS))  # keep the registration local
    path = tmp_path / "run.mcap"
    with RunLog(path) as log:
        log.register("/line", _TextCodec())
        log.log("/line", 5, "hello")  # type: ignore[arg-type]
        log.log("/json", 6, {"a": 1})
    with pytest.raises(LogError, match=r"'x-text'.*register_decoder"):
        list(read_messages(path))
    assert [m.data for m in read_messages(path, {"/json"})] == [{"a": 1}]  # other topics still read
    register_decoder("x-text", lambda data: {"text": data.decode()})
    assert [(m.topic, m.schema_name, m.data) for m in read_messages(path)] == [
        ("/line", "Line", {"text": "hello"}),
        ("/json", "/json", {"a": 1}),
    ]
    info = inspect(path)
    assert (info.topics["/line"].schema_encoding, info.topics["/line"].message_encoding) == (
        "text-schema",
        "x-text",
    )


def test_close_is_idempotent_and_later_writes_are_dropped(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    log = RunLog(path)
    log.log("/a", 1, {"i": 1})
    log.close()
    log.close()
    log.log("/a", 2, {"i": 2})
    assert log.closed and log.dropped_after_close == 1
    assert [m.data["i"] for m in read_messages(path)] == [1]
    assert inspect(path).complete


def test_periodic_flush_makes_an_open_log_readable(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    log = RunLog(path, flush_interval_s=0.1)
    try:
        for i in range(10):
            log.log("/a", i, {"i": i})
        deadline = time.monotonic() + 10.0
        seen: list[int] = []
        while time.monotonic() < deadline and len(seen) < 10:
            time.sleep(0.05)
            seen = [m.data["i"] for m in read_messages(path)]
        assert seen == list(range(10))
        info = inspect(path)
        assert not info.complete and info.truncated_at_byte == info.size_bytes
    finally:
        log.close()
    assert inspect(path).complete


_WRITER_LOOP = """
    import sys, time
    from pathlib import Path
    from flightcore.runlog import RunLog, install_signal_handlers
    log = RunLog(Path(sys.argv[1]), flush_interval_s=1.0)
    if sys.argv[2] == "handlers":
        install_signal_handlers(log)
    print("ready", flush=True)
    i = 0
    t0 = time.monotonic()
    while sys.argv[2] != "exit" or i < 50:
        log.log("/tick", i * 10_000_000, {"i": i, "wall_s": time.time(), "payload": [float(i)] * 8})
        i += 1
        time.sleep(max(0.0, t0 + i * 0.01 - time.monotonic()))  # 100 Hz
"""


def test_sigkilled_writer_loses_at_most_about_a_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    child = _run_child(_WRITER_LOOP, str(path), "plain")
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        time.sleep(2.5)
        t_kill = time.time()
        child.send_signal(signal.SIGKILL)
        assert child.wait(timeout=10) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    info = inspect(path)
    assert not info.complete
    assert info.truncated_at_byte is not None
    messages = list(read_messages(path))
    assert [m.data["i"] for m in messages] == list(range(len(messages)))  # a clean prefix
    assert t_kill - messages[-1].data["wall_s"] < 1.5  # flush interval 1 s, plus scheduling slack
    assert info.topics["/tick"].message_count == len(messages)


def test_sigterm_with_handlers_finishes_the_file(tmp_path: Path) -> None:
    path = tmp_path / "terminated.mcap"
    child = _run_child(_WRITER_LOOP, str(path), "handlers")
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        time.sleep(0.5)
        child.send_signal(signal.SIGTERM)
        assert child.wait(timeout=10) == 128 + signal.SIGTERM
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    info = inspect(path)
    assert info.complete
    assert info.message_count == len(list(read_messages(path))) > 0


def test_normal_exit_without_close_finishes_the_file(tmp_path: Path) -> None:
    path = tmp_path / "exited.mcap"
    child = _run_child(_WRITER_LOOP, str(path), "exit")
    _, err = child.communicate(timeout=30)
    assert child.returncode == 0, err
    info = inspect(path)
    assert info.complete and info.message_count == 50


def test_install_signal_handlers_needs_a_log() -> None:
    with pytest.raises(ValueError):
        install_signal_handlers()


def _write_with(writer_class: type, compression: CompressionType, chunk_size: int) -> bytes:
    """A file with out-of-order times, empty and memoryview data, several chunks, metadata, an attachment."""
    rng = random.Random(3)
    out = io.BytesIO()
    writer = writer_class(out, chunk_size=chunk_size, compression=compression)
    writer.start(profile="test", library="test/1")
    schema = writer.register_schema("S", "jsonschema", b'{"type":"object"}')
    channels = [writer.register_channel(f"/t{i}", "json", schema) for i in range(3)]
    for k in range(2000):
        data = json.dumps({"k": k, "v": rng.random()}).encode() if k % 97 else b""
        t = 1_000_000 * k + rng.randrange(-3_000_000, 3_000_000) + 5_000_000
        ch = channels[rng.randrange(3)]
        writer.add_message(ch, t, memoryview(data) if k % 5 == 0 else data, t + 7, sequence=k)
        if k == 1000:
            writer.add_metadata("mid", {"k": str(k)})
            writer.add_attachment(1, t, "a.txt", "text/plain", b"attached")
    writer.finish()
    return out.getvalue()


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
@pytest.mark.parametrize("chunk_size", [1, 4096, 1 << 20])
def test_lean_writer_writes_the_libraries_bytes(compression: CompressionType, chunk_size: int) -> None:
    """McapWriter's own message path must produce exactly what the mcap library's Writer produces."""
    assert _write_with(McapWriter, compression, chunk_size) == _write_with(Writer, compression, chunk_size)


def test_lean_writer_without_chunks_uses_the_library_path() -> None:
    expected = _write_with(Writer, CompressionType.NONE, 4096)

    class Unchunked(McapWriter):
        def __init__(self, *args: object, **kwargs: object) -> None:
            super().__init__(*args, **kwargs)
            self._chunk = None  # as on an mcap version whose internals differ

    assert _write_with(Unchunked, CompressionType.NONE, 4096) == expected


def _decoded_messages(rng: random.Random) -> list:
    """One decoded message of every type of the dialect, fields random, floats sometimes NaN or infinite."""
    from pymavlink.dialects.v20 import ardupilotmega as dialect

    mav = dialect.MAVLink(None)
    specials = [math.nan, math.inf, -math.inf, -0.0, 1e-40, 3e38]  # (float32 range: every field packs)

    def value(ftype: str, n: int) -> object:
        if ftype == "char":
            return "".join(rng.choice("ab\"\\ \u00e9") for _ in range(rng.randrange(n + 1))).encode()[:n]
        if ftype in ("float", "double"):
            one = lambda: rng.choice(specials) if rng.random() < 0.1 else rng.uniform(-1e3, 1e3)  # noqa: E731
        else:
            bits = int("".join(c for c in ftype if c.isdigit()) or 8)
            lo, hi = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if ftype.startswith("int") else (0, 2**bits - 1)
            one = lambda: rng.randint(lo, hi)  # noqa: E731
        return [one() for _ in range(n)] if n else one()

    out = []
    for cls in dialect.mavlink_map.values():
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
        args = [value(types[name], lengths.get(name, 0)) for name in cls.fieldnames]
        out.append(mav.decode(bytearray(cls(*args).pack(mav))))
    return out


def test_mavlink_codec_writes_what_the_json_codec_writes() -> None:
    """The MAVLink topics' own encoder: byte for byte the JSON of mavlink_payload, for every message type."""
    rng = random.Random(7)
    for _ in range(3):
        for msg in _decoded_messages(rng):
            topic = "mavlink/" + msg.get_type()
            codec = MavlinkJsonCodec(topic, msg)
            plain = JsonCodec(topic, mavlink_schema(msg))
            assert (codec.schema_name, codec.schema_data) == (plain.schema_name, plain.schema_data)
            assert codec.encode(msg) == to_json_bytes(mavlink_payload(msg)), topic
            assert b"NaN" not in codec.encode(msg) and b"Infinity" not in codec.encode(msg)


def _write_part(path: Path, topic: str, title: str, times_ns: list[int], meta: str, **kw: object) -> None:
    with RunLog(path, metadata={meta: {"who": meta}}, **kw) as log:  # type: ignore[arg-type]
        log.register(topic, {"title": title, "type": "object"})
        log.register("/events", {"title": "Event", "type": "object"})
        log.attach(f"{meta}.yaml", meta.encode(), "text/yaml")
        for i, t in enumerate(times_ns):
            log.log(topic, t, {"i": i, "src": meta})
            if i % 10 == 0:
                log.log("/events", t, {"kind": "tick", "src": meta})


def test_merge_orders_by_time_and_keeps_everything(tmp_path: Path) -> None:
    plant, comp, out = tmp_path / "plant.mcap", tmp_path / "comp.mcap", tmp_path / "logs" / "run.mcap"
    plant_t = [i * 10_000_000 for i in range(300)]  # 100 Hz
    comp_t = [5_000_000 + i * 25_000_000 for i in range(120)]  # 40 Hz, offset
    _write_part(plant, "/plant/truth", "PlantTruth", plant_t, "plant", chunk_size=2048)
    _write_part(comp, "/companion/reference", "Reference", comp_t, "companion", chunk_size=1024)
    assert merge_logs([plant, comp], out) == out

    messages = list(read_messages(out))
    times = [m.log_time_ns for m in messages]
    assert times == sorted(times)
    assert [m.data["i"] for m in messages if m.topic == "/plant/truth"] == list(range(300))
    assert [m.data["i"] for m in messages if m.topic == "/companion/reference"] == list(range(120))
    assert {m.data["src"] for m in messages if m.topic == "/events"} == {"plant", "companion"}

    info = inspect(out)
    assert info.complete
    assert {t: i.message_count for t, i in info.topics.items()} == {
        "/plant/truth": 300,
        "/companion/reference": 120,
        "/events": 30 + 12,
    }
    assert info.metadata["plant"] == {"who": "plant"} and info.metadata["companion"] == {"who": "companion"}
    assert info.metadata["merge"]["complete"] == "true"
    assert sorted(info.attachments) == ["companion.yaml", "plant.yaml"]
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert sorted(s.name for s in summary.schemas.values()) == ["Event", "PlantTruth", "Reference"]
    assert sorted(c.topic for c in summary.channels.values()) == [
        "/companion/reference",
        "/events",
        "/plant/truth",
    ]
    assert len(_mcap_reader_messages(out)) == 300 + 120 + 42


def test_merge_keeps_what_an_unfinished_part_holds(tmp_path: Path) -> None:
    plant, comp, out = tmp_path / "plant.mcap", tmp_path / "comp.mcap", tmp_path / "run.mcap"
    _write_part(plant, "/plant/truth", "PlantTruth", [i * 10_000_000 for i in range(200)], "plant")
    _write_part(
        comp, "/companion/control", "Control", [i * 25_000_000 for i in range(400)], "c", chunk_size=1024
    )
    full = [m.data["i"] for m in read_messages(comp, {"/companion/control"})]
    data = comp.read_bytes()
    comp.write_bytes(data[: len(data) // 2])  # as if killed half way
    kept = [m.data["i"] for m in read_messages(comp, {"/companion/control"})]
    assert 0 < len(kept) < len(full) and kept == full[: len(kept)]

    merge_logs([plant, comp], out)
    merged = list(read_messages(out))
    assert [m.data["i"] for m in merged if m.topic == "/companion/control"] == kept
    assert sum(m.topic == "/plant/truth" for m in merged) == 200
    meta = inspect(out).metadata["merge"]
    assert meta["complete"] == "false"
    assert meta["part0.complete"] == "true" and meta["part1.complete"] == "false"
    assert int(meta["part1.truncated_at_byte"]) <= len(data) // 2
    assert meta["part1.messages"] == str(len(kept) + sum(1 for k in kept if k % 10 == 0))


def test_merge_skips_unreadable_parts_but_needs_one(tmp_path: Path) -> None:
    good, empty, out = tmp_path / "good.mcap", tmp_path / "empty.mcap", tmp_path / "run.mcap"
    _write_part(good, "/plant/truth", "PlantTruth", [0, 10, 20], "plant")
    empty.write_bytes(b"")
    merge_logs([good, empty, tmp_path / "missing.mcap"], out)
    meta = inspect(out).metadata["merge"]
    assert meta["part0.complete"] == "true"
    assert "empty" in meta["part1.error"] and "cannot open" in meta["part2.error"]
    assert len(list(read_messages(out, {"/plant/truth"}))) == 3
    with pytest.raises(LogError, match="no readable part"):
        merge_logs([empty], tmp_path / "other.mcap")
    with pytest.raises(LogError, match="also one of the parts"):
        merge_logs([good], good)


def _fresh_inspect(path: Path) -> logread.LogInfo:
    logread._INFO_CACHE.clear()  # read the file itself, not what the merge or an earlier inspect remembered
    return inspect(path)


def test_merge_knows_what_inspect_would_read_back(tmp_path: Path) -> None:
    """merge_logs hands the summary what inspect() reads from its output, exactly (no second pass over it)."""
    plant, comp, cut, out = (tmp_path / n for n in ("plant.mcap", "comp.mcap", "cut.mcap", "run.mcap"))
    _write_part(plant, "/plant/truth", "PlantTruth", [i * 10_000_000 for i in range(300)], "plant", chunk_size=2048)
    _write_part(comp, "/companion/reference", "Reference", [5 + i * 25_000_000 for i in range(120)], "plant")
    with RunLog(cut, chunk_size=512) as log:  # same topic as another part, other schema: a second channel
        log.register("/plant/truth", {"title": "OtherTruth", "type": "object"})
        log.register("/unused", {"title": "Unused", "type": "object"})
        for i in range(200):
            log.log("/plant/truth", 3 + i * 7_000_000, {"i": i})
    data = cut.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    for parts in ([plant, comp], [plant, comp, cut], [cut], [plant, tmp_path / "missing.mcap"]):
        merge_logs(parts, out)
        known = inspect(out)
        assert known == _fresh_inspect(out)
        assert known.complete and known.metadata["merge"]["parts"] == str(len(parts))
        if parts[0] == plant and parts[1] == comp:  # both write "plant" metadata: the second is "plant#2"
            assert known.metadata["plant"] == known.metadata["plant#2"] == {"who": "plant"}
    assert known.topics["/plant/truth"].message_count == 300


def test_inspect_never_answers_for_a_changed_file(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _many_chunks(path, 100)
    first = inspect(path)
    first.topics.clear()  # a caller's changes to its answer stay its own
    assert inspect(path).message_count == 100 and "/a" in inspect(path).topics
    _many_chunks(path, 50)
    assert inspect(path).message_count == 50 == _fresh_inspect(path).message_count
    inspect(path)
    damaged = bytearray(path.read_bytes())
    damaged[len(damaged) // 2] ^= 0xFF  # inside a chunk; same size and file, same clock tick: a new answer
    path.write_bytes(bytes(damaged))
    with pytest.raises(LogError):
        inspect(path)


def _many_chunks(path: Path, n: int = 600) -> list[int]:
    with RunLog(path, chunk_size=2048) as log:
        for i in range(n):
            log.log("/a", i * 1000, {"i": i, "pad": "x" * 20})
    return list(range(n))


def test_truncated_file_reads_a_clean_prefix(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    full = _many_chunks(path)
    data = path.read_bytes()
    for cut in (len(data) - 3, len(data) * 3 // 4, len(data) // 3, 200):
        cut_path = tmp_path / "cut.mcap"
        cut_path.write_bytes(data[:cut])
        got = [m.data["i"] for m in read_messages(cut_path)]
        assert got == full[: len(got)]
        info = inspect(cut_path)
        assert not info.complete and info.truncated_at_byte is not None and info.truncated_at_byte <= cut
        assert info.valid_bytes + info.bytes_lost == cut
        assert info.message_count == len(got)
    assert len([m for m in read_messages(tmp_path / "cut.mcap")]) == 0  # 200 bytes: header only


def test_not_mcap_empty_and_too_short_files_give_log_error(tmp_path: Path) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("this is not a log\n" * 10)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    short = tmp_path / "short.mcap"
    short.write_bytes(b"\x89MCA")
    for bad, message in ((text, "not an MCAP file"), (empty, "empty"), (short, "before the MCAP header")):
        with pytest.raises(LogError, match=message) as err:
            list(read_messages(bad))
        assert str(bad) in str(err.value)
        with pytest.raises(LogError, match=message):
            inspect(bad)
    with pytest.raises(LogError, match="cannot open"):
        inspect(tmp_path / "missing.mcap")


def test_damaged_chunk_gives_log_error_naming_the_byte(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _many_chunks(path)
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[3]
    data = bytearray(path.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length - 10] ^= 0xFF  # inside the compressed payload
    path.write_bytes(bytes(data))
    with pytest.raises(LogError, match=f"corrupt run log at byte {chunk.chunk_start_offset}"):
        list(read_messages(path))
    with pytest.raises(LogError, match="corrupt"):
        inspect(path)


def test_random_damage_never_escapes_as_another_exception(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _many_chunks(path, n=200)
    original = path.read_bytes()
    rng = random.Random(7)
    outcomes = {"ok": 0, "error": 0}
    for _ in range(150):
        data = bytearray(original)
        for _ in range(rng.randint(1, 3)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        if rng.random() < 0.3:
            data = data[: rng.randrange(8, len(data))]
        path.write_bytes(bytes(data))
        try:
            inspect(path)
            list(read_messages(path))
            outcomes["ok"] += 1
        except LogError:
            outcomes["error"] += 1
    assert outcomes["error"] > 0 and outcomes["ok"] > 0

"""The run log both processes write: one MCAP file per process, merged by ``fly`` (see mpcflight.logread).

Conventions: one channel per topic; message times are the run's clock (sim time in lockstep) in ns, with
``log_time == publish_time``. Messages are JSON with a titled JSON Schema (:func:`object_schema`), or anything
a registered :class:`ChannelCodec` encodes (flightcore.foxglove's protobuf codec for Foxglove's own types).

Crash safety: the chunk in progress is closed and the file flushed to the OS at least every
``flush_interval_s`` of wall time (a small background thread) and of log time (inline, when a message's time
has moved on that much since the last flush), so a writer killed with SIGKILL loses about that much on either
clock, also in a lockstep run faster than real time; normal exit (atexit) and SIGTERM/SIGINT
(:func:`install_signal_handlers`) finish the file.
"""

from __future__ import annotations

import atexit
import itertools
import json
import logging
import math
import operator
import signal
import struct
import sys
import threading
import time
from collections.abc import Callable, Mapping
from enum import Enum
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import FrameType
from typing import Any, Protocol, runtime_checkable

import numpy as np
import orjson
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "ChannelCodec",
    "JsonCodec",
    "MavlinkJsonCodec",
    "McapWriter",
    "RunLog",
    "infer_schema",
    "install_signal_handlers",
    "mavlink_payload",
    "mavlink_schema",
    "object_schema",
    "software_versions",
    "to_json_bytes",
]

_log = logging.getLogger(__name__)

DEFAULT_CHUNK_SIZE = 256 * 1024
LIBRARY_ID = "mpcflight-runlog/1"


# --------------------------------------------------------------------------------------------- encoding


def _json_default(obj: Any) -> Any:
    """Types json does not know but our payloads carry (numpy, paths, enums)."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(type(obj).__name__)


def _sanitize(obj: Any, where: str) -> Any:
    """Slow path: NaN/inf -> None, numpy -> Python, naming the offending field on unsupported types."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (str, bool, int)):
        return obj
    if isinstance(obj, Mapping):
        return {str(k): _sanitize(v, f"{where}.{k}" if where else str(k)) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_sanitize(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, (np.ndarray, np.generic)):
        return _sanitize(obj.tolist(), where)
    try:
        return _sanitize(_json_default(obj), where)
    except TypeError:
        raise TypeError(
            f"field '{where or '<message>'}' has type {type(obj).__name__}, which a JSON run log cannot hold"
        ) from None


_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def to_json_bytes(msg: Any, *, topic: str = "") -> bytes:
    """Compact JSON; numpy arrays/scalars become lists/numbers and NaN/inf become null (valid JSON).

    orjson (native, ~5x the json module here) writes NaN/inf as null itself, numpy natively and the rest through
    ``_json_default``; what it refuses (non-string keys, types nobody knows) takes the slow path, which names the
    offending field."""
    try:
        return orjson.dumps(msg, default=_json_default, option=_ORJSON_OPTIONS)
    except TypeError:
        pass  # an unsupported type or key somewhere: take the slow, explaining path
    try:
        clean = _sanitize(msg, "")
    except TypeError as exc:
        raise TypeError(f"topic '{topic}': {exc}") from None
    try:
        return json.dumps(clean, separators=(",", ":"), allow_nan=False).encode()
    except ValueError as exc:  # e.g. a circular reference
        raise TypeError(f"topic '{topic}': message cannot be encoded as JSON: {exc}") from None


def _infer(value: Any) -> dict[str, Any]:
    if isinstance(value, bool | np.bool_):
        return {"type": "boolean"}
    if isinstance(value, int | float | np.integer | np.floating):
        return {"type": "number"}  # ints in payloads are often numbers that happen to be whole
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, np.ndarray):
        if value.ndim == 0:
            return _infer(value.item())
        return {"type": "array", "items": _infer(value[0]) if len(value) else {}}
    if isinstance(value, list | tuple):
        return {"type": "array", "items": _infer(value[0]) if value else {}}
    if isinstance(value, Mapping):
        return {"type": "object", "properties": {str(k): _infer(v) for k, v in value.items()}}
    return {}  # None or unknown: any


def infer_schema(title: str, example: Mapping[str, Any]) -> dict[str, Any]:
    """A JSON Schema (field types only) from one example message, for topics nobody registered."""
    schema = _infer(example)
    schema.setdefault("type", "object")
    return {"title": title, **schema}


# JSON Schema shorthand for object_schema: a field is a type name, (type, n) for a fixed-length array, a list of
# such for a tuple of them, or a ready JSON Schema dict.
FieldSpec = str | tuple[str, int] | Mapping[str, Any]
_NULLABLE = {"number": ["number", "null"]}  # NaN is logged as null (valid JSON): numbers may be null


def _field_schema(spec: FieldSpec, where: str) -> dict[str, Any]:
    if isinstance(spec, Mapping):
        return dict(spec)
    if isinstance(spec, str):
        return {"type": _NULLABLE.get(spec, spec)}
    if isinstance(spec, tuple) and len(spec) == 2 and isinstance(spec[0], str) and isinstance(spec[1], int):
        item, n = spec
        schema: dict[str, Any] = {"type": "array", "items": {"type": _NULLABLE.get(item, item)}}
        if n > 0:
            schema |= {"minItems": n, "maxItems": n}
        return schema
    raise TypeError(f"schema field '{where}': expected a type name, (type, length) or a dict, got {spec!r}")


def object_schema(
    title: str, fields: Mapping[str, FieldSpec], description: str = "", *, units: Mapping[str, str] | None = None
) -> dict[str, Any]:
    """A titled JSON Schema for one topic's messages: every field required, extra fields allowed."""
    props = {name: _field_schema(spec, name) for name, spec in fields.items()}
    for name, unit in (units or {}).items():
        props[name]["description"] = unit
    schema: dict[str, Any] = {"title": title, "type": "object", "properties": props, "required": list(fields)}
    if description:
        schema["description"] = description
    return schema


# --------------------------------------------------------------------------------------------- MAVLink

_MAVLINK_FLOATS = ("float", "double")


def mavlink_schema(msg: Any) -> dict[str, Any]:
    """The JSON Schema of a pymavlink message's payload, from its own field table (types, array lengths, units)."""
    lengths = dict(zip(msg.ordered_fieldnames, msg.array_lengths, strict=True))
    units = getattr(msg, "fieldunits_by_name", {}) or {}
    props: dict[str, Any] = {}
    for name, ftype in zip(msg.fieldnames, msg.fieldtypes, strict=True):
        n = lengths.get(name, 0)
        if ftype == "char":
            prop: dict[str, Any] = {"type": "string"}
        else:
            base = "number" if ftype in _MAVLINK_FLOATS else "integer"
            prop = _field_schema((base, n) if n else base, name)
        if name in units:
            prop["description"] = units[name]
        props[name] = prop
    return {"title": f"mavlink.{msg.get_type()}", "type": "object", "properties": props,
            "description": f"MAVLink {msg.get_type()} as decoded by pymavlink (NaN as null)"}


def mavlink_payload(msg: Any) -> dict[str, Any]:
    """A decoded MAVLink message's fields, char arrays as text (NaN stays NaN: the run log writes it as null)."""
    out: dict[str, Any] = {}
    for name in msg.fieldnames:
        value = getattr(msg, name)
        if isinstance(value, bytes | bytearray):
            value = value.decode("ascii", "replace").rstrip("\x00")
        out[name] = value
    return out


class MavlinkJsonCodec:
    """A pymavlink message type's topic: the JSON of ``mavlink_payload(msg)`` under ``mavlink_schema(msg)``, the
    same bytes as ``JsonCodec`` writes for that dict, with the field names looked up once.

    A run logs every message the companion decodes (thousands a flight); numbers and number arrays, the common
    case, go straight to orjson (NaN as null); a message with text (char arrays) goes the general way.
    """

    schema_encoding = SchemaEncoding.JSONSchema
    message_encoding = MessageEncoding.JSON

    def __init__(self, topic: str, msg: Any) -> None:
        self._json = JsonCodec(topic, mavlink_schema(msg))
        self.topic = topic
        self.schema_name = self._json.schema_name
        self.schema_data = self._json.schema_data
        self._names = tuple(msg.fieldnames)

    def encode(self, msg: Any) -> bytes:
        try:
            return orjson.dumps({name: getattr(msg, name) for name in self._names})
        except TypeError:  # bytes (a char array): text, as mavlink_payload decodes it
            return self._json.encode(mavlink_payload(msg))


_VERSIONED = ("mpcflight", "mcap", "foxglove-sdk", "pymavlink", "numpy", "osqp", "casadi")


def software_versions() -> dict[str, str]:
    """Versions that produced a log (run metadata), so a number in a report can be traced to its code."""
    out = {"python": sys.version.split()[0]}
    for name in _VERSIONED:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


@runtime_checkable
class ChannelCodec(Protocol):
    """How one topic's messages are encoded; JsonCodec now, a protobuf/Foxglove codec later."""

    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str

    def encode(self, msg: Any) -> bytes: ...


class JsonCodec:
    """JSON messages described by a titled JSON Schema (what Foxglove reads for plotting)."""

    schema_encoding = SchemaEncoding.JSONSchema
    message_encoding = MessageEncoding.JSON

    def __init__(self, topic: str, schema: Mapping[str, Any]) -> None:
        if not isinstance(schema, Mapping):
            raise TypeError(
                f"topic '{topic}': schema must be a JSON Schema dict, got {type(schema).__name__}"
            )
        title = schema.get("title")
        if not isinstance(title, str) or not title:
            raise ValueError(
                f"topic '{topic}': JSON Schema needs a non-empty string 'title' (the schema name)"
            )
        self.topic = topic
        self.schema = dict(schema)
        self.schema_name = title
        self.schema_data = json.dumps(self.schema, separators=(",", ":"), sort_keys=True).encode()

    def encode(self, msg: Any) -> bytes:
        if not isinstance(msg, Mapping):
            raise TypeError(f"topic '{self.topic}': message must be a dict, got {type(msg).__name__}")
        return to_json_bytes(msg, topic=self.topic)


# --------------------------------------------------------------------------------------------- writer

_MESSAGE_RECORD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_HEAD_BYTES = 22  # the record's fields before the data


class _MessageIndex(MessageIndex):
    """The library's MessageIndex record, its (time, offset) pairs packed in one call instead of two each."""

    def write(self, stream: Any) -> None:
        stream.start_record(Opcode.MESSAGE_INDEX)
        n = len(self.records)
        stream.write(struct.pack(f"<HI{2 * n}Q", self.channel_id, 16 * n, *itertools.chain.from_iterable(self.records)))
        stream.finish_record()


class McapWriter(Writer):
    """The mcap library's Writer with a lean message path: the same bytes for a fraction of the Python work.

    The library builds a ``Message`` object per message and writes its five fields one ``struct.pack`` at a time
    into the chunk; a flight logs ~17k messages per process and merges them again, so here the record is packed
    in one call into the library's own chunk buffer, with the library's own chunk index and statistics. It
    reaches into the Writer's private state (mcap 1.x); where that is not there, the library's path runs
    (tests/mpcflight/test_runlog.py checks both give the same file, byte for byte).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        try:
            self._stats = self._Writer__statistics  # type: ignore[attr-defined]
            self._chunk = self._Writer__chunk_builder  # type: ignore[attr-defined]
            self._chunk_limit = self._Writer__chunk_size  # type: ignore[attr-defined]
            self._finalize_chunk = self._Writer__finalize_chunk  # type: ignore[attr-defined]
            self._chunk.record_writer._buffer.tell  # noqa: B018 - the buffer the records go to
        except AttributeError:  # another mcap version: its own add_message
            self._chunk = None

    @property
    def lean(self) -> bool:
        """Whether the lean message path (and so ``_stats``, the library's statistics) is in use."""
        return self._chunk is not None

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        chunk = self._chunk
        if chunk is None:
            super().add_message(channel_id, log_time, data, publish_time, sequence)
            return
        stats = self._stats
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        if chunk.num_messages == 0 or log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        index = chunk.message_indices.get(channel_id)
        if index is None:
            index = chunk.message_indices[channel_id] = _MessageIndex(channel_id=channel_id, records=[])
        buffer = chunk.record_writer._buffer  # replaced by a fresh one at every chunk's end
        index.records.append((log_time, buffer.tell()))
        chunk.num_messages += 1
        buffer.write(_MESSAGE_RECORD.pack(Opcode.MESSAGE, _MESSAGE_HEAD_BYTES + len(data), channel_id, sequence,
                                          log_time, publish_time))
        buffer.write(data)
        if buffer.tell() > self._chunk_limit:
            self._finalize_chunk()


def _time_ns(t_ns: Any, topic: str) -> int:
    try:
        t = operator.index(t_ns)
    except TypeError:
        raise TypeError(
            f"topic '{topic}': t_ns must be an integer number of nanoseconds, got {type(t_ns).__name__}"
        ) from None
    if t < 0 or t >= 2**64:
        raise ValueError(f"topic '{topic}': t_ns={t} is outside 0 .. 2**64-1")
    return t


def _str_values(name: str, values: Mapping[str, Any]) -> dict[str, str]:
    if not isinstance(values, Mapping):
        raise TypeError(
            f"metadata '{name}': values must be a dict of str -> str, got {type(values).__name__}"
        )
    out: dict[str, str] = {}
    for key, value in values.items():
        if not isinstance(key, str):
            raise TypeError(f"metadata '{name}': key {key!r} is not a string")
        if isinstance(value, str):
            out[key] = value
        elif isinstance(value, bool | int | float | Path | np.generic):
            out[key] = str(value)
        else:
            raise TypeError(
                f"metadata '{name}': value of '{key}' has type {type(value).__name__}, expected str"
            )
    return out


class RunLog:
    """One process's MCAP part. Thread-safe; cheap per message (JSON encode + append to the open chunk)."""

    def __init__(
        self,
        path: Path | str,
        *,
        profile: str = "",
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval_s: float = 1.0,
        compression: CompressionType = CompressionType.ZSTD,
    ) -> None:
        if not (isinstance(flush_interval_s, int | float) and 0.0 < flush_interval_s < math.inf):
            raise ValueError(
                f"flush_interval_s must be a positive number of seconds, got {flush_interval_s!r}"
            )
        if not (isinstance(chunk_size, int) and chunk_size > 0):
            raise ValueError(f"chunk_size must be a positive number of bytes, got {chunk_size!r}")
        clean_metadata = {name: _str_values(name, values) for name, values in (metadata or {}).items()}
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_interval_s = float(flush_interval_s)
        self._flush_interval_ns = round(self.flush_interval_s * 1e9)
        self._flushed_at_ns: int | None = None  # log time of the last flush
        self._lock = threading.Lock()
        self._lock_owner: int | None = None
        self._after_unlock: Callable[[], None] | None = None
        self._codecs: dict[str, ChannelCodec] = {}
        self._channel_ids: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._schema_ids: dict[tuple[str, str, bytes], int] = {}
        self._closed = False
        self._dirty = False
        self._warned_closed = False
        self.message_count = 0
        self.dropped_after_close = 0
        self._file = open(self.path, "wb")  # noqa: SIM115 - owned until close()
        self._writer = McapWriter(self._file, chunk_size=chunk_size, compression=compression)
        self._writer.start(profile=profile, library=LIBRARY_ID)
        for name, values in clean_metadata.items():
            self._writer.add_metadata(name, values)
        self._writer.flush()  # the header is on disk even if we are killed in the first second
        self._stop = threading.Event()
        self._flusher = threading.Thread(
            target=self._flush_loop, name=f"runlog-flush:{self.path.name}", daemon=True
        )
        self._flusher.start()
        atexit.register(self.close)

    # -- locking: the signal handler runs in the main thread, possibly while it is inside a write

    def _acquire(self) -> None:
        self._lock.acquire()
        self._lock_owner = threading.get_ident()

    def _release(self) -> None:
        self._lock_owner = None
        self._lock.release()
        if self._after_unlock is not None and threading.current_thread() is threading.main_thread():
            callback, self._after_unlock = self._after_unlock, None
            callback()

    # -- public API

    def register(self, topic: str, schema: Mapping[str, Any] | ChannelCodec) -> None:
        """Declare a topic's schema: a titled JSON Schema dict, or a ChannelCodec for other encodings."""
        if not isinstance(topic, str) or not topic:
            raise ValueError(f"topic must be a non-empty string, got {topic!r}")
        codec = schema if isinstance(schema, ChannelCodec) else JsonCodec(topic, schema)
        self._acquire()
        try:
            self._register_locked(topic, codec)
        finally:
            self._release()

    def _register_locked(self, topic: str, codec: ChannelCodec) -> None:
        known = self._codecs.get(topic)
        if known is not None:
            same = (known.schema_name, known.schema_encoding, known.schema_data, known.message_encoding) == (
                codec.schema_name,
                codec.schema_encoding,
                codec.schema_data,
                codec.message_encoding,
            )
            if not same:
                raise ValueError(f"topic '{topic}' is already registered with schema '{known.schema_name}'")
            return
        if self._closed:
            return
        key = (codec.schema_name, codec.schema_encoding, codec.schema_data)
        schema_id = self._schema_ids.get(key)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                codec.schema_name, codec.schema_encoding, codec.schema_data
            )
            self._schema_ids[key] = schema_id
        channel_id = self._writer.register_channel(topic, codec.message_encoding, schema_id)
        self._codecs[topic] = codec
        self._channel_ids[topic] = channel_id
        self._sequence[channel_id] = 0
        self._dirty = True

    def log(self, topic: str, t_ns: int, msg: Any) -> None:
        """Append one message stamped with the run's clock (ns): a dict for JSON topics (unknown topics get an
        inferred schema), or whatever the topic's registered codec encodes (e.g. a Foxglove message)."""
        codec = self._codecs.get(topic)
        if codec is None:
            if not isinstance(topic, str) or not topic:
                raise ValueError(f"topic must be a non-empty string, got {topic!r}")
            if not isinstance(msg, Mapping):
                raise TypeError(f"topic '{topic}': message must be a dict, got {type(msg).__name__}")
            codec = JsonCodec(topic, infer_schema(topic, msg))  # registered under the lock below
        t = _time_ns(t_ns, topic)
        data = codec.encode(msg)
        self._acquire()
        try:
            if self._closed:
                self._drop(topic)
                return
            if topic not in self._channel_ids:
                self._register_locked(topic, codec)
            channel_id = self._channel_ids[topic]
            seq = self._sequence[channel_id]
            self._sequence[channel_id] = seq + 1
            self._writer.add_message(channel_id, log_time=t, data=data, publish_time=t, sequence=seq)
            self.message_count += 1
            self._dirty = True
            since = self._flushed_at_ns
            if since is None or t < since:
                self._flushed_at_ns = t
            elif t - since >= self._flush_interval_ns:
                self._flush_locked()
        finally:
            self._release()

    def attach(self, name: str, data: bytes, media_type: str, t_ns: int = 0) -> None:
        """Store a file (config, mission, airframe) in the log."""
        if not isinstance(data, bytes | bytearray | memoryview):
            raise TypeError(f"attachment '{name}': data must be bytes, got {type(data).__name__}")
        t = _time_ns(t_ns, f"attachment {name}")
        self._acquire()
        try:
            if self._closed:
                self._drop(f"attachment {name}")
                return
            self._writer.add_attachment(
                create_time=time.time_ns(), log_time=t, name=name, media_type=media_type, data=bytes(data)
            )
            self._dirty = True
        finally:
            self._release()

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """Key/value strings (run configuration, versions, seeds)."""
        clean = _str_values(name, values)
        self._acquire()
        try:
            if self._closed:
                self._drop(f"metadata {name}")
                return
            self._writer.add_metadata(name, clean)
            self._dirty = True
        finally:
            self._release()

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (done periodically anyway)."""
        self._acquire()
        try:
            self._flush_locked()
        finally:
            self._release()

    def _flush_locked(self) -> None:
        if self._closed or not self._dirty:
            return
        self._writer.flush()
        self._dirty = False
        self._flushed_at_ns = None  # the next message starts the log-time interval

    def close(self) -> None:
        """Finish the file (summary, footer). Idempotent; later log() calls are dropped."""
        self._acquire()
        try:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()
        finally:
            self._release()
        self._stop.set()
        if self._flusher is not threading.current_thread():
            self._flusher.join(timeout=5.0)
        atexit.unregister(self.close)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals

    def _drop(self, what: str) -> None:
        self.dropped_after_close += 1
        if not self._warned_closed:
            self._warned_closed = True
            _log.warning("run log %s is closed: dropping %s (and any later writes)", self.path, what)

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.flush_interval_s):
            try:
                self.flush()
            except Exception:  # a full disk must not kill the process; the next close() will raise
                _log.exception("run log %s: periodic flush failed", self.path)
                return

    def _close_from_signal(self, on_deferred: Callable[[], None]) -> bool:
        """Close now, unless the main thread was interrupted inside a write: then close right after it."""
        if self._lock_owner == threading.get_ident() or not self._lock.acquire(timeout=2.0):
            self._after_unlock = on_deferred
            return False
        self._lock.release()
        self.close()
        return True


def install_signal_handlers(
    *logs: RunLog, signals: tuple[signal.Signals, ...] = (signal.SIGTERM, signal.SIGINT)
) -> None:
    """On SIGTERM/SIGINT finish the logs, then behave as before: the previous handler runs (SIGINT ->
    KeyboardInterrupt) or, where it was the default action, the process exits with status 128 + signal.
    Call from the main thread (the process owner decides; asyncio apps may call it before the loop runs)."""
    if not logs:
        raise ValueError("install_signal_handlers needs at least one RunLog")

    for signum in signals:
        previous = signal.getsignal(signum)

        def handler(sig: int, frame: FrameType | None, previous: Any = previous) -> None:
            done = False

            def finish() -> None:
                nonlocal done
                if done:
                    return
                done = True
                for log in logs:
                    log.close()
                if callable(previous):
                    previous(sig, frame)
                elif previous == signal.SIG_IGN:
                    return
                else:  # SIG_DFL (or unknown): exit like the default action would, but with cleanup
                    sys.exit(128 + sig)

            deferred = [log for log in logs if not log._close_from_signal(finish)]
            if not deferred:
                finish()

        signal.signal(signum, handler)

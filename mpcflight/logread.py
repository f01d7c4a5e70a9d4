"""Reading, inspecting and merging run logs (MCAP), including parts whose writer was killed.

Messages decode to dicts: JSON as it is, protobuf (Foxglove's types) through the schema stored in the file, with
Timestamp/Duration as ``{"sec", "nsec"}`` and enums as numbers. A killed writer leaves no summary or footer, and
maybe half a record at the end. The mcap library's readers
either need the summary (seeking) or raise at the first short read (streaming), so this module walks the
record framing itself (opcode + length), parses each complete record with ``mcap.records`` and decompresses
chunks with ``mcap.stream_reader``, stopping cleanly where the file is cut.
"""

from __future__ import annotations

import heapq
import io
import json
import logging
import os
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, BinaryIO

import orjson
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, get_chunk_data_stream
from mcap.writer import CompressionType
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from flightcore.runlog import McapWriter

__all__ = [
    "MERGE_METADATA",
    "LogError",
    "LogInfo",
    "LogMessage",
    "TopicInfo",
    "inspect",
    "merge_logs",
    "proto_to_dict",
    "read_attachments",
    "read_messages",
    "register_decoder",
    "register_decoder_factory",
]

_log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
_FRAME = struct.Struct("<BQ")  # record opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
MERGE_METADATA = "merge"
MERGE_LIBRARY = "mpcflight-logread-merge/1"
# what decoding a damaged chunk raises: the codecs' own errors and short reads inside the chunk
_CHUNK_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    struct.error,
    UnicodeDecodeError,
    ValueError,
    OverflowError,  # a damaged length field
    MemoryError,  # a damaged uncompressed size asking for an absurd buffer
    zstandard.ZstdError,
    RuntimeError,  # lz4.frame reports damaged frames as RuntimeError
)


class LogError(ValueError):
    """A run log that is not MCAP, or is corrupt (as opposed to merely cut short)."""


@dataclass(frozen=True, slots=True)
class LogMessage:
    topic: str
    log_time_ns: int
    data: dict[str, Any]
    schema_name: str = ""


Decoder = Callable[[bytes], Any]
DecoderFactory = Callable[[Schema | None], Decoder]  # for encodings that need the channel's schema


def _json_loads(data: bytes) -> Any:
    """orjson first (our logs, ~3x faster); the json module for what orjson refuses but other writers put in JSON
    (NaN, Infinity, integers past 64 bits), so a log from elsewhere still reads."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)


_DECODERS: dict[str, Decoder] = {"json": _json_loads}
_DECODER_FACTORIES: dict[str, DecoderFactory] = {}


def register_decoder(message_encoding: str, decode: Decoder) -> None:
    """Teach read_messages another message encoding whose messages decode without their schema."""
    _DECODERS[message_encoding] = decode


def register_decoder_factory(message_encoding: str, factory: DecoderFactory) -> None:
    """Teach read_messages an encoding that decodes through the channel's schema (as protobuf does)."""
    _DECODER_FACTORIES[message_encoding] = factory


_WELL_KNOWN_TIMES = ("google.protobuf.Timestamp", "google.protobuf.Duration")


def _proto_value(value: Any) -> Any:
    descriptor = getattr(value, "DESCRIPTOR", None)
    if descriptor is None:
        return value
    if descriptor.full_name in _WELL_KNOWN_TIMES:
        return {"sec": value.seconds, "nsec": value.nanos}
    return proto_to_dict(value)


def proto_to_dict(message: Any) -> dict[str, Any]:
    """Every field (defaults included, so a plot finds 0.0 where proto3 wrote nothing), names as in the schema."""
    out: dict[str, Any] = {}
    for fd in message.DESCRIPTOR.fields:
        value = getattr(message, fd.name)
        out[fd.name] = [_proto_value(v) for v in value] if fd.is_repeated else _proto_value(value)
    return out


def _protobuf_factory(schema: Schema | None) -> Decoder:
    if schema is None:
        raise ValueError("a protobuf channel needs its schema")
    decode = ProtobufDecoderFactory().decoder_for("protobuf", schema)
    if decode is None:
        raise ValueError(f"schema '{schema.name}' (encoding '{schema.encoding}') is not a protobuf schema")
    return lambda data: proto_to_dict(decode(data))


_DECODER_FACTORIES["protobuf"] = _protobuf_factory


@dataclass(frozen=True, slots=True)
class TopicInfo:
    topic: str
    message_count: int
    schema_name: str
    schema_encoding: str
    message_encoding: str
    first_ns: int | None = None  # log time of the topic's first and last message
    last_ns: int | None = None


@dataclass(frozen=True)
class LogInfo:
    path: Path
    complete: bool  # footer (with its summary) and closing magic present
    size_bytes: int
    valid_bytes: int  # end of the last complete record
    truncated_at_byte: int | None  # where an unfinished file stops being readable
    profile: str
    library: str
    topics: dict[str, TopicInfo]
    message_count: int
    chunk_count: int
    metadata: dict[str, dict[str, str]]  # a repeated name gets "#2", "#3" appended
    attachments: list[str]
    start_ns: int | None
    end_ns: int | None

    @property
    def bytes_lost(self) -> int:
        """Bytes of the cut tail that could not be read back (what the writer still buffered is unknown)."""
        return self.size_bytes - self.valid_bytes

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) * 1e-9

    def describe(self) -> str:
        state = (
            "complete"
            if self.complete
            else f"INCOMPLETE: truncated at byte {self.truncated_at_byte}, {self.bytes_lost} bytes lost"
        )
        lines = [
            f"{self.path} ({self.size_bytes} bytes, {state})",
            f"  {self.message_count} messages in {self.chunk_count} chunks over {self.duration_s:.3f} s",
        ]
        for info in sorted(self.topics.values(), key=lambda t: t.topic):
            lines.append(f"  {info.topic:<32} {info.message_count:>8}  {info.schema_name}")
        if self.metadata:
            lines.append(f"  metadata: {', '.join(self.metadata)}")
        if self.attachments:
            lines.append(f"  attachments: {', '.join(self.attachments)}")
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------- scanning


@dataclass(frozen=True, slots=True)
class _Frame:
    offset: int
    opcode: int
    length: int

    @property
    def end(self) -> int:
        return self.offset + _FRAME.size + self.length


def _opname(opcode: int) -> str:
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"opcode 0x{opcode:02x}"


class _Scanner:
    """Record framing over one file: yields complete records, notes where an unfinished file is cut."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        try:
            self._file: BinaryIO = open(self.path, "rb")  # noqa: SIM115 - closed by close()
        except OSError as exc:
            raise LogError(f"{self.path}: cannot open run log: {exc.strerror or exc}") from None
        self.size = os.fstat(self._file.fileno()).st_size
        self.complete = False
        self.truncated_at: int | None = None
        self.valid_end = 0
        self.header: Header | None = None
        if self.size == 0:
            self.close()
            raise LogError(f"{self.path}: empty file, not an MCAP run log")
        magic = self._file.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            self.close()
            if MCAP_MAGIC.startswith(magic):
                raise LogError(f"{self.path}: truncated to {self.size} bytes, before the MCAP header")
            raise LogError(f"{self.path}: not an MCAP file (the first bytes are not the MCAP magic)")
        self._finished_shape = self._tail_is_magic()
        self.valid_end = len(MCAP_MAGIC)

    def _tail_is_magic(self) -> bool:
        if self.size < 2 * len(MCAP_MAGIC):
            return False
        self._file.seek(self.size - len(MCAP_MAGIC))
        return self._file.read(len(MCAP_MAGIC)) == MCAP_MAGIC

    def corrupt(self, offset: int, what: str) -> LogError:
        return LogError(f"{self.path}: corrupt run log at byte {offset}: {what}")

    def frames(self) -> Iterator[_Frame]:
        """Every complete record from the header on; a finished file whose framing breaks is corrupt."""
        pos = len(MCAP_MAGIC)
        first = True
        while True:
            self._file.seek(pos)
            head = self._file.read(_FRAME.size)
            if len(head) < _FRAME.size:
                if self._finished_shape:
                    raise self.corrupt(pos, "the file ends with the MCAP magic but its footer is missing")
                self.truncated_at = pos
                return
            opcode, length = _FRAME.unpack(head)
            frame = _Frame(pos, opcode, length)
            if opcode == 0:
                raise self.corrupt(pos, "record with the reserved opcode 0x00")
            if first and opcode != Opcode.HEADER:
                raise self.corrupt(pos, f"the first record is {_opname(opcode)}, not a Header")
            if frame.end > self.size:
                if self._finished_shape:
                    raise self.corrupt(pos, f"{_opname(opcode)} record claims {length} bytes past the end")
                self.truncated_at = pos
                return
            if first:
                self.header = self.parse(frame, Header.read)
                first = False
            yield frame
            pos = frame.end
            self.valid_end = pos
            if opcode == Opcode.FOOTER:
                self._file.seek(pos)
                if self._file.read(len(MCAP_MAGIC)) == MCAP_MAGIC:
                    self.complete = True
                    self.valid_end = pos + len(MCAP_MAGIC)
                else:
                    self.truncated_at = pos
                return

    def body(self, frame: _Frame) -> bytes:
        self._file.seek(frame.offset + _FRAME.size)
        return self._file.read(frame.length)

    def parse(self, frame: _Frame, reader: Callable[..., Any], *args: Any) -> Any:
        try:
            return reader(ReadDataStream(io.BytesIO(self.body(frame))), *args)
        except (McapError, struct.error, UnicodeDecodeError, ValueError, OverflowError) as exc:
            raise self.corrupt(frame.offset, f"unreadable {_opname(frame.opcode)} record ({exc})") from None

    def message(self, frame: _Frame) -> Message:
        return self.parse(frame, Message.read, frame.length)

    def chunk(self, frame: _Frame) -> Chunk:
        return self.parse(frame, Chunk.read)

    def chunk_records(
        self, frame: _Frame, chunk: Chunk | None = None, messages: bool | Callable[[int], bool] = True
    ) -> list[Schema | Channel | Message]:
        """A chunk's records: all its messages, none (``False``: still checked for framing) or those whose channel
        id ``messages(id)`` is true for. Decompression and CRC are the library's; the walk over the records is
        ours because the library's per-field reads of every message dominate the time of a whole-log pass."""
        if chunk is None:
            chunk = self.chunk(frame)
        try:
            stream, size = get_chunk_data_stream(chunk, validate_crc=True)
            buf = stream.read(size)
        except CRCValidationError:
            raise self.corrupt(frame.offset, "chunk CRC mismatch") from None
        except _CHUNK_ERRORS as exc:
            raise self.corrupt(frame.offset, f"undecodable chunk ({type(exc).__name__}: {exc})") from None
        records: list[Schema | Channel | Message] = []
        pos, end = 0, len(buf)
        while pos < end:
            if pos + _FRAME.size > end:
                raise self.corrupt(frame.offset, f"record header cut short at chunk byte {pos}")
            opcode, length = _FRAME.unpack_from(buf, pos)
            start, stop = pos + _FRAME.size, pos + _FRAME.size + length
            if stop > end:
                raise self.corrupt(frame.offset, f"record at chunk byte {pos} runs past the chunk")
            if opcode == Opcode.MESSAGE:
                if length < _MESSAGE_HEAD.size:
                    raise self.corrupt(frame.offset, f"message at chunk byte {pos} is too short")
                channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(buf, start)
                if messages is not True and (not messages or not messages(channel_id)):
                    pos = stop
                    continue
                records.append(
                    Message(
                        channel_id=channel_id,
                        sequence=sequence,
                        log_time=log_time,
                        publish_time=publish_time,
                        data=buf[start + _MESSAGE_HEAD.size : stop],
                    )
                )
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                reader = Schema.read if opcode == Opcode.SCHEMA else Channel.read
                try:
                    records.append(reader(ReadDataStream(io.BytesIO(buf[start:stop]))))
                except (McapError, struct.error, UnicodeDecodeError, ValueError, OverflowError) as exc:
                    raise self.corrupt(
                        frame.offset, f"unreadable {_opname(opcode)} in chunk ({exc})"
                    ) from None
            pos = stop  # other opcodes have no business in a chunk: skipped, as the spec asks
        return records

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> _Scanner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _data_records(
    scanner: _Scanner, messages: bool | Callable[[int], bool] = True
) -> Iterator[tuple[_Frame, Any]]:
    """Schema/Channel/Message records of the data section, in file order (chunks opened one at a time); chunked
    messages as ``chunk_records`` selects them."""
    for frame in scanner.frames():
        op = frame.opcode
        if op == Opcode.CHUNK:
            for record in scanner.chunk_records(frame, messages=messages):
                yield frame, record
        elif op == Opcode.MESSAGE:
            yield frame, scanner.message(frame)
        elif op == Opcode.SCHEMA:
            yield frame, scanner.parse(frame, Schema.read)
        elif op == Opcode.CHANNEL:
            yield frame, scanner.parse(frame, Channel.read)
        elif op == Opcode.DATA_END:
            return


# --------------------------------------------------------------------------------------------- reading


def read_messages(
    path: Path | str, topics: set[str] | Callable[[str], bool] | None = None
) -> Iterator[LogMessage]:
    """Messages in file order (time order for our writers and for merged logs), one chunk in memory.

    ``topics`` is a set of topic names or a predicate on the name; messages of other topics are not decoded."""
    if topics is None or callable(topics):
        wanted = topics
    else:
        names = set(topics)
        wanted = names.__contains__
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders: dict[int, tuple[Decoder, str, str] | None] = {}  # None: a channel nobody asked for

    def needed(channel_id: int) -> bool:  # a channel not seen yet (its record may be in this chunk) is needed
        return decoders.get(channel_id, True) is not None

    with _Scanner(path) as scanner:
        for frame, record in _data_records(scanner, needed):
            if isinstance(record, Message):
                if record.channel_id in decoders:
                    decoder = decoders[record.channel_id]
                else:
                    channel = channels.get(record.channel_id)
                    if channel is None:
                        raise scanner.corrupt(frame.offset, f"message on unknown channel {record.channel_id}")
                    decoder = None
                    if wanted is None or wanted(channel.topic):
                        schema = schemas.get(channel.schema_id)
                        decode = _decoder_for(scanner, channel, schemas)
                        decoder = (decode, channel.topic, schema.name if schema is not None else "")
                    decoders[record.channel_id] = decoder
                if decoder is None:
                    continue
                decode, topic, schema_name = decoder
                yield LogMessage(
                    topic=topic,
                    log_time_ns=record.log_time,
                    data=_decode(scanner, frame, topic, decode, record.data),
                    schema_name=schema_name,
                )
            elif isinstance(record, Channel):
                channels[record.id] = record
                decoders.pop(record.id, None)
            elif isinstance(record, Schema):
                schemas[record.id] = record


def _decoder_for(scanner: _Scanner, channel: Channel, schemas: dict[int, Schema]) -> Decoder:
    encoding = channel.message_encoding
    decode = _DECODERS.get(encoding)
    if decode is None and encoding in _DECODER_FACTORIES:
        try:
            decode = _DECODER_FACTORIES[encoding](schemas.get(channel.schema_id))
        except Exception as exc:
            raise LogError(f"{scanner.path}: topic '{channel.topic}': cannot build a decoder ({exc})") from None
    if decode is None:
        raise LogError(
            f"{scanner.path}: topic '{channel.topic}' uses message encoding '{encoding}', "
            "which has no decoder (see mpcflight.logread.register_decoder)"
        )
    return decode


def _decode(scanner: _Scanner, frame: _Frame, topic: str, decode: Decoder, data: bytes) -> dict[str, Any]:
    try:
        value = decode(data)
    except Exception as exc:
        raise scanner.corrupt(frame.offset, f"undecodable message on '{topic}' ({exc})") from None
    if not isinstance(value, dict):
        raise scanner.corrupt(frame.offset, f"message on '{topic}' is not an object")
    return value


def read_attachments(path: Path | str, names: set[str] | None = None) -> dict[str, bytes]:
    """Attachments by name (the first of a repeated name), read linearly: works on unfinished files too."""
    out: dict[str, bytes] = {}
    with _Scanner(path) as scanner:
        for frame in scanner.frames():
            if frame.opcode == Opcode.DATA_END:
                break
            if frame.opcode != Opcode.ATTACHMENT:
                continue
            att: Attachment = scanner.parse(frame, Attachment.read)
            if (names is None or att.name in names) and att.name not in out:
                out[att.name] = bytes(att.data)
    return out


def _unique_name(names: dict[str, Any], name: str) -> str:
    if name not in names:
        return name
    n = 2
    while f"{name}#{n}" in names:
        n += 1
    return f"{name}#{n}"


def inspect(path: Path | str) -> LogInfo:
    """What a log holds and whether it was finished; reads it linearly (works on killed writers' files).

    The answer for the same bytes is remembered (a merged log's from the merge itself), see ``_INFO_CACHE``."""
    key = _file_key(Path(path))
    known = _INFO_CACHE.get(key) if key is not None else None
    if known is not None:
        return _copy(known, Path(path))
    counts: dict[int, int] = {}
    spans: dict[int, tuple[int, int]] = {}
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: list[str] = []
    chunk_count = 0
    start_ns: int | None = None
    end_ns: int | None = None
    with _Scanner(path) as scanner:
        in_data = True
        for frame in scanner.frames():
            op = frame.opcode
            if not in_data:
                continue  # summary section: only walked to find the footer
            if op == Opcode.DATA_END:
                in_data = False
                continue
            if op == Opcode.METADATA:
                record = scanner.parse(frame, Metadata.read)
                metadata[_unique_name(metadata, record.name)] = dict(record.metadata)
                continue
            if op == Opcode.ATTACHMENT:
                attachments.append(scanner.parse(frame, Attachment.read).name)
                continue
            if op == Opcode.CHUNK:
                chunk_count += 1
                records = scanner.chunk_records(frame)
            elif op == Opcode.MESSAGE:
                records = [scanner.message(frame)]
            elif op == Opcode.SCHEMA:
                records = [scanner.parse(frame, Schema.read)]
            elif op == Opcode.CHANNEL:
                records = [scanner.parse(frame, Channel.read)]
            else:
                continue
            for record in records:
                if isinstance(record, Message):
                    cid = record.channel_id
                    counts[cid] = counts.get(cid, 0) + 1
                    t = record.log_time
                    start_ns = t if start_ns is None else min(start_ns, t)
                    end_ns = t if end_ns is None else max(end_ns, t)
                    span = spans.get(cid)
                    spans[cid] = (t, t) if span is None else (min(span[0], t), max(span[1], t))
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Schema):
                    schemas[record.id] = record
        header = scanner.header
    info = LogInfo(
        path=scanner.path,
        complete=scanner.complete,
        size_bytes=scanner.size,
        valid_bytes=scanner.valid_end,
        truncated_at_byte=None if scanner.complete else scanner.truncated_at,
        profile=header.profile if header else "",
        library=header.library if header else "",
        topics=_topics(channels, schemas, counts, spans),
        message_count=sum(counts.values()),
        chunk_count=chunk_count,
        metadata=metadata,
        attachments=attachments,
        start_ns=start_ns,
        end_ns=end_ns,
    )
    _remember(info, key)
    return _copy(info, info.path)


def _topics(
    channels: dict[int, Channel], schemas: dict[int, Schema], counts: dict[int, int], spans: dict[int, tuple[int, int]]
) -> dict[str, TopicInfo]:
    """Per topic (channels of one topic added up, in the order the channels appear): counts and time spans."""
    topics: dict[str, TopicInfo] = {}
    for channel_id, channel in channels.items():
        schema = schemas.get(channel.schema_id)
        previous = topics.get(channel.topic)
        span = spans.get(channel_id)
        if previous is not None and previous.first_ns is not None and previous.last_ns is not None:
            span = (previous.first_ns, previous.last_ns) if span is None else (
                min(span[0], previous.first_ns), max(span[1], previous.last_ns))
        topics[channel.topic] = TopicInfo(
            topic=channel.topic,
            message_count=counts.get(channel_id, 0) + (previous.message_count if previous else 0),
            schema_name=schema.name if schema else "",
            schema_encoding=schema.encoding if schema else "",
            message_encoding=channel.message_encoding,
            first_ns=span[0] if span else None,
            last_ns=span[1] if span else None,
        )
    return topics


# What inspect() found for the last few files, by their content (size and CRC-32 of every byte, a few ms where
# inspecting takes tens): a flight's log is inspected by its summary and again by the sweep that flew it, and
# the merge already knows what its output holds. A file whose bytes changed is a new key, never a stale answer.
_INFO_CACHE: dict[tuple[int, int], LogInfo] = {}
_INFO_CACHE_SIZE = 4
_CRC_BLOCK = 1 << 20


def _file_key(path: Path) -> tuple[int, int] | None:
    crc, size = 0, 0
    try:
        with open(path, "rb") as f:
            while block := f.read(_CRC_BLOCK):
                crc = zlib.crc32(block, crc)
                size += len(block)
    except OSError:
        return None
    return size, crc


def _remember(info: LogInfo, key: tuple[int, int] | None) -> None:
    """Keep ``info`` under ``key`` (``_file_key`` of its file's bytes; None: not kept)."""
    if key is None:
        return
    _INFO_CACHE.pop(key, None)
    _INFO_CACHE[key] = info
    while len(_INFO_CACHE) > _INFO_CACHE_SIZE:
        del _INFO_CACHE[next(iter(_INFO_CACHE))]


def _copy(info: LogInfo, path: Path) -> LogInfo:
    """A caller's own copy of a remembered answer (what it changes stays its own), named as it asked."""
    metadata = {name: dict(values) for name, values in info.metadata.items()}
    return replace(info, path=path, topics=dict(info.topics), metadata=metadata, attachments=list(info.attachments))


# --------------------------------------------------------------------------------------------- merging


@dataclass
class _Part:
    """Pass 1 over one part: everything but the messages, plus where its chunks are."""

    index: int
    path: Path
    scanner: _Scanner | None = None
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[tuple[int, _Frame]] = field(default_factory=list)  # (message_start_time, frame)
    loose_messages: list[Message] = field(default_factory=list)
    metadata: list[_Frame] = field(default_factory=list)
    attachments: list[_Frame] = field(default_factory=list)
    error: str = ""
    complete: bool = False
    truncated_at: int | None = None
    size: int = 0
    valid_end: int = 0
    messages: int = 0
    first_ns: int | None = None
    last_ns: int | None = None


def _plan_part(index: int, path: Path) -> _Part:
    part = _Part(index=index, path=path)
    try:
        part.scanner = scanner = _Scanner(path)
    except LogError as exc:
        part.error = str(exc)
        return part
    part.size = scanner.size
    in_data = True
    try:
        for frame in scanner.frames():
            op = frame.opcode
            if not in_data:
                continue  # summary section: walked only to find the footer
            if op == Opcode.CHUNK:
                chunk = scanner.chunk(frame)
                for record in scanner.chunk_records(frame, chunk, messages=False):  # validates, finds channels
                    if isinstance(record, Schema):
                        part.schemas[record.id] = record
                    elif isinstance(record, Channel):
                        part.channels[record.id] = record
                part.chunks.append((chunk.message_start_time, frame))
            elif op == Opcode.MESSAGE:
                part.loose_messages.append(scanner.message(frame))
            elif op == Opcode.SCHEMA:
                schema = scanner.parse(frame, Schema.read)
                part.schemas[schema.id] = schema
            elif op == Opcode.CHANNEL:
                channel = scanner.parse(frame, Channel.read)
                part.channels[channel.id] = channel
            elif op == Opcode.METADATA:
                part.metadata.append(frame)
            elif op == Opcode.ATTACHMENT:
                part.attachments.append(frame)
            elif op == Opcode.DATA_END:
                in_data = False
    except LogError as exc:  # keep what came before the damage
        part.error = str(exc)
    part.header = scanner.header
    part.complete = scanner.complete and not part.error
    part.truncated_at = scanner.truncated_at
    part.valid_end = scanner.valid_end
    return part


def merge_logs(parts: list[Path], out: Path) -> Path:
    """One MCAP with every part's schemas, channels, metadata, attachments and messages in log-time order.

    Parts cut short are merged as far as they go; parts that cannot be read at all (missing, empty, not MCAP)
    are skipped. Either is recorded in the ``merge`` metadata record, with each part's profile (which process
    wrote it) and the times of its first and last message. Memory holds about one chunk per part.
    """
    out = Path(out)
    paths = [Path(p) for p in parts]
    if not paths:
        raise LogError("merge_logs: no parts given")
    if any(p.resolve() == out.resolve() for p in paths):
        raise LogError(f"merge_logs: output {out} is also one of the parts")
    plans = [_plan_part(i, p) for i, p in enumerate(paths)]
    try:
        if all(p.scanner is None for p in plans):
            raise LogError("merge_logs: no readable part: " + "; ".join(p.error for p in plans))
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".partial")
        try:
            with open(tmp, "wb") as stream:
                written = _write_merged(plans, stream)
            os.replace(tmp, out)
        finally:
            tmp.unlink(missing_ok=True)
        if written is not None:
            _remember(written.info(out), _file_key(out))
    finally:
        for plan in plans:
            if plan.scanner is not None:
                plan.scanner.close()
    return out


@dataclass
class _Written:
    """What the merge wrote, as inspect() would read it back (so the summary does not have to)."""

    profile: str
    chunk_count: int
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    counts: dict[int, int]
    spans: dict[int, tuple[int, int]]
    metadata: dict[str, dict[str, str]]
    attachments: list[str]

    def info(self, path: Path) -> LogInfo:
        size = path.stat().st_size
        starts = [span[0] for span in self.spans.values()]
        ends = [span[1] for span in self.spans.values()]
        return LogInfo(path=path, complete=True, size_bytes=size, valid_bytes=size, truncated_at_byte=None,
                       profile=self.profile, library=MERGE_LIBRARY,
                       topics=_topics(self.channels, self.schemas, self.counts, self.spans),
                       message_count=sum(self.counts.values()), chunk_count=self.chunk_count,
                       metadata=self.metadata, attachments=self.attachments,
                       start_ns=min(starts) if starts else None, end_ns=max(ends) if ends else None)


def _write_merged(plans: list[_Part], stream: BinaryIO) -> _Written | None:
    """Write the merged file; what it holds, or None where the writer's statistics are not known."""
    readable = [p for p in plans if p.scanner is not None]
    profile = next((p.header.profile for p in readable if p.header is not None), "")
    writer = McapWriter(stream, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
    writer.start(profile=profile, library=MERGE_LIBRARY)
    written_schemas: dict[int, Schema] = {}
    written_channels: dict[int, Channel] = {}
    metadata_names: dict[str, dict[str, str]] = {}
    attachment_names: list[str] = []

    schema_ids: dict[tuple[str, str, bytes], int] = {}
    channel_ids: dict[tuple[str, str, int, tuple[tuple[str, str], ...]], int] = {}
    channel_map: dict[tuple[int, int], int] = {}  # (part, channel id in the part) -> id in the output
    for plan in readable:
        for old_id, channel in plan.channels.items():
            new_schema = 0
            schema = plan.schemas.get(channel.schema_id)
            if schema is not None:
                skey = (schema.name, schema.encoding, schema.data)
                if skey not in schema_ids:
                    schema_ids[skey] = writer.register_schema(schema.name, schema.encoding, schema.data)
                    written_schemas[schema_ids[skey]] = Schema(
                        id=schema_ids[skey], data=schema.data, encoding=schema.encoding, name=schema.name
                    )
                new_schema = schema_ids[skey]
            ckey = (
                channel.topic,
                channel.message_encoding,
                new_schema,
                tuple(sorted(channel.metadata.items())),
            )
            if ckey not in channel_ids:
                channel_ids[ckey] = writer.register_channel(
                    channel.topic, channel.message_encoding, new_schema, dict(channel.metadata)
                )
                written_channels[channel_ids[ckey]] = Channel(
                    id=channel_ids[ckey], topic=channel.topic, message_encoding=channel.message_encoding,
                    metadata=dict(channel.metadata), schema_id=new_schema,
                )
            channel_map[(plan.index, old_id)] = channel_ids[ckey]

    for plan in readable:
        assert plan.scanner is not None
        for frame in plan.metadata:
            meta: Metadata = plan.scanner.parse(frame, Metadata.read)
            writer.add_metadata(meta.name, dict(meta.metadata))
            metadata_names[_unique_name(metadata_names, meta.name)] = dict(meta.metadata)
        for frame in plan.attachments:
            att: Attachment = plan.scanner.parse(frame, Attachment.read)
            writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
            attachment_names.append(att.name)

    # k-way merge: a chunk enters the heap at its first message time and is opened when it is the earliest
    # thing left, so messages come out in log-time order with only overlapping chunks in memory; ties keep
    # part order, then file order.
    heap: list[tuple[int, int, int, Any]] = []
    counter = 0
    for plan in readable:
        for start, frame in plan.chunks:
            heap.append((start, plan.index, counter, frame))
            counter += 1
        for message in plan.loose_messages:
            heap.append((message.log_time, plan.index, counter, message))
            counter += 1
    heapq.heapify(heap)
    by_index = {p.index: p for p in readable}
    counts: dict[int, int] = {}
    spans: dict[int, tuple[int, int]] = {}
    while heap:
        _, index, _, item = heapq.heappop(heap)
        plan = by_index[index]
        if isinstance(item, _Frame):
            assert plan.scanner is not None
            for record in plan.scanner.chunk_records(item):
                if isinstance(record, Message):
                    heapq.heappush(heap, (record.log_time, index, counter, record))
                    counter += 1
            continue
        new_channel = channel_map.get((index, item.channel_id))
        if new_channel is None:
            plan.error = plan.error or f"messages on unknown channel {item.channel_id} dropped"
            continue
        t = item.log_time
        writer.add_message(new_channel, t, item.data, item.publish_time, item.sequence)
        counts[new_channel] = counts.get(new_channel, 0) + 1
        span = spans.get(new_channel)
        spans[new_channel] = (t, t) if span is None else (min(span[0], t), max(span[1], t))
        plan.messages += 1
        if plan.first_ns is None:
            plan.first_ns = item.log_time
        plan.last_ns = item.log_time

    merge_record = _merge_record(plans)
    writer.add_metadata(MERGE_METADATA, merge_record)
    metadata_names[_unique_name(metadata_names, MERGE_METADATA)] = merge_record
    writer.finish()
    stats = getattr(writer, "_stats", None) if writer.lean else None
    if stats is None:
        return None
    return _Written(profile, stats.chunk_count, written_schemas, written_channels, counts, spans, metadata_names,
                    attachment_names)


def _merge_record(plans: list[_Part]) -> dict[str, str]:
    record: dict[str, str] = {
        "parts": str(len(plans)),
        "complete": str(all(p.complete and not p.error for p in plans)).lower(),
    }
    for plan in plans:
        key = f"part{plan.index}"
        record[f"{key}.path"] = str(plan.path)
        record[f"{key}.complete"] = str(plan.complete).lower()
        record[f"{key}.messages"] = str(plan.messages)
        if plan.header is not None:
            record[f"{key}.profile"] = plan.header.profile
        if plan.first_ns is not None and plan.last_ns is not None:
            record[f"{key}.start_ns"] = str(plan.first_ns)
            record[f"{key}.end_ns"] = str(plan.last_ns)
        if plan.truncated_at is not None and not plan.complete:
            record[f"{key}.truncated_at_byte"] = str(plan.truncated_at)
            record[f"{key}.bytes_lost"] = str(plan.size - plan.valid_end)
        if plan.error:
            record[f"{key}.error"] = plan.error
        if not plan.complete:
            _log.warning("merging %s: part is %s", plan.path, plan.error or "unfinished")
    return record

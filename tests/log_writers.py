"""Small autopilot logs written from known signals, for the identification readers' tests.

Each writer produces the file format byte for byte as the autopilot (or a ground station) would, from the
published layouts, not through the reader under test: PX4 ULog (docs "ULog File Format", version 1),
ArduPilot DataFlash (.bin: FMT records, then data records; the format characters of pymavlink's DFReader),
and MAVLink telemetry logs (.tlog: 8-byte big-endian µs wall stamp, then one MAVLink 2 packet).
"""

from __future__ import annotations

import heapq
import struct
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav2

# ------------------------------------------------------------------------------------------------ ULog
ULOG_MAGIC = b"ULog\x01\x12\x35"
ULOG_SYNC = b"\x2f\x73\x13\x20\x25\x0c\xbb\x12"
_ULOG_TYPES = {
    np.dtype(np.float32): "float", np.dtype(np.float64): "double", np.dtype(np.uint64): "uint64_t",
    np.dtype(np.int64): "int64_t", np.dtype(np.uint32): "uint32_t", np.dtype(np.int32): "int32_t",
    np.dtype(np.uint16): "uint16_t", np.dtype(np.int16): "int16_t", np.dtype(np.uint8): "uint8_t",
    np.dtype(np.int8): "int8_t", np.dtype(np.bool_): "bool",
}


def _ulog_msg(msg_type: str, payload: bytes) -> bytes:
    """A ULog message: uint16 size, uint8 type, payload."""
    return struct.pack("<HB", len(payload), ord(msg_type)) + payload


def _ulog_key_value(type_name: str, key: str, value: bytes) -> bytes:
    key_bytes = f"{type_name} {key}".encode()
    return struct.pack("<B", len(key_bytes)) + key_bytes + value


def write_ulog(
    path: str | Path,
    topics: Mapping[str, Mapping[str, np.ndarray]],
    params: Mapping[str, float | int],
    *,
    changed_params: Sequence[tuple[int, str, float | int]] = (),
    start_us: int = 0,
) -> Path:
    """A ULog v1: header, flag bits 'B', info 'I', formats 'F', parameters 'P', subscriptions 'A', then data 'D'
    in timestamp order (and a changed parameter 'P' where its timestamp falls).

    ``topics``: per topic, its fields as arrays of one length, ``timestamp`` (µs) among them; a (n, k) array is
    the field ``type[k] name`` (PX4's q[4], thrust_body[3]); the numpy dtype gives the ULog type.
    A float parameter is ``float``, an int ``int32_t``."""
    out = bytearray(ULOG_MAGIC + struct.pack("<BQ", 1, start_us))
    out += _ulog_msg("B", bytes(8) + bytes(8) + struct.pack("<3Q", 0, 0, 0))  # no flags, no appended data
    out += _ulog_msg("I", _ulog_key_value("char[3]", "sys_name", b"PX4"))
    layouts: list[tuple[str, np.dtype]] = []
    for name, fields in topics.items():
        columns = {"timestamp": np.asarray(fields["timestamp"], dtype=np.uint64)}
        columns |= {k: np.asarray(v) for k, v in fields.items() if k != "timestamp"}
        defs, dtype_fields = [], []
        for field, arr in columns.items():
            ulog_type = _ULOG_TYPES[arr.dtype]
            if arr.ndim == 2:
                defs.append(f"{ulog_type}[{arr.shape[1]}] {field}")
                dtype_fields.append((field, arr.dtype.newbyteorder("<"), (arr.shape[1],)))
            else:
                defs.append(f"{ulog_type} {field}")
                dtype_fields.append((field, arr.dtype.newbyteorder("<")))
        out += _ulog_msg("F", f"{name}:{';'.join(defs)};".encode())
        dtype = np.dtype(dtype_fields)
        layouts.append((name, dtype))
    for key, value in params.items():
        out += _ulog_msg("P", _ulog_param(key, value))
    records: list[list[tuple[int, int, bytes]]] = []
    for msg_id, (name, fields) in enumerate(topics.items()):
        dtype = layouts[msg_id][1]
        out += _ulog_msg("A", struct.pack("<BH", 0, msg_id) + name.encode())
        rows = np.zeros(len(fields["timestamp"]), dtype=dtype)
        for field in dtype.names:
            rows[field] = np.asarray(fields[field])
        raw = rows.tobytes()
        size = dtype.itemsize
        stamps = rows["timestamp"].tolist()
        head = struct.pack("<H", msg_id)
        records.append([(t, 0, _ulog_msg("D", head + raw[i * size : (i + 1) * size])) for i, t in enumerate(stamps)])
    changes = [(int(t), 1, _ulog_msg("P", _ulog_param(k, v))) for t, k, v in changed_params]
    out += _ulog_msg("S", ULOG_SYNC)
    for _t, _order, msg in heapq.merge(*records, sorted(changes), key=lambda r: (r[0], r[1])):
        out += msg
    p = Path(path)
    p.write_bytes(bytes(out))
    return p


def _ulog_param(key: str, value: float | int) -> bytes:
    if isinstance(value, int | np.integer) and not isinstance(value, bool):
        return _ulog_key_value("int32_t", key, struct.pack("<i", int(value)))
    return _ulog_key_value("float", key, struct.pack("<f", float(value)))


# ------------------------------------------------------------------------------------------- DataFlash
DF_HEAD = b"\xa3\x95"
DF_FMT_TYPE = 128
# (type id, format, columns) as ArduCopter 4.7 logs them (read from a SITL log's FMT records)
DF_FORMATS: dict[str, tuple[int, str, str]] = {
    "ATT": (72, "QffffffB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,AEKF"),
    # GUIDED's received attitude targets: deg, deg/s, thrust 0..1, m/s (FMTU "s-dddkkk-n"); Type 6 = Angle
    "GUIA": (11, "QBffffffff", "TimeUS,Type,Roll,Pitch,Yaw,RollRt,PitchRt,YawRt,Thrust,ClimbRt"),
    "CTUN": (0, "Qffffffefffhh", "TimeUS,ThI,ABst,ThO,ThH,DAlt,Alt,BAlt,DSAlt,SAlt,TAlt,DCRt,CRt"),
    "XKF1": (44, "QBccCfffffffccce", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH"),
    "NKF1": (34, "QBccCfffffffccce", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH"),
    "POS": (74, "QLLfff", "TimeUS,Lat,Lng,Alt,RelHomeAlt,RelOriginAlt"),
    "PARM": (32, "QNff", "TimeUS,Name,Value,Default"),
    "EV": (181, "QB", "TimeUS,Id"),
    "ARM": (186, "QBIBB", "TimeUS,ArmState,ArmChecks,Forced,Method"),
    "MODE": (120, "QMBB", "TimeUS,Mode,ModeNum,Rsn"),
    "MSG": (59, "QZ", "TimeUS,Message"),
}
# format character -> struct code and the factor a value is stored multiplied by (DFReader.FORMAT_TO_STRUCT)
_DF_CHARS: dict[str, tuple[str, float | None]] = {
    "b": ("b", None), "B": ("B", None), "h": ("h", None), "H": ("H", None), "i": ("i", None), "I": ("I", None),
    "f": ("f", None), "d": ("d", None), "q": ("q", None), "Q": ("Q", None), "M": ("b", None),
    "n": ("4s", None), "N": ("16s", None), "Z": ("64s", None),
    "c": ("h", 100.0), "C": ("H", 100.0), "e": ("i", 100.0), "E": ("I", 100.0), "L": ("i", 1e7),
}


def _df_struct(fmt: str) -> struct.Struct:
    return struct.Struct("<" + "".join(_DF_CHARS[c][0] for c in fmt))


def _df_fmt_record(type_id: int, name: str, fmt: str, columns: str) -> bytes:
    length = 3 + _df_struct(fmt).size
    body = struct.pack("<BB4s16s64s", type_id, length, name.encode(), fmt.encode(), columns.encode())
    return DF_HEAD + bytes([DF_FMT_TYPE]) + body


def _df_value(char: str, value: Any) -> Any:
    if char in "nNZ":
        return str(value).encode()
    scale = _DF_CHARS[char][1]
    if scale is not None:
        return round(float(value) * scale)
    if char in "fd":
        return float(value)
    return int(value)


def write_dataflash(
    path: str | Path,
    messages: Mapping[str, Mapping[str, Sequence[Any] | np.ndarray]],
    params: Mapping[str, float],
    *,
    params_time_us: int = 0,
) -> Path:
    """A DataFlash .bin: FMT's own FMT (type 128), an FMT per message used, PARM records at ``params_time_us``,
    then the ``messages`` (per name: columns of one length, TimeUS among them; columns not given are 0) in
    TimeUS order. Names and layouts are ArduCopter 4.7's (``DF_FORMATS``)."""
    out = bytearray(_df_fmt_record(DF_FMT_TYPE, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"))
    for name in dict.fromkeys(["PARM", *messages]):
        type_id, fmt, columns = DF_FORMATS[name]
        out += _df_fmt_record(type_id, name, fmt, columns)
    rows: list[tuple[int, int, bytes]] = []
    seq = 0

    def add(name: str, values: Mapping[str, Any]) -> None:
        nonlocal seq
        type_id, fmt, columns = DF_FORMATS[name]
        packed = _df_struct(fmt).pack(
            *(_df_value(c, values.get(col, 0)) for c, col in zip(fmt, columns.split(","), strict=True))
        )
        rows.append((int(values["TimeUS"]), seq, DF_HEAD + bytes([type_id]) + packed))
        seq += 1

    for key, value in params.items():
        add("PARM", {"TimeUS": params_time_us, "Name": key, "Value": value, "Default": value})
    for name, cols in messages.items():
        n = len(cols["TimeUS"])
        for i in range(n):
            add(name, {col: vals[i] for col, vals in cols.items()})
    for _t, _seq, record in sorted(rows, key=lambda r: (r[0], r[1])):
        out += record
    p = Path(path)
    p.write_bytes(bytes(out))
    return p


# ------------------------------------------------------------------------------------------------ tlog
AUTOPILOT = (1, 1)  # the vehicle's system and component id
COMPANION = (1, 191)  # MAV_COMP_ID_ONBOARD_COMPUTER on the vehicle's system


def write_tlog(path: str | Path, messages: Iterable[tuple[float, Any] | tuple[float, Any, tuple[int, int]]]) -> Path:
    """A telemetry log: per ``(wall_s, message[, (system, component)])`` (default: the autopilot), the 8-byte
    big-endian µs wall stamp and the message as a MAVLink 2 packet (ardupilotmega dialect), one sequence
    number counter per sender."""
    encoders: dict[tuple[int, int], mav2.MAVLink] = {}
    out = bytearray()
    for item in messages:
        wall_s, msg = item[0], item[1]
        src = item[2] if len(item) > 2 else AUTOPILOT
        enc = encoders.setdefault(src, mav2.MAVLink(None, srcSystem=src[0], srcComponent=src[1]))
        out += struct.pack(">Q", round(wall_s * 1e6)) + msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256  # pack() alone does not count, as send() would
    p = Path(path)
    p.write_bytes(bytes(out))
    return p

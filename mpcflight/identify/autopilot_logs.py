"""An autopilot's own flight logs -> ``FlightSeries``: PX4 ULog, ArduPilot DataFlash, MAVLink telemetry logs.

These logs hold what the identification needs whoever flew the vehicle (the companion, a pilot, the
autopilot's own modes): the attitude setpoint and collective thrust the attitude loop was given, the attitude
that followed, and the estimator's position and velocity. Everything leaves here in the companion's frames
and units (``mpcflight.identify.series``): Euler Z-Y-X of FLU -> ENU in rad, ENU metres, thrust 0..1 as the
attitude loop takes it, seconds on the autopilot's boot clock.

A file that cannot be used raises ``IdentifyError`` naming the file and what is missing or corrupt: the
parsers (pyulog, pymavlink) see untrusted bytes, so anything they raise becomes that error, and what they
print about corruption is kept off the terminal. A log cut short (a crash, a pulled battery) is still read up
to where it ends; only a log without the signals the fits need is refused.

Where the attitude command comes from (``FlightSeries`` has no field for it; the readers' docstrings say):
a PX4 ULog's vehicle_attitude_setpoint; a telemetry log's SET_ATTITUDE_TARGET (a companion's), else
ATTITUDE_TARGET; a DataFlash log's GUIA (the SET_ATTITUDE_TARGET ArduCopter received in GUIDED, before its
input shaping) where a companion's targets were arriving, else ATT.DesRoll/DesPitch/DesYaw (after the
shaping: the inner loop only).
"""

from __future__ import annotations

import contextlib
import io
import itertools
import math
import struct
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink import DFReader, mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pyulog import ULog

from companion.link.measurements import (
    MeasurementError,
    PositionMeasurement,
    VelocityMeasurement,
    from_attitude,
    from_attitude_quaternion,
    from_local_position_ned,
)
from flightcore.frames import ned_to_enu
from mpcflight.identify.series import (
    FlightSeries,
    IdentifyError,
    Signal,
    align_yaw,
    att_flu_enu_from_euler_frd_ned,
    att_flu_enu_from_q_frd_ned,
)

FLYING_THRUST = 0.05  # above idle: a collective this low does not hold a multicopter in the air
TAKEOFF_CLIMB_M = 0.2  # DataFlash without land-detector events: airborne once this far above the start


def _signal(path: Path, t_s: np.ndarray, values: np.ndarray, what: str) -> Signal:
    """The finite samples as a Signal; IdentifyError naming the log and the field if there are none."""
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(values, dtype=float)
    if len(t) == 0 or not (np.isfinite(t) & np.all(np.isfinite(v.reshape(len(t), -1)), axis=1)).any():
        raise IdentifyError(f"{path}: {what} has no usable samples")
    return Signal(t, v)


def _attitude_signal(path: Path, t_s: np.ndarray, att_rad: np.ndarray, what: str) -> Signal:
    """An attitude with its yaw unwrapped (a turn through +-pi must not look like a 2 pi step)."""
    sig = _signal(path, t_s, att_rad, what)
    values = sig.values.copy()
    values[:, 2] = np.unwrap(values[:, 2])
    return Signal(sig.t_s, values)


def _hold(t_events_s: np.ndarray, values: np.ndarray, t_s: np.ndarray, initial: bool) -> np.ndarray:
    """A logged state (each value holds until the next one) at the instants ``t_s``; ``initial`` before the first."""
    t_events_s = np.asarray(t_events_s, dtype=float)
    values = np.asarray(values, dtype=bool)
    if len(t_events_s) == 0:
        return np.full(len(t_s), initial)
    order = np.argsort(t_events_s, kind="stable")
    idx = np.searchsorted(t_events_s[order], t_s, side="right") - 1
    return np.where(idx >= 0, values[order][np.clip(idx, 0, None)], initial)


def _all_hold(
    states: Sequence[tuple[np.ndarray, np.ndarray, bool]], *ends: np.ndarray
) -> tuple[tuple[float, float], ...]:
    """The spans in which every condition holds: each ``(event times, state after each, state before the
    first)``, held between its events, on one grid of all their times."""
    grid = _grid(*(st[0] for st in states), *ends)
    flying = np.ones(len(grid), dtype=bool)
    for t_ev, state, initial in states:
        flying &= _hold(t_ev, state, grid, initial)
    return _spans(grid, flying)


def _spans(t_s: np.ndarray, mask: np.ndarray) -> tuple[tuple[float, float], ...]:
    """Runs of True of a state sampled at ``t_s`` (ascending); a run lasts until the next sample that is False."""
    m = np.asarray(mask, dtype=bool)
    if len(m) == 0 or not m.any():
        return ()
    edges = np.diff(np.concatenate(([0], m.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    spans = []
    for i0, i1 in zip(starts, ends, strict=True):
        t0, t1 = float(t_s[i0]), float(t_s[min(i1, len(t_s) - 1)])
        if t1 > t0:
            spans.append((t0, t1))
    return tuple(spans)


def _grid(*times: np.ndarray) -> np.ndarray:
    parts = [np.asarray(t, dtype=float).ravel() for t in times if t is not None and len(t)]
    return np.unique(np.concatenate(parts)) if parts else np.zeros(0)


def _end_s(*signals: Signal) -> np.ndarray:
    """The last instant any signal has (a state still true there lasts to the end of the log)."""
    ends = [float(s.t_s[-1]) for s in signals if len(s)]
    return np.array([max(ends)]) if ends else np.zeros(0)


def _param_float(value: Any) -> float:
    """A parameter as a float; a float32 by its shortest decimal (0.39, not 0.38999998569)."""
    if isinstance(value, np.floating | float) and np.float32(value) == value:
        return float(str(np.float32(value)))
    return float(value)


def _velocity(path: Path, t_s: np.ndarray | None, vel_enu_mps: np.ndarray | None, pos: Signal) -> Signal:
    """The logged velocity; where the log has none (all unknown, or no such field), the position's derivative."""
    if t_s is not None and vel_enu_mps is not None and len(t_s):
        v = np.asarray(vel_enu_mps, dtype=float).reshape(len(t_s), -1)
        if np.all(np.isfinite(v), axis=1).any():
            return Signal(t_s, v)
    if len(pos) < 2:
        raise IdentifyError(f"{path}: no velocity, and too few positions to differentiate")
    return Signal(pos.t_s, np.gradient(pos.values, pos.t_s, axis=0))


def _existing_file(path: str | Path, kind: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise IdentifyError(f"{p}: no such {kind} file")
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise IdentifyError(f"{p}: cannot read the {kind} file ({exc})") from None
    if size == 0:
        raise IdentifyError(f"{p}: empty file, not a {kind}")
    return p


@contextlib.contextmanager
def _quiet() -> Iterator[io.StringIO]:
    """pyulog and pymavlink print what they find wrong in a file; it goes into the error, not the terminal."""
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured), contextlib.redirect_stderr(captured):
        yield captured


def _said(captured: io.StringIO) -> str:
    lines = [line.strip() for line in captured.getvalue().splitlines() if line.strip()]
    return f" ({lines[0]})" if lines else ""


# ---------------------------------------------------------------------------------------------- PX4 ULog
_ULOG_TOPICS = (
    "vehicle_attitude_setpoint",
    "vehicle_attitude",
    "vehicle_local_position",
    "vehicle_status",
    "vehicle_land_detected",
)
_PX4_ARMING_STATE_ARMED = 2


def read_ulog(path: str | Path) -> FlightSeries:
    """A PX4 ULog (.ulg): commands from vehicle_attitude_setpoint, attitude from vehicle_attitude, position and
    velocity from vehicle_local_position; flying while armed and not landed."""
    p = _existing_file(path, "ULog")
    try:
        with _quiet() as said:
            ulog = ULog(str(p), list(_ULOG_TOPICS), disable_str_exceptions=True)
    except Exception as exc:  # any parser failure on untrusted bytes is "not a readable ULog"
        raise IdentifyError(f"{p}: not a readable ULog: {exc}") from None
    corrupt = f"; pyulog found the file corrupt{_said(said)}" if ulog.file_corruption else ""

    topics: dict[str, dict[str, np.ndarray]] = {}
    for data in sorted(ulog.data_list, key=lambda d: d.multi_id):  # instance 0 (the lowest) of each topic
        topics.setdefault(data.name, data.data)

    def topic(name: str, fields: Sequence[str], what: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        data = topics.get(name)
        if data is None:
            raise IdentifyError(f"{p}: no {name} topic in the log ({what}){corrupt}")
        missing = [f for f in ("timestamp", *fields) if f not in data]
        if missing:
            raise IdentifyError(f"{p}: {name} lacks the field(s) {', '.join(missing)} ({what}){corrupt}")
        stamp_us = np.asarray(data["timestamp"], dtype=np.uint64)
        keep = stamp_us > 0  # an unset stamp is not an instant
        return stamp_us[keep].astype(np.float64) * 1e-6, {f: np.asarray(v)[keep] for f, v in data.items()}

    q_fields = [f"q_d[{i}]" for i in range(4)]
    sp = topics.get("vehicle_attitude_setpoint", {})
    thrust_field = "thrust_body[2]" if "thrust_body[2]" in sp or "thrust" not in sp else "thrust"  # PX4 < 1.10
    t_sp, sp = topic("vehicle_attitude_setpoint", [*q_fields, thrust_field], "the attitude setpoint")
    q_sp = np.column_stack([sp[f] for f in q_fields])
    thrust = -sp[thrust_field].astype(float) if thrust_field == "thrust_body[2]" else sp[thrust_field].astype(float)

    t_att, att = topic("vehicle_attitude", [f"q[{i}]" for i in range(4)], "the measured attitude")
    q_att = np.column_stack([att[f"q[{i}]"] for i in range(4)])

    t_pos, lpos = topic("vehicle_local_position", ["x", "y", "z", "vx", "vy", "vz"], "position and velocity")
    pos_ned_m = np.column_stack([lpos[k].astype(float) for k in ("x", "y", "z")])
    vel_ned_mps = np.column_stack([lpos[k].astype(float) for k in ("vx", "vy", "vz")])
    for valid, columns, arr in (("xy_valid", [0, 1], pos_ned_m), ("z_valid", [2], pos_ned_m),
                                ("v_xy_valid", [0, 1], vel_ned_mps), ("v_z_valid", [2], vel_ned_mps)):
        if valid in lpos:  # the estimator's "not known": drop, never fit against it
            arr[np.ix_(lpos[valid] == 0, columns)] = np.nan

    att_sig = _attitude_signal(p, t_att, att_flu_enu_from_q_frd_ned(q_att), "vehicle_attitude.q")
    att_cmd = _attitude_signal(p, t_sp, att_flu_enu_from_q_frd_ned(q_sp), "vehicle_attitude_setpoint.q_d")
    att_cmd = align_yaw(att_cmd, att_sig)
    thrust_cmd = _signal(p, t_sp, thrust, f"vehicle_attitude_setpoint.{thrust_field}")
    pos = _signal(p, t_pos, ned_to_enu(pos_ned_m), "vehicle_local_position.x/y/z")
    vel = _velocity(p, t_pos, ned_to_enu(vel_ned_mps), pos)

    params = {str(k): _param_float(v) for k, v in ulog.initial_parameters.items()}
    for _t, name, value in ulog.changed_parameters:
        params[str(name)] = _param_float(value)

    end = _end_s(att_cmd, att_sig, pos)
    status, land = topics.get("vehicle_status"), topics.get("vehicle_land_detected")
    states: list[tuple[np.ndarray, np.ndarray, bool]] = []  # (times, state, before the first)
    if status is not None and "arming_state" in status:
        t_st, st = topic("vehicle_status", ["arming_state"], "arming")
        states.append((t_st, st["arming_state"] == _PX4_ARMING_STATE_ARMED, False))
    if land is not None and "landed" in land:
        t_ld, ld = topic("vehicle_land_detected", ["landed"], "land detector")
        states.append((t_ld, ld["landed"] == 0, False))
    else:
        states.append((thrust_cmd.t_s, thrust_cmd.values > FLYING_THRUST, False))
    flying = _all_hold(states, end)

    return FlightSeries(
        source=str(p),
        log_format="ulog",
        autopilot="px4",
        att_cmd_rad=att_cmd,
        thrust_cmd=thrust_cmd,
        att_rad=att_sig,
        pos_enu_m=pos,
        vel_enu_mps=vel,
        flying=flying,
        params=params,
    )


# ---------------------------------------------------------------------------------------- ArduPilot .bin
# DataFlash format characters -> numpy type and the scale pymavlink's DFReader applies (FORMAT_TO_STRUCT)
_DF_TYPES: dict[str, tuple[Any, float | None]] = {
    "a": (("<i2", (32,)), None), "b": ("<i1", None), "B": ("<u1", None), "h": ("<i2", None), "H": ("<u2", None),
    "i": ("<i4", None), "I": ("<u4", None), "f": ("<f4", None), "d": ("<f8", None), "g": ("<f2", None),
    "q": ("<i8", None), "Q": ("<u8", None), "M": ("<i1", None), "n": ("S4", None), "N": ("S16", None),
    "Z": ("S64", None), "c": ("<i2", 100.0), "C": ("<u2", 100.0), "e": ("<i4", 100.0), "E": ("<u4", 100.0),
    "L": ("<i4", 1e7),
}
_DF_MESSAGES = ("ATT", "CTUN", "GUIA", "XKF1", "NKF1", "POS", "GPS", "PARM", "EV", "ARM")
GUIA_MIN_RECORDS = 50  # fewer guided attitude targets than this: a log flown on ATT's own setpoints
GUIA_GAP_S = 0.5  # targets further apart than this are no longer "arriving": the stretch ends
_GUID_THRUST_AS_THRUST = 8  # GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET.thrust is a thrust, not a climb rate
# AP_Logger LogEvent ids
_EV_ARMED, _EV_DISARMED, _EV_LAND_COMPLETE, _EV_NOT_LANDED = 10, 11, 18, 28


def _dataflash_index(path: Path) -> tuple[dict[str, Any], dict[str, list[int]]]:
    """pymavlink's DataFlash indexer and FMT parser: the formats and every record's offset.

    Its Python indexer, not the C one (dfindexer), which printf()s every bad byte of a corrupt log straight to
    the process's stdout, past any redirection (0.5 s for a 29 MB log instead of 0.05 s)."""
    class _Index(DFReader.DFReader_binary):
        def init_arrays_fast(self, progress_callback: Any = None) -> None:
            self.init_arrays(progress_callback=progress_callback)

        def init_clock(self) -> None:  # its search for a GPS time base parses every record in Python; unneeded
            self.clock = None

    reader = _Index(str(path), zero_time_base=True)
    try:
        formats = {name: reader.formats[type_id] for name, type_id in reader.name_to_id.items()}
        offsets = {name: list(reader.offsets[type_id]) for name, type_id in reader.name_to_id.items()}
    finally:
        reader.close()
    return formats, offsets


def _dataflash_table(raw: bytes, fmt: Any, offsets: list[int]) -> dict[str, np.ndarray]:
    """All records of one message type as columns (numbers scaled as pymavlink scales them, strings decoded)."""
    body = int(fmt.len) - 3
    chars = str(fmt.format)
    columns = list(fmt.columns)
    if len(chars) != len(columns) or any(c not in _DF_TYPES for c in chars):
        raise ValueError(f"FMT of {fmt.name} is inconsistent ({chars!r} for {len(columns)} columns)")
    dtype = np.dtype([(name, _DF_TYPES[c][0]) for name, c in zip(columns, chars, strict=True)])
    if dtype.itemsize != body:
        raise ValueError(f"FMT of {fmt.name} says {body} bytes, its format {chars!r} takes {dtype.itemsize}")
    starts = [o + 3 for o in offsets if o + 3 + body <= len(raw)]  # a record cut off at the end is dropped
    records = np.frombuffer(b"".join(raw[s : s + body] for s in starts), dtype=dtype)
    table: dict[str, np.ndarray] = {}
    for name, c in zip(columns, chars, strict=True):
        col = records[name]
        if c in "nNZ":
            table[name] = np.array([b.split(b"\0", 1)[0].decode("utf-8", "replace") for b in col], dtype=object)
        elif c == "a":
            table[name] = col.astype(float)
        else:
            scale = _DF_TYPES[c][1]
            table[name] = col.astype(float) / scale if scale else col.astype(float)
    return table


def read_dataflash(path: str | Path) -> FlightSeries:
    """An ArduPilot DataFlash log (.bin): commands from GUIA where a companion's SET_ATTITUDE_TARGETs were
    arriving in GUIDED, else from ATT (DesRoll/DesPitch/DesYaw) and CTUN.ThI; attitude from ATT, position and
    velocity from XKF1 (EKF3 core 0; NKF1, then POS/GPS if absent); flying while armed, between the land
    detector's NOT_LANDED and LAND_COMPLETE events, with the motors above idle (and, with GUIA, while its
    targets arrive).

    ATT.Des* is ArduCopter's attitude target after its input shaping (ATC_INPUT_TC, the accel limits): a fit
    against it finds only the inner loop (tau ~0.01 s). GUIA (``_dataflash_guided_targets``) is the target
    as received, what a companion's setpoint meets; it is used when the log has at least
    ``GUIA_MIN_RECORDS`` of them, and then the command is GUIA's alone and ``flying`` only the stretches in
    which they arrived (no gap over ``GUIA_GAP_S``). The thrust is GUIA's where it carries one (GUID_OPTIONS
    bit 3), elsewhere CTUN.ThI.

    CTUN.ThI is the throttle the attitude controller is given (in GUIDED with GUID_OPTIONS bit 3: the
    SET_ATTITUDE_TARGET thrust itself); ThO is that after the angle boost and the motors' filter (ThO is used
    only where a log has no ThI)."""
    p = _existing_file(path, "DataFlash log")
    try:
        with _quiet() as said:
            formats, offsets = _dataflash_index(p)
        raw = p.read_bytes()
    except Exception as exc:  # any parser failure on untrusted bytes is "not a readable DataFlash log"
        raise IdentifyError(f"{p}: not a readable DataFlash log: {exc}") from None
    if not formats or not any(offsets.values()):
        raise IdentifyError(f"{p}: not a DataFlash log: no FMT records{_said(said)}")

    tables: dict[str, dict[str, np.ndarray]] = {}
    for name in _DF_MESSAGES:
        if name in formats and offsets.get(name):
            try:
                tables[name] = _dataflash_table(raw, formats[name], offsets[name])
            except (ValueError, TypeError) as exc:
                raise IdentifyError(f"{p}: corrupt {name} records: {exc}") from None

    def table(name: str, fields: Sequence[str], what: str) -> dict[str, np.ndarray]:
        tab = tables.get(name)
        if tab is None or not len(tab.get("TimeUS", ())):
            raise IdentifyError(f"{p}: no {name} messages in the log ({what})")
        missing = [f for f in ("TimeUS", *fields) if f not in tab]
        if missing:
            raise IdentifyError(f"{p}: {name} lacks the field(s) {', '.join(missing)} ({what})")
        return tab

    att = table("ATT", ["DesRoll", "DesPitch", "DesYaw", "Roll", "Pitch", "Yaw"], "the attitude setpoint")
    t_att = att["TimeUS"] * 1e-6
    meas_rad = np.radians(np.column_stack([att["Roll"], att["Pitch"], att["Yaw"]]))
    att_sig = _attitude_signal(p, t_att, att_flu_enu_from_euler_frd_ned(meas_rad), "ATT.Roll/Pitch/Yaw")

    ctun = tables.get("CTUN", {})
    thrust_field = "ThI" if "ThI" in ctun or "ThO" not in ctun else "ThO"
    ctun = table("CTUN", [thrust_field], "the collective thrust")
    t_ctun, thrust_ctun = ctun["TimeUS"] * 1e-6, ctun[thrust_field]

    params: dict[str, float] = {}
    if "PARM" in tables and {"Name", "Value"} <= tables["PARM"].keys():
        for name, value in zip(tables["PARM"]["Name"], tables["PARM"]["Value"], strict=True):
            params[str(name)] = _param_float(np.float32(value))  # the last value logged wins (changes, learning)

    guided = _dataflash_guided_targets(tables)
    if guided is None:
        des_rad = np.radians(np.column_stack([att["DesRoll"], att["DesPitch"], att["DesYaw"]]))
        att_cmd = _attitude_signal(p, t_att, att_flu_enu_from_euler_frd_ned(des_rad), "ATT.DesRoll/DesPitch/DesYaw")
        thrust_cmd = _signal(p, t_ctun, thrust_ctun, f"CTUN.{thrust_field}")
    else:
        t_g, rpy_g_rad, thrust_g, stretches = guided
        att_cmd = _attitude_signal(p, t_g, att_flu_enu_from_euler_frd_ned(rpy_g_rad), "GUIA.Roll/Pitch/Yaw")
        # a CTUN sample stands where the last target before it (in its stretch) carried no thrust
        idx = np.searchsorted(t_g, t_ctun, side="right") - 1
        stretch_end = np.zeros(len(t_g))
        for t0, t1 in stretches:
            stretch_end[(t_g >= t0) & (t_g <= t1)] = t1
        i = np.clip(idx, 0, None)
        by_guia = (idx >= 0) & np.isfinite(thrust_g[i]) & (t_ctun <= stretch_end[i])
        t_thr = np.concatenate([t_g, t_ctun[~by_guia]])
        thrust = np.concatenate([thrust_g, thrust_ctun[~by_guia]])
        thrust_cmd = _signal(p, t_thr, thrust, f"GUIA.Thrust / CTUN.{thrust_field}")
    att_cmd = align_yaw(att_cmd, att_sig)

    pos, vel = _dataflash_position(p, tables)

    flying = _dataflash_flying(tables, thrust_cmd, pos, _end_s(att_cmd, att_sig, pos))
    if guided is not None:
        flying = _intersect(flying, guided[3])
    return FlightSeries(
        source=str(p),
        log_format="dataflash",
        autopilot="ardupilot",
        att_cmd_rad=att_cmd,
        thrust_cmd=thrust_cmd,
        att_rad=att_sig,
        pos_enu_m=pos,
        vel_enu_mps=vel,
        flying=flying,
        params=params,
    )


def _dataflash_guided_targets(
    tables: dict[str, dict[str, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[tuple[float, float], ...]] | None:
    """GUIA, ArduCopter's log of each attitude target GUIDED received (``ModeGuided::set_angle``): time (s),
    roll, pitch, yaw (rad, FRD -> NED Euler Z-Y-X), thrust (0..1; NaN where the target was a climb rate) and
    the stretches in which they arrived; None if the log has fewer than ``GUIA_MIN_RECORDS``.

    On disk (FMTU "s-dddkkk-n"): Roll/Pitch/Yaw in deg (the target quaternion's Euler angles), RollRt/PitchRt/
    YawRt body rates in deg/s, Thrust unitless 0..1, ClimbRt m/s. Type is the guided submode (6, Angle, for
    every such target); it does not say what the thrust field was: ArduCopter logs Thrust with ClimbRt 0 when
    GUID_OPTIONS bit 3 makes SET_ATTITUDE_TARGET.thrust a thrust, and Thrust 0 with the climb rate otherwise,
    so a record is a thrust if its Thrust is nonzero, or if both are 0 while that bit was set (the PARM
    records in force then; a log without GUID_OPTIONS: unless some record has a climb rate). A rate-only
    target (attitude ignored) is logged as the zero quaternion's 0, 0, 0: no attitude command."""
    tab = tables.get("GUIA", {})
    if not {"TimeUS", "Roll", "Pitch", "Yaw", "Thrust", "ClimbRt"} <= tab.keys():
        return None
    t_s = tab["TimeUS"] * 1e-6
    rpy_deg = np.column_stack([tab["Roll"], tab["Pitch"], tab["Yaw"]])
    keep = np.isfinite(t_s) & np.all(np.isfinite(rpy_deg), axis=1) & ~np.all(rpy_deg == 0.0, axis=1)
    if keep.sum() < GUIA_MIN_RECORDS:
        return None
    order = np.argsort(t_s[keep], kind="stable")
    t_s, rpy_deg = t_s[keep][order], rpy_deg[keep][order]
    thrust, climb = tab["Thrust"][keep][order], tab["ClimbRt"][keep][order]

    parm = tables.get("PARM", {})
    sel = parm["Name"] == "GUID_OPTIONS" if {"TimeUS", "Name", "Value"} <= parm.keys() else np.zeros(0, dtype=bool)
    if sel.any():
        t_opt = parm["TimeUS"][sel] * 1e-6
        bit = (parm["Value"][sel].astype(np.int64) & _GUID_THRUST_AS_THRUST) != 0
        as_thrust = _hold(t_opt, bit, t_s, bool(bit[np.argmin(t_opt)]))  # the dump at the log's start holds before
    else:
        as_thrust = np.full(len(t_s), not (climb != 0.0).any())
    as_thrust = (thrust != 0.0) | (as_thrust & (climb == 0.0))

    breaks = np.flatnonzero(np.diff(t_s) > GUIA_GAP_S)
    first, last = np.r_[0, breaks + 1], np.r_[breaks, len(t_s) - 1]
    stretches = tuple((float(t_s[a]), float(t_s[b])) for a, b in zip(first, last, strict=True) if t_s[b] > t_s[a])
    return t_s, np.radians(rpy_deg), np.where(as_thrust, thrust, np.nan), stretches


def _intersect(
    a: tuple[tuple[float, float], ...], b: tuple[tuple[float, float], ...]
) -> tuple[tuple[float, float], ...]:
    """The instants in a span of both (each ascending, not overlapping)."""
    out = []
    for a0, a1 in a:
        for b0, b1 in b:
            t0, t1 = max(a0, b0), min(a1, b1)
            if t1 > t0:
                out.append((t0, t1))
    return tuple(sorted(out))


def _dataflash_position(p: Path, tables: dict[str, dict[str, np.ndarray]]) -> tuple[Signal, Signal]:
    """Position and velocity: the EKF's (XKF1 core 0, NKF1 for EKF2), else GPS-derived (POS, GPS)."""
    for name in ("XKF1", "NKF1"):
        tab = tables.get(name)
        if tab is None or not {"TimeUS", "PN", "PE", "PD", "VN", "VE", "VD"} <= tab.keys():
            continue
        keep = tab["C"] == 0 if "C" in tab else np.ones(len(tab["TimeUS"]), dtype=bool)
        if not keep.any():
            continue
        t_s = tab["TimeUS"][keep] * 1e-6
        pos_enu_m = ned_to_enu(np.column_stack([tab[k][keep] for k in ("PN", "PE", "PD")]))
        pos = _signal(p, t_s, pos_enu_m, f"{name}.PN/PE/PD")
        vel_enu_mps = ned_to_enu(np.column_stack([tab[k][keep] for k in ("VN", "VE", "VD")]))
        return pos, _velocity(p, t_s, vel_enu_mps, pos)
    tab = tables.get("POS")
    if tab is not None and {"TimeUS", "Lat", "Lng", "Alt"} <= tab.keys() and len(tab["TimeUS"]):
        lat0, lng0, alt0 = (float(tab[k][0]) for k in ("Lat", "Lng", "Alt"))
        earth_m = 6_378_137.0
        east_m = np.radians(tab["Lng"] - lng0) * earth_m * math.cos(math.radians(lat0))
        north_m = np.radians(tab["Lat"] - lat0) * earth_m
        pos = _signal(p, tab["TimeUS"] * 1e-6, np.column_stack([east_m, north_m, tab["Alt"] - alt0]), "POS")
        t_vel_s = vel_enu_mps = None
        gps = tables.get("GPS")
        if gps is not None and {"TimeUS", "Spd", "GCrs", "VZ"} <= gps.keys():  # VZ: down, as the EKF's VD
            keep = gps["I"] == 0 if "I" in gps else np.ones(len(gps["TimeUS"]), dtype=bool)
            crs = np.radians(gps["GCrs"][keep])
            vel_ned = np.column_stack([gps["Spd"][keep] * np.cos(crs), gps["Spd"][keep] * np.sin(crs), gps["VZ"][keep]])
            t_vel_s, vel_enu_mps = gps["TimeUS"][keep] * 1e-6, ned_to_enu(vel_ned)
        return pos, _velocity(p, t_vel_s, vel_enu_mps, pos)
    raise IdentifyError(f"{p}: no XKF1, NKF1 or POS messages in the log (position and velocity)")


def _dataflash_flying(
    tables: dict[str, dict[str, np.ndarray]], thrust_cmd: Signal, pos: Signal, end: np.ndarray
) -> tuple[tuple[float, float], ...]:
    """Armed (ARM, else EV ARMED/DISARMED), airborne (EV NOT_LANDED .. LAND_COMPLETE, ArduCopter's land
    detector; a log without those events: 0.2 m above where it started) and the motors above idle (CTUN.ThO).

    The land detector declares LAND_COMPLETE about a second after touchdown, while ThI winds down below 0 and
    ThO is 0: that second is on the ground. A log starts when the vehicle arms (LOG_DISARMED = 0), before the
    ARM record could be written, so a state before its first logged change is the opposite of that change."""
    states: list[tuple[np.ndarray, np.ndarray, bool]] = []
    ev = tables.get("EV", {})
    ev_t, ev_id = (ev["TimeUS"] * 1e-6, ev["Id"]) if {"TimeUS", "Id"} <= ev.keys() else (np.zeros(0), np.zeros(0))
    arm = tables.get("ARM", {})
    if {"TimeUS", "ArmState"} <= arm.keys() and len(arm["TimeUS"]):
        armed_t, armed = arm["TimeUS"] * 1e-6, arm["ArmState"] != 0
    else:
        sel = np.isin(ev_id, (_EV_ARMED, _EV_DISARMED))
        armed_t, armed = ev_t[sel], ev_id[sel] == _EV_ARMED
    if len(armed_t):
        states.append((armed_t, armed, not bool(armed[np.argmin(armed_t)])))
    sel = np.isin(ev_id, (_EV_NOT_LANDED, _EV_LAND_COMPLETE))
    if sel.any():
        airborne = ev_id[sel] == _EV_NOT_LANDED
        states.append((ev_t[sel], airborne, not bool(airborne[np.argmin(ev_t[sel])])))
    elif len(pos):
        states.append((pos.t_s, pos.values[:, 2] > pos.values[0, 2] + TAKEOFF_CLIMB_M, False))
    ctun = tables.get("CTUN", {})
    if "ThO" in ctun:
        states.append((ctun["TimeUS"] * 1e-6, ctun["ThO"] > FLYING_THRUST, False))
    else:
        states.append((thrust_cmd.t_s, thrust_cmd.values > FLYING_THRUST, False))
    return _all_hold(states, thrust_cmd.t_s, end)


# ------------------------------------------------------------------------------------------ MAVLink .tlog
_MAV_AUTOPILOTS = {3: "ardupilot", 12: "px4"}  # HEARTBEAT.autopilot: MAV_AUTOPILOT_ARDUPILOTMEGA, _PX4
_MAV_AUTOPILOT_INVALID, _MAV_TYPE_GCS = 8, 6
_ARMED_FLAG = 128  # MAV_MODE_FLAG_SAFETY_ARMED
_LANDED_AIRBORNE = (2, 3, 4)  # MAV_LANDED_STATE_IN_AIR, _TAKEOFF, _LANDING: off the ground
_ATT_IGNORE, _THRUST_IGNORE = 128, 64  # ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, _THROTTLE_IGNORE
_TLOG_TYPES = [
    "HEARTBEAT", "ATTITUDE_TARGET", "SET_ATTITUDE_TARGET", "ATTITUDE", "ATTITUDE_QUATERNION",
    "LOCAL_POSITION_NED", "PARAM_VALUE", "EXTENDED_SYS_STATE",
]
_PARAM_INT_PACKING = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}  # MAV_PARAM_TYPE_(U)INT8..32
_CLOCK_RESET_S = 1.0


def _tlog_messages(p: Path) -> list[Any]:
    """Every message in a telemetry log, decoded as MAVLink 2 (which reads MAVLink 1 frames too) without letting
    pymavlink switch the process-wide dialect on the first byte."""
    conn = mavutil.mavlogfile(str(p), robust_parsing=True)
    conn.mav = mavlink2.MAVLink(conn, srcSystem=conn.source_system, srcComponent=conn.source_component)
    conn.mav.robust_parsing = True
    conn.first_byte = False
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    wanted = set(_TLOG_TYPES)
    out = []
    try:
        while (msg := conn.recv_msg()) is not None:
            if msg.get_type() in wanted:
                out.append(msg)
    finally:
        conn.close()
    return out


def _param_value(msg: Any, autopilot: str) -> float:
    """PARAM_VALUE.param_value: PX4 packs integers bytewise into the float, ArduPilot casts them."""
    value = float(msg.param_value)
    packing = _PARAM_INT_PACKING.get(int(msg.param_type))
    if autopilot == "px4" and packing is not None:
        size = struct.calcsize(packing)
        return float(struct.unpack(packing, struct.pack("<f", value)[:size])[0])
    return _param_float(np.float32(value))


def read_tlog(path: str | Path) -> FlightSeries:
    """A MAVLink telemetry log (.tlog: 8-byte big-endian µs wall stamp, then one packet, per record): commands
    from a companion's SET_ATTITUDE_TARGET if the log has them, else the autopilot's ATTITUDE_TARGET; attitude
    from ATTITUDE (or ATTITUDE_QUATERNION), LOCAL_POSITION_NED; flying while armed and in the air.

    Times are the autopilot's time_boot_ms. HEARTBEAT and EXTENDED_SYS_STATE carry none, and a companion's
    SET_ATTITUDE_TARGET may be stamped on its own clock: those are put on the autopilot's clock through the
    log's wall stamps (the median offset between the two over the autopilot's messages)."""
    p = _existing_file(path, "telemetry log")
    try:
        with _quiet() as said:
            msgs = _tlog_messages(p)
    except Exception as exc:  # any parser failure on untrusted bytes is "not a readable telemetry log"
        raise IdentifyError(f"{p}: not a readable telemetry log: {exc}") from None
    if not msgs:
        raise IdentifyError(f"{p}: no MAVLink messages found, not a telemetry log{_said(said)}")

    vehicle = None  # (system, component) of the autopilot: its first HEARTBEAT that is not a GCS or companion
    autopilot = "unknown"
    for m in msgs:
        if m.get_type() == "HEARTBEAT" and m.autopilot != _MAV_AUTOPILOT_INVALID and m.type != _MAV_TYPE_GCS:
            vehicle, autopilot = (m.get_srcSystem(), m.get_srcComponent()), _MAV_AUTOPILOTS.get(m.autopilot, "unknown")
            break

    def from_vehicle(m: Any) -> bool:
        return vehicle is None or (m.get_srcSystem(), m.get_srcComponent()) == vehicle

    def by_type(name: str, pool: Sequence[Any]) -> list[Any]:
        return [m for m in pool if m.get_type() == name]

    own = _one_boot([m for m in msgs if from_vehicle(m)])
    # commands: a companion's SET_ATTITUDE_TARGET to this vehicle, else the autopilot's ATTITUDE_TARGET
    sent = [m for m in by_type("SET_ATTITUDE_TARGET", msgs) if vehicle is None or m.target_system == vehicle[0]]
    if not sent and not by_type("ATTITUDE_TARGET", own):
        raise IdentifyError(f"{p}: no ATTITUDE_TARGET or SET_ATTITUDE_TARGET messages (the attitude setpoint)")
    stamped = [m for m in own if hasattr(m, "time_boot_ms")]
    boot_minus_wall_s = float(np.median([m.time_boot_ms * 1e-3 - m._timestamp for m in stamped]))
    t_first_s, t_last_s = min(m.time_boot_ms for m in stamped) * 1e-3, max(m.time_boot_ms for m in stamped) * 1e-3

    if sent:
        wall_t = np.array([m._timestamp + boot_minus_wall_s for m in sent])
        own_t = np.array([m.time_boot_ms * 1e-3 for m in sent])
        on_vehicle_clock = float(np.median(np.abs(own_t - wall_t))) < 0.5  # the companion stamps the vehicle's
        t_cmd = own_t if on_vehicle_clock else wall_t
        keep = (t_cmd >= t_first_s - 1.0) & (t_cmd <= t_last_s + 1.0)  # this boot's flight only
        targets, t_cmd, cmd_name = [m for m, k in zip(sent, keep, strict=True) if k], t_cmd[keep], "SET_ATTITUDE_TARGET"
    else:
        targets = by_type("ATTITUDE_TARGET", own)
        t_cmd, cmd_name = np.array([m.time_boot_ms * 1e-3 for m in targets]), "ATTITUDE_TARGET"
    if not targets:
        raise IdentifyError(f"{p}: no SET_ATTITUDE_TARGET within the autopilot's flight (the attitude setpoint)")
    mask = np.array([int(m.type_mask) for m in targets])
    q_cmd = np.array([list(m.q) for m in targets], dtype=float)
    q_cmd[(mask & _ATT_IGNORE) != 0] = np.nan
    thrust = np.array([float(m.thrust) for m in targets])
    thrust[(mask & _THRUST_IGNORE) != 0] = np.nan

    att_msgs = by_type("ATTITUDE", own)
    decode = from_attitude
    if not att_msgs:
        att_msgs, decode = by_type("ATTITUDE_QUATERNION", own), from_attitude_quaternion
    att_rows = []
    for m in att_msgs:
        with contextlib.suppress(MeasurementError, ValueError, TypeError):
            meas = decode(m)
            att_rows.append((meas.t_s, *meas.att_rad))
    if not att_rows:
        raise IdentifyError(f"{p}: no ATTITUDE or ATTITUDE_QUATERNION messages (the measured attitude)")
    att_arr = np.array(att_rows)
    att_sig = _attitude_signal(p, att_arr[:, 0], att_arr[:, 1:], att_msgs[0].get_type())
    att_cmd = _attitude_signal(p, t_cmd, att_flu_enu_from_q_frd_ned(q_cmd), f"{cmd_name}.q")
    att_cmd = align_yaw(att_cmd, att_sig)
    thrust_cmd = _signal(p, t_cmd, thrust, f"{cmd_name}.thrust")

    pos_rows, vel_rows = [], []
    for m in by_type("LOCAL_POSITION_NED", own):
        with contextlib.suppress(MeasurementError, ValueError, TypeError):
            for meas in from_local_position_ned(m):
                if isinstance(meas, PositionMeasurement):
                    pos_rows.append((meas.t_s, *meas.pos_enu_m))
                elif isinstance(meas, VelocityMeasurement):
                    vel_rows.append((meas.t_s, *meas.vel_enu_mps))
    if not pos_rows:
        raise IdentifyError(f"{p}: no LOCAL_POSITION_NED messages (position and velocity)")
    pos_arr, vel_arr = np.array(pos_rows), np.array(vel_rows).reshape(-1, 4)
    pos = _signal(p, pos_arr[:, 0], pos_arr[:, 1:], "LOCAL_POSITION_NED.x/y/z")
    vel = _velocity(p, vel_arr[:, 0], vel_arr[:, 1:], pos)

    params: dict[str, float] = {}
    for m in by_type("PARAM_VALUE", own):
        name = str(m.param_id).split("\0", 1)[0]
        if name and math.isfinite(float(m.param_value)):
            params[name] = _param_value(m, autopilot)

    def wall(ms: Sequence[Any]) -> np.ndarray:
        return np.array([m._timestamp + boot_minus_wall_s for m in ms], dtype=float)

    beats = by_type("HEARTBEAT", own)
    states: list[tuple[np.ndarray, np.ndarray, bool]] = []
    if beats:  # a log without the autopilot's heartbeats does not say when it was armed
        states.append((wall(beats), np.array([(int(m.base_mode) & _ARMED_FLAG) != 0 for m in beats]), False))
    ext = by_type("EXTENDED_SYS_STATE", own)
    if ext:
        states.append((wall(ext), np.array([int(m.landed_state) in _LANDED_AIRBORNE for m in ext]), False))
    else:
        states.append((thrust_cmd.t_s, thrust_cmd.values > FLYING_THRUST, False))
    flying = _all_hold(states, _end_s(att_cmd, att_sig, pos))

    return FlightSeries(
        source=str(p),
        log_format="tlog",
        autopilot=autopilot,
        att_cmd_rad=att_cmd,
        thrust_cmd=thrust_cmd,
        att_rad=att_sig,
        pos_enu_m=pos,
        vel_enu_mps=vel,
        flying=flying,
        params=params,
    )


def _one_boot(msgs: list[Any]) -> list[Any]:
    """The autopilot's messages from its longest boot: a reboot restarts time_boot_ms, and two boots' clocks
    must not be merged onto one axis. Messages without a stamp go with the boot whose wall-clock span holds them."""
    stamped = [(i, m.time_boot_ms * 1e-3 - m._timestamp) for i, m in enumerate(msgs) if hasattr(m, "time_boot_ms")]
    if not stamped:
        return msgs
    offsets = np.array([o for _, o in stamped])
    breaks = np.flatnonzero(np.abs(np.diff(offsets)) > _CLOCK_RESET_S) + 1
    if len(breaks) == 0:
        return msgs
    bounds = np.concatenate(([0], breaks, [len(stamped)]))
    walls = np.array([msgs[i]._timestamp for i, _ in stamped])
    spans = [(walls[b0], walls[b1 - 1]) for b0, b1 in itertools.pairwise(bounds)]
    w0, w1 = max(spans, key=lambda s: s[1] - s[0])
    return [m for m in msgs if w0 <= m._timestamp <= w1]

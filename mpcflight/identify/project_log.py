"""The project's own run logs (MCAP from ``fly`` or ``run``) as a ``FlightSeries``.

Only what a real vehicle's log would also hold is read: the setpoints the companion sent (``/companion/control``,
with the identification pulses in them), the autopilot's MAVLink telemetry as the companion received it
(``mavlink/ATTITUDE``, ``mavlink/LOCAL_POSITION_NED``, ``mavlink/PARAM_VALUE``), the mission phases and the
pulses' names. The plant's ground truth, when the log has it, is never used: ``identify`` must work the same on
a ``run`` log against PX4 or a vehicle.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flightcore.frames import ned_to_enu
from mpcflight.identify.series import (
    SPAN_GAP_S,
    FlightSeries,
    IdentifyError,
    Segment,
    Signal,
    align_yaw,
    att_flu_enu_from_euler_frd_ned,
    runs,
)
from mpcflight.logread import LogError, inspect, read_attachments, read_messages

CONTROL = "/companion/control"
REFERENCE = "/companion/reference"
EXCITATION = "/companion/excitation"
_TOPICS = {CONTROL, REFERENCE, EXCITATION, "mavlink/ATTITUDE", "mavlink/LOCAL_POSITION_NED",
           "mavlink/PARAM_VALUE", "mavlink/HEARTBEAT"}
_FLYING_PHASES = ("start_hold", "track", "end_hold")  # the take-off leg starts on the ground
_AUTOPILOTS = {3: "ardupilot", 12: "px4"}


def read_project_log(path: str | Path) -> FlightSeries:
    path = Path(path)
    cmd_t, cmd_att, cmd_thr = [], [], []
    att_t, att_rpy = [], []
    pos_t, pos, vel = [], [], []
    ref_t, ref_phase = [], []
    pulses: dict[str, list[float]] = {}
    params: dict[str, float] = {}
    autopilot = "unknown"
    try:
        for m in read_messages(path, _TOPICS):
            d = m.data
            if m.topic == CONTROL:
                cmd_t.append(d["t_s"])
                cmd_att.append(d["att_cmd_rad"])
                cmd_thr.append(d["thrust_norm"])
            elif m.topic == "mavlink/ATTITUDE":
                att_t.append(d["time_boot_ms"] * 1e-3)
                att_rpy.append((d["roll"], d["pitch"], d["yaw"]))
            elif m.topic == "mavlink/LOCAL_POSITION_NED":
                pos_t.append(d["time_boot_ms"] * 1e-3)
                pos.append((d["x"], d["y"], d["z"]))
                vel.append((d["vx"], d["vy"], d["vz"]))
            elif m.topic == REFERENCE:
                ref_t.append(d["t_s"])
                ref_phase.append(d["phase"])
            elif m.topic == EXCITATION:
                pulses.setdefault(d["name"], []).append(d["t_s"])
            elif m.topic == "mavlink/PARAM_VALUE":
                params[str(d["param_id"]).rstrip("\x00")] = float(d["param_value"])
            elif m.topic == "mavlink/HEARTBEAT" and autopilot == "unknown" and d.get("autopilot") in _AUTOPILOTS:
                autopilot = _AUTOPILOTS[d["autopilot"]]
        metadata = inspect(path).metadata
        attached = read_attachments(path, {"vehicle_model.json"})
    except LogError as exc:
        raise IdentifyError(str(exc)) from None
    if not cmd_t:
        raise IdentifyError(f"{path}: no {CONTROL} records: the companion never flew on its setpoints in this log")
    for topic, samples in (("mavlink/ATTITUDE", att_t), ("mavlink/LOCAL_POSITION_NED", pos_t)):
        if not samples:
            raise IdentifyError(f"{path}: no {topic} records: the log has no measured response")
    cmd_att_arr = np.asarray(cmd_att, dtype=float)
    cmd_att_arr[:, 2] = np.unwrap(cmd_att_arr[:, 2])
    att_arr = att_flu_enu_from_euler_frd_ned(np.asarray(att_rpy, dtype=float))
    att_arr[:, 2] = np.unwrap(att_arr[:, 2])
    att_sig = Signal(np.asarray(att_t), att_arr)
    pos_ned = np.asarray(pos, dtype=float)
    vel_ned = np.asarray(vel, dtype=float)
    mass = _model_mass(metadata, attached)
    return FlightSeries(
        source=str(path),
        log_format="mcap",
        autopilot=autopilot,
        att_cmd_rad=align_yaw(Signal(np.asarray(cmd_t), cmd_att_arr), att_sig),
        thrust_cmd=Signal(np.asarray(cmd_t), np.asarray(cmd_thr, dtype=float)),
        att_rad=att_sig,
        pos_enu_m=Signal(np.asarray(pos_t), ned_to_enu(pos_ned)),
        vel_enu_mps=Signal(np.asarray(pos_t), ned_to_enu(vel_ned)),
        flying=flying_spans(np.asarray(ref_t), np.asarray(ref_phase, dtype=str)),
        segments=tuple(_segments(pulses)),
        params=params,
        mass_kg=mass,
    )


def flying_spans(t_s: np.ndarray, phase: np.ndarray) -> tuple[tuple[float, float], ...]:
    """Contiguous runs of control instants in a flying phase (a gap over ``SPAN_GAP_S`` splits a run)."""
    order = np.argsort(t_s, kind="stable")
    return runs(t_s[order], np.isin(phase[order], _FLYING_PHASES), SPAN_GAP_S)


def _segments(pulses: dict[str, list[float]]) -> list[Segment]:
    out = []
    for name, times in pulses.items():
        t = np.sort(np.asarray(times, dtype=float))
        step = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
        out.append(Segment(name, float(t[0]), float(t[-1] + step)))
    return sorted(out, key=lambda s: s.t0_s)


def _model_mass(metadata: dict[str, dict[str, str]], attached: dict[str, bytes]) -> float | None:
    """The mass of the model the companion flew (the vehicle's weighed mass, for a model it was given)."""
    if "vehicle_model.json" in attached:
        try:
            return float(json.loads(attached["vehicle_model.json"])["mass_kg"])
        except (ValueError, KeyError, TypeError):
            pass
    try:
        return float(metadata["vehicle_model"]["mass_kg"])
    except (KeyError, ValueError):
        return None


def log_vehicle_model(path: str | Path) -> dict | None:
    """The vehicle model the companion flew with in this log (its attachment), None if absent."""
    try:
        attached = read_attachments(path, {"vehicle_model.json"})
        return json.loads(attached["vehicle_model.json"]) if "vehicle_model.json" in attached else None
    except (LogError, ValueError):
        return None

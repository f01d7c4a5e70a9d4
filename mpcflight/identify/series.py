"""One flight's signals as the identification needs them, whatever log they came from.

Every reader (``mpcflight.identify.readers``: the project's MCAP, PX4 ULog, ArduPilot DataFlash and telemetry
logs) produces a ``FlightSeries``; the fits (``mpcflight.identify.fit``) only ever see this. Frames and units
are the companion's (world ENU, body FLU, Euler Z-Y-X in rad, thrust normalised 0..1 as the autopilot takes
it), time in seconds on the autopilot's clock, so a command and the response to it share one time axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from flightcore.frames import euler_zyx_flu_enu_from_euler_frd_ned_rows, euler_zyx_flu_enu_from_wxyz_frd_ned_rows

_Q_UNIT_TOL = 1e-2  # as companion.link.measurements: float32 rounding passes, a zeroed/garbled q does not


# ---------------------------------------------------------------------------------------------- shared
def att_flu_enu_from_q_frd_ned(q_frd_ned_wxyz: np.ndarray) -> np.ndarray:
    """(n, 4) body FRD -> NED quaternions [w, x, y, z] -> (n, 3) roll, pitch, yaw (rad) of FLU -> ENU.

    Vectorised ``euler_zyx_from_wxyz(quat_frd_ned_to_flu_enu(q))``; rows that are not (near) unit
    quaternions (PX4 logs zeros or NaN for "no setpoint") come out NaN, which ``Signal`` drops."""
    q = np.asarray(q_frd_ned_wxyz, dtype=float).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1)
    ok = np.isfinite(norm) & (np.abs(norm - 1.0) < _Q_UNIT_TOL)
    att_rad = np.full((len(q), 3), np.nan)
    if ok.any():
        att_rad[ok] = euler_zyx_flu_enu_from_wxyz_frd_ned_rows(q[ok] / norm[ok, None])
    return att_rad


def att_flu_enu_from_euler_frd_ned(rpy_frd_ned_rad: np.ndarray) -> np.ndarray:
    """(n, 3) roll, pitch, yaw (rad) of FRD -> NED (aeronautical, as ATTITUDE / ArduPilot's ATT) -> FLU -> ENU."""
    rpy = np.asarray(rpy_frd_ned_rad, dtype=float).reshape(-1, 3)
    ok = np.all(np.isfinite(rpy), axis=1)
    att_rad = np.full((len(rpy), 3), np.nan)
    if ok.any():
        att_rad[ok] = euler_zyx_flu_enu_from_euler_frd_ned_rows(rpy[ok])
    return att_rad



AIRBORNE_THRUST_FRACTION = 0.35  # of the flight's median thrust: below it the vehicle is on the ground
SPAN_GAP_S = 0.5  # samples further apart than this end a span (a fault, a hand-over, a telemetry gap)


def runs(t_s: np.ndarray, mask: np.ndarray, max_gap_s: float = math.inf) -> tuple[tuple[float, float], ...]:
    """Spans from the first to the last of consecutive True samples (``t_s`` ascending): a False sample, or a
    gap over ``max_gap_s`` between two True ones, ends a span."""
    t = np.asarray(t_s, dtype=float)
    idx = np.flatnonzero(np.asarray(mask, dtype=bool))
    if not len(idx):
        return ()
    breaks = np.flatnonzero((np.diff(idx) > 1) | (np.diff(t[idx]) > max_gap_s))
    starts, ends = np.concatenate([[0], breaks + 1]), np.concatenate([breaks, [len(idx) - 1]])
    return tuple((float(t[idx[a]]), float(t[idx[b]])) for a, b in zip(starts, ends, strict=True)
                 if t[idx[b]] > t[idx[a]])


def in_spans(spans: tuple[tuple[float, float], ...], t_s: np.ndarray) -> np.ndarray:
    """Mask of the instants inside any of ``spans``."""
    t = np.asarray(t_s, dtype=float)
    mask = np.zeros(t.shape, dtype=bool)
    for t0, t1 in spans:
        mask |= (t >= t0) & (t <= t1)
    return mask


class IdentifyError(ValueError):
    """A log that cannot be read for identification; the message names the file and what is missing."""


@dataclass(frozen=True)
class Signal:
    """Samples of one quantity: ``t_s`` (n,) ascending, ``values`` (n,) or (n, k)."""

    t_s: np.ndarray
    values: np.ndarray

    def __post_init__(self) -> None:
        t = np.asarray(self.t_s, dtype=float)
        v = np.asarray(self.values, dtype=float)
        if t.ndim != 1 or v.shape[:1] != t.shape:
            raise ValueError(f"signal: {t.shape[0] if t.ndim else 0} times for values of shape {v.shape}")
        order = np.argsort(t, kind="stable")
        keep = np.all(np.isfinite(v.reshape(len(t), int(np.prod(v.shape[1:])))), axis=1)[order] & np.isfinite(t[order])
        t, v = t[order][keep], v[order][keep]
        if len(t):  # one sample per instant: the last one logged at a time wins
            last = np.append(np.diff(t) > 0.0, True)
            t, v = t[last], v[last]
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "values", v)

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def span_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if len(self.t_s) > 1 else 0.0


@dataclass(frozen=True)
class Segment:
    """A named stretch of the flight (an excitation of the identification mission, a flight mode)."""

    name: str
    t0_s: float
    t1_s: float


@dataclass(frozen=True)
class FlightSeries:
    """What a log holds for identification.

    * ``att_cmd_rad`` (n, 3): the attitude setpoint the attitude loop was given (roll, pitch, yaw of FLU -> ENU);
    * ``thrust_cmd`` (n,): the collective thrust setpoint, normalised as the autopilot takes it (0..1);
    * ``att_rad`` (n, 3): the measured attitude, same convention;
    * ``pos_enu_m``, ``vel_enu_mps`` (n, 3): the position and velocity the autopilot reports;
    * ``flying``: the spans in which the vehicle was airborne and flew on the setpoints above (for a project
      log: the companion in control; for an autopilot's own log: armed and airborne, in any mode, since the
      attitude loop is the same);
    * ``segments``: named excitations (the identification mission's doublets) when the log says;
    * ``params``: the autopilot's parameters found in the log (MPC_THR_HOVER, MOT_THST_HOVER, ...);
    * ``mass_kg``: the vehicle's mass if the log states it (a project log's vehicle model), else None.
    """

    source: str
    log_format: str  # "mcap", "ulog", "dataflash", "tlog"
    autopilot: str  # "px4", "ardupilot", "unknown"
    att_cmd_rad: Signal
    thrust_cmd: Signal
    att_rad: Signal
    pos_enu_m: Signal
    vel_enu_mps: Signal
    flying: tuple[tuple[float, float], ...] = ()
    segments: tuple[Segment, ...] = ()
    params: dict[str, float] = field(default_factory=dict)
    mass_kg: float | None = None

    def in_flight(self, t_s: np.ndarray) -> np.ndarray:
        """Mask of the instants inside a flying span."""
        return in_spans(self.flying, t_s)

    @cached_property
    def airborne(self) -> tuple[tuple[float, float], ...]:
        """The flying spans where the thrust setpoint could hold the vehicle up: a land detector that has not
        yet said "landed" (PX4 after a failsafe landing sat 30 s at idle thrust, "in flight") is no evidence.
        What every fit uses (computed once)."""
        t, u = self.thrust_cmd.t_s, self.thrust_cmd.values
        inside = self.in_flight(t)
        if not inside.any():
            return ()
        return runs(t, inside & (u > AIRBORNE_THRUST_FRACTION * float(np.median(u[inside]))), SPAN_GAP_S)

    @property
    def flight_s(self) -> float:
        return float(sum(t1 - t0 for t0, t1 in self.flying))

    @property
    def hover_thrust_param(self) -> tuple[str, float] | None:
        """The autopilot's own hover thrust (the prior), by its parameter name."""
        for name in ("MPC_THR_HOVER", "MOT_THST_HOVER"):
            if name in self.params and 0.0 < self.params[name] < 1.0:
                return name, float(self.params[name])
        return None


def align_yaw(att_cmd: Signal, att: Signal) -> Signal:
    """The command's unwrapped yaw shifted by whole turns onto the measurement's, so the two compare directly."""
    if len(att_cmd) == 0 or len(att) == 0:
        return att_cmd
    yaw_meas_rad = np.interp(att_cmd.t_s, att.t_s, att.values[:, 2])
    turns = float(np.round(np.median(yaw_meas_rad - att_cmd.values[:, 2]) / (2.0 * math.pi)))
    if turns == 0.0:
        return att_cmd
    values = att_cmd.values.copy()
    values[:, 2] += 2.0 * math.pi * turns
    return Signal(att_cmd.t_s, values)

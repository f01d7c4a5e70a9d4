"""One flight's signals as the identification needs them, whatever log they came from.

Every reader (``companion.identify.readers``: the project's MCAP, PX4 ULog, ArduPilot DataFlash and telemetry
logs) produces a ``FlightSeries``; the fits (``companion.identify.fit``) only ever see this. Frames and units
are the companion's (world ENU, body FLU, Euler Z-Y-X in rad, thrust normalised 0..1 as the autopilot takes
it), time in seconds on the autopilot's clock, so a command and the response to it share one time axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_S = np.sqrt(0.5)


def euler_enu_from_frd_ned_wxyz(q_frd_ned: np.ndarray) -> np.ndarray:
    """Rows of FRD -> NED quaternions [w, x, y, z] -> rows of FLU -> ENU roll, pitch, yaw (Z-Y-X), yaw unwrapped.

    The vectorised form of ``flightcore.frames.quat_frd_ned_to_flu_enu`` + ``euler_zyx_from_wxyz`` for whole
    logs (the companion converts one message at a time)."""
    q = np.asarray(q_frd_ned, dtype=float).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w0, x0, y0, z0 = q.T
    w, x, y, z = -(w0 + z0) * _S, -(x0 + y0) * _S, (y0 - x0) * _S, (z0 - w0) * _S
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.column_stack([roll, pitch, np.unwrap(yaw)]) if len(q) else np.zeros((0, 3))


def euler_enu_from_ned_euler(rpy_ned_rad: np.ndarray) -> np.ndarray:
    """Rows of FRD -> NED roll, pitch, yaw (MAVLink ATTITUDE, DataFlash ATT) -> FLU -> ENU, yaw unwrapped."""
    r, p, y = (np.asarray(rpy_ned_rad, dtype=float).reshape(-1, 3) / 2.0).T
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    q = np.column_stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                         cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])  # fmt: skip
    return euler_enu_from_frd_ned_wxyz(q)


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
        keep = np.all(np.isfinite(v.reshape(len(t), -1)), axis=1)[order] & np.isfinite(t[order])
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

    def within(self, t0_s: float, t1_s: float) -> Signal:
        keep = (self.t_s >= t0_s) & (self.t_s <= t1_s)
        return Signal(self.t_s[keep], self.values[keep])

    @staticmethod
    def empty(width: int = 0) -> Signal:
        return Signal(np.zeros(0), np.zeros((0, width)) if width else np.zeros(0))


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
        t = np.asarray(t_s, dtype=float)
        mask = np.zeros(t.shape, dtype=bool)
        for t0, t1 in self.flying:
            mask |= (t >= t0) & (t <= t1)
        return mask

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

"""The flight's numbers from a run log in one streaming pass: what ``fly`` prints and ``analyze`` tabulates.

Definitions (each computed in exactly one place; docs/logs.md lists them):

* tracking error: p_true - p_ref at the reference (control) instants of the ``track`` phase, the truth
  interpolated linearly from the plant's 100 Hz ground truth, in ENU (truth is logged in NED and converted
  with flightcore.frames). RMSE = sqrt(mean |e|^2); mean / std / max of |e| and per axis (Fig. 6, 8).
* 003's metrics over the same samples decimated to a fixed 20 Hz grid (mpcflight.analysis.seed003): global
  trajectory error = sum |e| (m), step error = mean |e| (m), velocity error = mean |v_true - v_ref| (m/s) and its
  sum; flight time = a gates mission's completion (every gate in order, then the end point), else the track's span.
* step response (Table VI): a reference jump of more than STEP_MIN_M with zero reference velocity starts a
  step; the true position projected on the jump's direction, until the next step or the end of the track
  phase, gives rise time (10-90 %), overshoot and settling time (2 % band) (metrics.step_response).
* disturbance: the EKF force against the part of the true aerodynamic force eq. 1 does not model (plant drag
  plus the model's own linear drag at the true velocity), over the track phase. Mass and thrust-map mismatch
  are not in that truth: they show as a z offset.
* path metrics (a mission flown along a path or a closed shape): the same track samples projected onto the
  mission's placed path: contour error, lap times, progress speed (mpcflight.analysis.path_metrics); and a
  contouring controller's own contour and lag errors from ``/companion/contouring``.
* gate passes (a ``gates`` mission): each gate's opening crossed forwards, in order, by the position at the
  track and hold instants (mpcflight.analysis.gate_passes).

Memory is bounded by what is kept per sample: nothing, except the solver times (8 bytes each, for exact
percentiles), the samples of one open step window and, for a path mission, 7 numbers per track tick (projected
onto the path once its placement is known, at the end). Lost data: for a part that was cut short, how far the
other process saw it live beyond its last logged message (the plant's received setpoints for the companion,
the companion's received MAVLink for the plant).
"""

from __future__ import annotations

import bisect
import contextlib
import heapq
import io
import json
import math
import sys
from array import array
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink import mavutil
from rich.console import Console
from rich.table import Table

from flightcore.frames import ned_to_enu
from flightcore.px4 import mode_name as px4_mode_name
from mpcflight.analysis.feasibility import FEASIBILITY_KEYS
from mpcflight.analysis.gate_passes import GateCollector, GatePasses
from mpcflight.analysis.metrics import (
    ErrorAccumulator,
    ErrorStats,
    SolveTimeStats,
    StepMetrics,
    solve_time_stats,
    step_response,
)
from mpcflight.analysis.path_metrics import (
    CONTOURING_TOPIC,
    ContouringStats,
    PathCollector,
    PathMetrics,
    attached_mission,
)
from mpcflight.analysis.seed003 import Seed003Collector, Seed003Metrics
from mpcflight.logread import MERGE_METADATA, LogError, LogInfo, LogMessage, inspect, read_messages

__all__ = [
    "CONTROL_TOPIC",
    "ESTIMATE_TOPIC",
    "EVENT_TOPICS",
    "REFERENCE_TOPIC",
    "TRUTH_TOPIC",
    "DisturbanceStats",
    "FlightEvent",
    "FlightSummary",
    "ModeChange",
    "PartState",
    "StepResult",
    "SummaryObserver",
    "format_summary",
    "print_summary",
    "summarize",
]

TRUTH_TOPIC = "/plant/truth"
ATTITUDE_LOOP_TOPIC = "/plant/attitude_loop"
SETPOINT_TOPIC = "/plant/setpoint"
SETPOINT_REJECTED_TOPIC = "/plant/setpoint_rejected"  # the companion's setpoints the plant refused: it was alive
REFERENCE_TOPIC = "/companion/reference"
CONTROL_TOPIC = "/companion/control"
ESTIMATE_TOPIC = "/companion/estimate"
RECIPE_TOPIC = "/companion/recipe"
HEARTBEAT_TOPIC = "mavlink/HEARTBEAT"
EVENT_TOPICS = ("/plant/events", "/companion/events")
TRACK_PHASE = "track"
HOLD_PHASES = ("start_hold", "track", "end_hold")
_STATIONARY_M = 1e-3  # a reference that moves less than this (and has ~zero velocity) is a hover
STEP_MIN_M = 0.05  # a zero-velocity reference jump larger than this is a step (Table VI)
_STILL_MPS = 1e-6
STEP_WINDOW_MAX_S = 120.0
_TRUTH_HISTORY = 1024  # truth samples kept for instants that arrive after the truth passed them (~10 s)
MAX_EVENTS = 10_000
MAX_MODE_CHANGES = 1000
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_AUTOPILOT_INVALID = 8  # a ground station's or a companion's heartbeat: it names no autopilot's modes
COMPANION_EVENTS_TOPIC = "/companion/events"
MAVLINK_PREFIX = "mavlink/"


@dataclass(frozen=True)
class FlightEvent:
    t_s: float
    source: str  # topic it came from
    kind: str
    message: str
    level: int = 2  # Foxglove LogLevel: 1 debug, 2 info, 3 warning, 4 error, 5 fatal


@dataclass(frozen=True)
class StepResult:
    t_step_s: float
    from_enu_m: tuple[float, float, float]
    to_enu_m: tuple[float, float, float]
    size_m: float
    metrics: StepMetrics


@dataclass(frozen=True)
class DisturbanceStats:
    count: int
    estimate_mean_n: float  # of |d_est| (the paper reports 0.43 N mean, 0.11 N std in wind)
    estimate_std_n: float
    truth_mean_n: float  # of |d_true|
    error: ErrorStats  # d_est - d_true per axis and in norm (N)
    truth_has_model_drag: bool  # the model's drag was in the log (else d_true is the plant's force alone)


@dataclass(frozen=True)
class ModeChange:
    t_s: float
    mode: str
    armed: bool


@dataclass(frozen=True)
class PartState:
    """One merged part (one process's log)."""

    path: str
    process: str  # plant, companion, or the writer's profile
    complete: bool
    why: str  # "" when complete
    end_s: float | None  # its last logged message
    seen_until_s: float | None  # the other process saw it live until then
    lost_s: float | None  # seen_until_s - end_s (None when unknown)


@dataclass(frozen=True)
class FlightSummary:
    path: Path
    log_complete: bool
    incomplete_parts: tuple[str, ...]  # "path: why" for each merged part that was cut short or damaged
    duration_s: float
    is_hover: bool
    track: ErrorStats | None  # over the "track" phase
    track_duration_s: float
    hover: ErrorStats | None  # over the hold phases, when the mission is a hover
    estimate: ErrorStats | None  # EKF position estimate against truth
    solve: SolveTimeStats | None
    control_ticks: int
    deadline_misses: int
    controllers: dict[str, int]  # ticks per controller
    fallbacks: dict[int, int]  # ticks per fallback level (> 0)
    fallback_reasons: dict[str, int]
    events: tuple[FlightEvent, ...]
    warnings: tuple[str, ...] = field(default=())
    mission: str = ""
    controller: str = ""  # as the mission asked (lmpc, nmpc, auto)
    seed: str = ""
    version: str = ""
    truth_source: str = "plant"  # "plant", or "estimate" for a log without ground truth
    velocity: ErrorStats | None = None  # v_true - v_ref over the track phase
    global_error_m: float | None = None  # 003: sum of |e| over the track phase's 20 Hz grid (seed003.py)
    flight_time_s: float = 0.0  # first to last reference sample (the mission under the companion)
    seed003: Seed003Metrics | None = None  # seed 003's metrics on their fixed grid
    airborne_s: float = 0.0
    steps: tuple[StepResult, ...] = ()
    disturbance: DisturbanceStats | None = None
    mode_changes: tuple[ModeChange, ...] = ()
    saturation_fraction: float | None = None  # attitude-loop ticks with a saturated mixer, while armed
    feasibility: dict[str, float] = field(default_factory=dict)  # af_/pfm_<controller>, fractions (0.65 = 65 %)
    feasibility_source: str = ""
    parts: tuple[PartState, ...] = ()
    control_period_s: float | None = None
    model_drag_n_per_mps: tuple[float, ...] | None = None  # the companion model's linear drag (from the log)
    path_metrics: PathMetrics | None = None  # against the mission's placed path (a path or a closed shape)
    contouring: ContouringStats | None = None  # a contouring controller's own view (/companion/contouring)
    path_note: str = ""  # why there are no path metrics, or a doubt about them
    gate_passes: GatePasses | None = None  # a gates mission: each gate's opening crossed forwards, in order
    gate_note: str = ""  # why there are no gate passes

    @property
    def step_error_m(self) -> float | None:
        """003's step trajectory error: the mean error norm per sample of its 20 Hz grid over the track phase."""
        return None if self.seed003 is None else self.seed003.step_error_m

    @property
    def completion_time_s(self) -> float | None:
        """003's flight time: a gates mission's track start to its completion (None: not completed), else the
        track's span."""
        if self.gate_passes is not None:
            return self.gate_passes.completion_time_s
        return self.track_duration_s if self.track is not None else None

    @property
    def lost_s(self) -> float | None:
        lost = [p.lost_s for p in self.parts if p.lost_s is not None]
        return max(lost) if lost else None


class _Fields:
    """Typed access to one topic's payloads with errors that name the file, topic and field."""

    def __init__(self, path: Path, topic: str) -> None:
        self.path, self.topic = path, topic
        self.skipped = 0  # samples with a null or a non-finite value where a number was needed

    def error(self, t_s: float, what: str) -> LogError:
        return LogError(f"{self.path}: {self.topic} message at t={t_s:.3f} s: {what}")

    def get(self, data: dict[str, Any], t_s: float, name: str) -> Any:
        if name not in data:
            raise self.error(t_s, f"missing field '{name}'")
        return data[name]

    def vec(self, data: dict[str, Any], t_s: float, name: str, n: int) -> np.ndarray | None:
        value = self.get(data, t_s, name)
        if not isinstance(value, list) or len(value) != n:
            raise self.error(t_s, f"field '{name}' must be a list of {n} numbers, got {value!r}")
        if any(v is None for v in value):
            return None
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            raise self.error(t_s, f"field '{name}' must hold numbers, got {value!r}")
        out = np.asarray(value, dtype=float)
        return out if np.all(np.isfinite(out)) else None  # JSON's NaN / Infinity: skipped like a null

    def number(self, data: dict[str, Any], t_s: float, name: str) -> float | None:
        value = self.get(data, t_s, name)
        if value is None:
            return None
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise self.error(t_s, f"field '{name}' must be a number, got {value!r}")
        return float(value) if math.isfinite(value) else None


def _t_s(data: dict[str, Any], log_time_ns: int) -> float:
    t = data.get("t_s")
    if isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t):
        return float(t)
    return log_time_ns * 1e-9


# --------------------------------------------------------------------------------------------- pairing


class _Truth:
    """Recent truth samples, and the instants of other topics waiting for the truth to pass them.

    Truth is interpolated linearly (exact at its samples, no extrapolation), as metrics.position_errors does.
    """

    def __init__(self, sink: Callable[[str, float, Any, np.ndarray], None]) -> None:
        self.sink = sink
        self.t: list[float] = []
        self.x: list[np.ndarray] = []
        self.first_t: float | None = None
        self.pending: list[tuple[float, int, str, Any]] = []
        self._seq = 0
        self.dropped: Counter[str] = Counter()
        self.out_of_order = 0

    def add(self, t: float, x: np.ndarray) -> None:
        if self.t and t <= self.t[-1]:
            if t == self.t[-1]:
                self.x[-1] = x  # a repeated stamp keeps the last sample
            else:
                self.out_of_order += 1
            return
        if self.first_t is None:
            self.first_t = t
        self.t.append(t)
        self.x.append(x)
        if len(self.t) > 2 * _TRUTH_HISTORY:
            del self.t[:_TRUTH_HISTORY], self.x[:_TRUTH_HISTORY]
        while self.pending and self.pending[0][0] <= t:
            tq, _, tag, payload = heapq.heappop(self.pending)
            self._resolve(tq, tag, payload)

    def query(self, tq: float, tag: str, payload: Any) -> None:
        if self.t and tq <= self.t[-1]:
            self._resolve(tq, tag, payload)
        else:
            heapq.heappush(self.pending, (tq, self._seq, tag, payload))
            self._seq += 1

    def _resolve(self, tq: float, tag: str, payload: Any) -> None:
        i = bisect.bisect_left(self.t, tq)
        if i < len(self.t) and self.t[i] == tq:
            self.sink(tag, tq, payload, self.x[i])
            return
        if i == 0 or i == len(self.t):  # before the truth (or its kept history), or after it
            self.dropped[tag] += 1
            return
        t0, t1 = self.t[i - 1], self.t[i]
        w = (tq - t0) / (t1 - t0)
        self.sink(tag, tq, payload, self.x[i - 1] + (self.x[i] - self.x[i - 1]) * w)

    def finish(self) -> None:
        for _, _, tag, _ in self.pending:
            self.dropped[tag] += 1
        self.pending = []

    def since(self, t0: float) -> list[tuple[float, np.ndarray]]:
        i = bisect.bisect_left(self.t, t0)
        return list(zip(self.t[i:], self.x[i:], strict=True))


# Truth vector layout: position, velocity, true aerodynamic force (ENU).
_POS, _VEL, _AERO = slice(0, 3), slice(3, 6), slice(6, 9)


@dataclass
class _Step:
    t_step: float
    p_from: np.ndarray
    p_to: np.ndarray
    t: array = field(default_factory=lambda: array("d"))
    y: array = field(default_factory=lambda: array("d"))

    @property
    def size(self) -> float:
        return float(np.linalg.norm(self.p_to - self.p_from))

    def add(self, t: float, pos: np.ndarray) -> None:
        if t >= self.t_step and t - self.t_step <= STEP_WINDOW_MAX_S and (not self.t or t > self.t[-1]):
            self.t.append(t)
            self.y.append(float(np.dot(pos - self.p_from, (self.p_to - self.p_from) / self.size)))


class _Collector:
    """Folds one log's messages into the summary's accumulators."""

    def __init__(self, path: Path, info: LogInfo) -> None:
        self.path = path
        self.has_truth = TRUTH_TOPIC in info.topics and info.topics[TRUTH_TOPIC].message_count > 0
        self.has_loop = ATTITUDE_LOOP_TOPIC in info.topics
        self.fields = {
            t: _Fields(path, t)
            for t in (TRUTH_TOPIC, REFERENCE_TOPIC, CONTROL_TOPIC, ESTIMATE_TOPIC, ATTITUDE_LOOP_TOPIC,
                      HEARTBEAT_TOPIC, RECIPE_TOPIC, CONTOURING_TOPIC, *EVENT_TOPICS)
        }
        self.truth = _Truth(self._paired)
        self.track = ErrorAccumulator()
        self.hold = ErrorAccumulator()
        self.velocity = ErrorAccumulator()
        self.seed003 = Seed003Collector()
        self.estimate = ErrorAccumulator()
        self.dist_error = ErrorAccumulator()
        self.dist_est_norm = ErrorAccumulator(1)
        self.dist_true_norm = ErrorAccumulator(1)
        self.model_drag = _model_drag(info)
        self.track_t = [math.inf, -math.inf]
        self.ref_t = [math.inf, -math.inf]
        self.hold_lo = np.full(3, math.inf)
        self.hold_hi = np.full(3, -math.inf)
        self.hold_speed = 0.0
        self.phase = ""
        self.last_ref: tuple[float, np.ndarray, np.ndarray, str] | None = None
        self.steps: list[StepResult] = []
        self.open_step: _Step | None = None
        self.solve_times = array("d")
        self.deadline_misses = 0
        self.control_ticks = 0
        self.last_control_t: float | None = None
        self.periods: Counter[float] = Counter()
        self.controllers: Counter[str] = Counter()
        self.fallbacks: Counter[int] = Counter()
        self.reasons: Counter[str] = Counter()
        self.events: list[FlightEvent] = []
        self.mode_changes: list[ModeChange] = []
        self._mode: tuple[int, bool] | None = None
        self._modes: list[tuple[float, int, bool, tuple[int, int] | None]] = []  # named at the end (autopilot)
        self.autopilot: tuple[int, int] | None = None  # (MAV_AUTOPILOT, MAV_TYPE) of the first autopilot heartbeat
        self.armed_ticks = 0
        self.saturated_ticks = 0
        self.airborne_s = 0.0
        self._last_truth: tuple[float, bool] | None = None
        self.recipe: dict[str, Any] = {}
        self.observer: SummaryObserver | None = None
        self.geometry = PathCollector(None, 0.0, "")  # summarize() gives it the log's mission
        self.gates = GateCollector([], None)  # ... and this one too

    # -- what to read
    def wants(self, topic: str) -> bool:
        return topic in self.fields  # heartbeats always: they say which autopilot's modes the log holds

    def add(self, msg: LogMessage) -> None:
        data, topic = msg.data, msg.topic
        t = _t_s(data, msg.log_time_ns)
        f = self.fields[topic]
        if topic == TRUTH_TOPIC:
            self._truth(f, data, t)
        elif topic == REFERENCE_TOPIC:
            self._reference(f, data, t)
        elif topic == CONTROL_TOPIC:
            self._control(f, data, t)
        elif topic == ESTIMATE_TOPIC:
            self._estimate(f, data, t)
        elif topic == ATTITUDE_LOOP_TOPIC:
            self._mode_sample(t, data.get("custom_mode"), data.get("armed"))
            if data.get("armed") is True:
                self.armed_ticks += 1
                self.saturated_ticks += data.get("saturated") is True
        elif topic == HEARTBEAT_TOPIC:
            autopilot, mav_type = data.get("autopilot"), data.get("type")
            if not isinstance(autopilot, int) or autopilot == MAV_AUTOPILOT_INVALID:
                return
            if self.autopilot is None:
                self.autopilot = (autopilot, mav_type if isinstance(mav_type, int) else 2)
            if not self.has_loop:
                base = data.get("base_mode")
                self._mode_sample(t, data.get("custom_mode"), isinstance(base, int) and bool(base & 128),
                                  (autopilot, mav_type if isinstance(mav_type, int) else 2))
        elif topic == RECIPE_TOPIC:
            self.recipe = {k: v for k, v in data.items() if k in FEASIBILITY_KEYS and isinstance(v, int | float)}
        elif topic == CONTOURING_TOPIC:
            self.geometry.contouring(data)
        elif len(self.events) < MAX_EVENTS:
            self.events.append(_event(topic, data, t))

    # -- per topic
    def _truth(self, f: _Fields, data: dict[str, Any], t: float) -> None:
        p_ned = f.vec(data, t, "pos_ned_m", 3)
        if p_ned is None:
            f.skipped += 1
            return
        v_ned = f.vec(data, t, "vel_ned_mps", 3) if "vel_ned_mps" in data else None
        a_ned = f.vec(data, t, "aero_force_ned_n", 3) if "aero_force_ned_n" in data else None
        nan3 = np.full(3, math.nan)
        x = np.concatenate([ned_to_enu(p_ned), nan3 if v_ned is None else ned_to_enu(v_ned),
                            nan3 if a_ned is None else ned_to_enu(a_ned)])
        self.truth.add(t, x)
        on_ground = data.get("on_ground")
        if isinstance(on_ground, bool):
            if self._last_truth is not None and not on_ground and not self._last_truth[1] and t > self._last_truth[0]:
                self.airborne_s += t - self._last_truth[0]
            self._last_truth = (t, on_ground)
        if self.open_step is not None:
            self.open_step.add(t, x[_POS])

    def _reference(self, f: _Fields, data: dict[str, Any], t: float) -> None:
        p = f.vec(data, t, "pos_enu_m", 3)
        phase = f.get(data, t, "phase")
        if not isinstance(phase, str):
            raise f.error(t, f"field 'phase' must be a string, got {phase!r}")
        if p is None:
            f.skipped += 1
            return
        v = f.vec(data, t, "vel_enu_mps", 3) if "vel_enu_mps" in data else None
        self.phase = phase
        self.ref_t = [min(self.ref_t[0], t), max(self.ref_t[1], t)]
        if phase == TRACK_PHASE:
            self.track_t = [min(self.track_t[0], t), max(self.track_t[1], t)]
            self._step_check(t, p, v)
            self.truth.query(t, "track", (p, v))
        elif self.open_step is not None:
            self._close_step()
        if phase in HOLD_PHASES:
            self.hold_lo, self.hold_hi = np.minimum(self.hold_lo, p), np.maximum(self.hold_hi, p)
            if v is not None:
                self.hold_speed = max(self.hold_speed, float(np.abs(v).max()))
            self.truth.query(t, "hold", p)
        self.last_ref = (t, p, v if v is not None else np.zeros(3), phase)

    def _step_check(self, t: float, p: np.ndarray, v: np.ndarray | None) -> None:
        prev = self.last_ref
        if prev is None or prev[3] != TRACK_PHASE or v is None:
            return
        jump = float(np.linalg.norm(p - prev[1]))
        still = float(np.abs(v).max()) < _STILL_MPS and float(np.abs(prev[2]).max()) < _STILL_MPS
        if jump > STEP_MIN_M and still:
            if self.open_step is not None:
                self._close_step()
            self.open_step = _Step(t, prev[1].copy(), p.copy())
            for ts, x in self.truth.since(t):  # truth at the step's own instant may have come first
                self.open_step.add(ts, x[_POS])

    def _close_step(self) -> None:
        step, self.open_step = self.open_step, None
        if step is None or len(step.t) < 2:
            return
        metrics = step_response(np.asarray(step.t), np.asarray(step.y), initial=0.0, target=step.size,
                                t_step_s=step.t_step)
        self.steps.append(StepResult(step.t_step, tuple(step.p_from.tolist()), tuple(step.p_to.tolist()),
                                     step.size, metrics))

    def _control(self, f: _Fields, data: dict[str, Any], t: float) -> None:
        self.control_ticks += 1
        solve = f.number(data, t, "solve_time_s")
        if solve is not None and solve >= 0.0:
            self.solve_times.append(solve)
        if data.get("deadline_miss") is True:
            self.deadline_misses += 1
        self.controllers[str(data.get("controller", "?"))] += 1
        level = data.get("fallback_level")
        if isinstance(level, int | float) and not isinstance(level, bool) and math.isfinite(level) and level > 0:
            self.fallbacks[int(level)] += 1
            self.reasons[str(data.get("fallback_reason") or "?")] += 1
        period = round(t - self.last_control_t, 6) if self.last_control_t is not None else 0.0
        if period > 0.0 and len(self.periods) < 10_000:
            self.periods[period] += 1
        self.last_control_t = t

    def _estimate(self, f: _Fields, data: dict[str, Any], t: float) -> None:
        p = f.vec(data, t, "pos_enu_m", 3)
        if p is None:
            f.skipped += 1
            return
        if not self.has_truth:  # a flight without ground truth (a real vehicle): the estimate stands in
            v = f.vec(data, t, "vel_enu_mps", 3) if "vel_enu_mps" in data else None
            self.truth.add(t, np.concatenate([p, np.full(3, math.nan) if v is None else v, np.full(3, math.nan)]))
            return
        self.truth.query(t, "estimate", p)
        d = f.vec(data, t, "dist_enu_n", 3) if "dist_enu_n" in data else None
        if d is not None and self.phase == TRACK_PHASE:
            self.truth.query(t, "disturbance", d)

    def _mode_sample(self, t: float, custom_mode: Any, armed: Any, sender: tuple[int, int] | None = None) -> None:
        """A mode sample; its name waits for the end of the pass, when the log's autopilot is known (the
        plant's attitude loop may come before the first heartbeat)."""
        if not isinstance(custom_mode, int) or not isinstance(armed, bool):
            return
        state = (custom_mode, armed)
        if state != self._mode and len(self._modes) < MAX_MODE_CHANGES:
            self._modes.append((t, custom_mode, armed, sender))
        self._mode = state

    def name_modes(self, default: tuple[int, int] | None) -> None:
        """Mode changes named by the autopilot that sent them (else the log's): PX4 and ArduPilot differ."""
        fallback = self.autopilot or default or (MAV_AUTOPILOT_PX4, 2)
        self.mode_changes = [ModeChange(t, autopilot_mode_name(*(sender or fallback), mode), armed)
                             for t, mode, armed, sender in self._modes]

    # -- paired with truth
    def _paired(self, tag: str, t: float, payload: Any, x: np.ndarray) -> None:
        if self.observer is not None:
            self.observer.paired(tag, t, payload, x)
        if tag == "track":
            p, v = payload
            self.track.add(x[_POS] - p)
            self.geometry.track(t, x[_POS], p)
            self.gates.sample(t, x[_POS], p)
            self.seed003.track(t, x[_POS], p, x[_VEL], v)
            if v is not None and np.all(np.isfinite(x[_VEL])):
                self.velocity.add(x[_VEL] - v)
        elif tag == "hold":
            self.hold.add(x[_POS] - payload)
            self.geometry.hold(t, x[_POS])
            self.gates.sample(t, x[_POS])
        elif tag == "estimate":
            self.estimate.add(x[_POS] - payload)
        elif tag == "disturbance" and np.all(np.isfinite(x[_AERO])):
            d_true = x[_AERO] + (self.model_drag * x[_VEL] if self.model_drag is not None else 0.0)
            if np.all(np.isfinite(d_true)):
                self.dist_error.add(payload - d_true)
                self.dist_est_norm.add(np.array([np.linalg.norm(payload)]))
                self.dist_true_norm.add(np.array([np.linalg.norm(d_true)]))

    def finish(self) -> None:
        self.truth.finish()
        self.name_modes(None)
        if self.open_step is not None:
            self._close_step()


def autopilot_mode_name(autopilot: int, mav_type: int, custom_mode: int) -> str:
    """A HEARTBEAT's custom mode as its autopilot names it: ArduPilot's mode numbers by vehicle type (copter:
    STABILIZE, GUIDED, LAND, ...; pymavlink's tables), PX4's main/sub mode otherwise."""
    if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        names = mavutil.mode_mapping_bynumber(mav_type) or mavutil.mode_mapping_acm
        return str(names.get(custom_mode, f"MODE_{custom_mode}"))
    return px4_mode_name(custom_mode)


def flight_span_s(info: LogInfo) -> float:
    """The flight's duration: the topics' first to last message, where a message at log time 0 on the
    companion's events or its received MAVLink does not open the span. The companion stamps with the
    autopilot's clock, which is 0 until its first stamped message: a companion connecting to a PX4 booted an
    hour ago logs its first events and heartbeats at 0 and the rest from ~3458 s on (its boot time)."""
    firsts = [i.first_ns for i in info.topics.values() if i.first_ns is not None]
    lasts = [i.last_ns for i in info.topics.values() if i.last_ns is not None]
    if not firsts or not lasts:
        return info.duration_s
    clocked = [i.first_ns for topic, i in info.topics.items()
               if i.first_ns is not None and (i.first_ns > 0 or not _stamped_before_clock(topic))]
    start = min(clocked) if clocked else min(firsts)
    return max(0.0, (max(lasts) - start) * 1e-9)


def _stamped_before_clock(topic: str) -> bool:
    """Topics the companion may write before it knows the autopilot's clock (at log time 0)."""
    return topic == COMPANION_EVENTS_TOPIC or topic.startswith(MAVLINK_PREFIX)


def _event(topic: str, data: dict[str, Any], t: float) -> FlightEvent:
    if "name" in data and "level" in data:  # a foxglove.Log line: name is "<process>.<kind>"
        ts = data.get("timestamp")
        if isinstance(ts, dict):
            with contextlib.suppress(TypeError, ValueError):
                t = float(ts.get("sec", 0)) + 1e-9 * float(ts.get("nsec", 0))
        kind = str(data.get("name", "")).partition(".")[2]
        level = data.get("level")
        return FlightEvent(t, topic, kind, str(data.get("message", "")), level if isinstance(level, int) else 2)
    return FlightEvent(t, topic, str(data.get("kind", "")), str(data.get("message", "")))


# --------------------------------------------------------------------------------------------- parts


def _int(text: str | None) -> int | None:
    """A number from a metadata string; a damaged one is None (metadata is advice, never a crash)."""
    try:
        return int(text) if text else None
    except ValueError:
        return None


def _model_drag(info: LogInfo) -> np.ndarray | None:
    text = info.metadata.get("vehicle_model", {}).get("drag_lin_n_per_mps")
    try:
        drag = np.asarray(json.loads(text), dtype=float) if text else None
    except (ValueError, TypeError):
        return None
    return drag if drag is not None and drag.shape == (3,) and np.all(np.isfinite(drag)) else None


def _incomplete_parts(info: LogInfo) -> tuple[str, ...]:
    merge = info.metadata.get(MERGE_METADATA)
    if not merge:
        return ()
    out = []
    for i in range(min(_int(merge.get("parts")) or 0, 64)):
        key = f"part{i}"
        if merge.get(f"{key}.complete") == "true" and f"{key}.error" not in merge:
            continue
        why = merge.get(f"{key}.error") or (
            f"unfinished, truncated at byte {merge.get(f'{key}.truncated_at_byte', '?')}"
        )
        out.append(f"{merge.get(f'{key}.path', key)}: {why}")
    return tuple(out)


def _seen_until(info: LogInfo, process: str) -> float | None:
    """How long the other process saw this one alive: the last of what it logged receiving from it."""
    if process == "companion":
        ends = [i.last_ns for t, i in info.topics.items()
                if t in (SETPOINT_TOPIC, SETPOINT_REJECTED_TOPIC) or t.startswith("/plant/mavlink_rx/")]
    elif process == "plant":
        ends = [i.last_ns for t, i in info.topics.items() if t.startswith("mavlink/")]
    else:
        return None
    ends = [e for e in ends if e is not None]
    return max(ends) * 1e-9 if ends else None


def _parts(info: LogInfo) -> tuple[PartState, ...]:
    merge = info.metadata.get(MERGE_METADATA)
    if not merge:  # a single process's file
        if info.complete:
            return ()
        why = f"unfinished, truncated at byte {info.truncated_at_byte}, {info.bytes_lost} bytes lost"
        process = info.profile.removeprefix("mpcflight-")
        return (PartState(str(info.path), process, False, why, info.end_ns and info.end_ns * 1e-9, None, None),)
    out = []
    for i in range(min(_int(merge.get("parts")) or 0, 64)):
        key = f"part{i}"
        complete = merge.get(f"{key}.complete") == "true" and f"{key}.error" not in merge
        why = "" if complete else merge.get(f"{key}.error") or (
            f"unfinished, truncated at byte {merge.get(f'{key}.truncated_at_byte', '?')}, "
            f"{merge.get(f'{key}.bytes_lost', '?')} bytes unreadable")
        process = merge.get(f"{key}.profile", "").removeprefix("mpcflight-")
        end = _int(merge.get(f"{key}.end_ns"))
        end_s = end * 1e-9 if end is not None else None
        seen = None if complete else _seen_until(info, process)
        lost = max(0.0, seen - end_s) if (seen is not None and end_s is not None) else None
        out.append(PartState(merge.get(f"{key}.path", key), process, complete, why, end_s, seen, lost))
    return tuple(out)


def _feasibility(collector: _Collector) -> tuple[dict[str, float], str]:
    if collector.recipe:
        return {k: float(v) for k, v in collector.recipe.items()}, RECIPE_TOPIC
    return {}, ""


# --------------------------------------------------------------------------------------------- summary


class SummaryObserver:
    """Something that wants the same pass's messages (the report's time series) and the truth pairings.

    ``paired(tag, t_s, payload, truth)``: tag "track" (payload (p_ref, v_ref)), "hold" (p_ref), "estimate"
    (p_est) or "disturbance" (d_est); truth = [pos, vel, aero force] ENU interpolated at t_s."""

    def wants(self, topic: str) -> bool:
        return False

    def add(self, msg: LogMessage) -> None:
        pass

    def paired(self, tag: str, t_s: float, payload: Any, truth: np.ndarray) -> None:
        pass


def summarize(path: Path | str, observer: SummaryObserver | None = None) -> FlightSummary:
    """The flight's numbers from a (merged) run log: one inspect pass and one streaming read."""
    path = Path(path)
    info = inspect(path)
    c = _Collector(path, info)
    c.observer = observer
    mission, why = attached_mission(str(path), info)
    c.geometry = PathCollector.for_mission(mission, why)
    c.gates = GateCollector.for_mission(mission, why)
    wants: Callable[[str], bool] = c.wants
    if observer is not None:
        wants = lambda topic: c.wants(topic) or observer.wants(topic)  # noqa: E731
    for msg in read_messages(path, wants):
        if msg.topic in c.fields and c.wants(msg.topic):
            c.add(msg)
        if observer is not None and observer.wants(msg.topic):
            observer.add(msg)
    c.finish()

    warnings: list[str] = []
    for f in c.fields.values():
        if f.skipped:
            warnings.append(f"{f.topic}: {f.skipped} samples with null or non-finite values skipped")
    if not c.has_truth:
        if c.estimate.count == 0 and c.truth.t:
            warnings.append(f"no {TRUTH_TOPIC}: tracking errors are against the EKF estimate")
        else:
            warnings.append(f"no {TRUTH_TOPIC} messages: no tracking error")
    if c.ref_t[0] == math.inf:
        warnings.append(f"no {REFERENCE_TOPIC} messages: no tracking error")
    if not c.control_ticks:
        warnings.append(f"no {CONTROL_TOPIC} messages: no solver statistics")
    dropped = max(c.truth.dropped["track"], c.truth.dropped["hold"])
    if dropped:
        warnings.append(f"{dropped} reference samples outside the truth's time span")
    if c.truth.out_of_order:
        warnings.append(f"{c.truth.out_of_order} truth samples out of time order skipped")

    spread = float(np.max(c.hold_hi - c.hold_lo)) if np.all(np.isfinite(c.hold_lo)) else math.inf
    is_hover = spread < _STATIONARY_M and c.hold_speed < _STATIONARY_M
    parts = _parts(info)
    incomplete = tuple(f"{p.path}: {p.why}" for p in parts if not p.complete) or _incomplete_parts(info)
    run = info.metadata.get("run", {})
    track = c.track.stats()
    seed003 = c.seed003.result() if track is not None else None
    dist = None
    if c.dist_error.count:
        est_norm, true_norm = c.dist_est_norm.stats(), c.dist_true_norm.stats()
        assert est_norm is not None and true_norm is not None
        dist = DisturbanceStats(c.dist_error.count, est_norm.axis_mean_m[0], est_norm.axis_std_m[0],
                                true_norm.axis_mean_m[0], c.dist_error.stats(),  # type: ignore[arg-type]
                                c.model_drag is not None)
    period = c.periods.most_common(1)[0][0] if c.periods else None
    feasibility, feasibility_source = _feasibility(c)
    path_result = c.geometry.metrics("plant" if c.has_truth else "estimate")
    return FlightSummary(
        path=path,
        log_complete=info.complete and not incomplete,
        incomplete_parts=incomplete,
        duration_s=flight_span_s(info),
        is_hover=is_hover,
        track=track,
        track_duration_s=max(0.0, c.track_t[1] - c.track_t[0]) if c.track_t[0] < math.inf else 0.0,
        hover=c.hold.stats() if is_hover else None,
        estimate=c.estimate.stats(),
        solve=solve_time_stats(np.frombuffer(c.solve_times), period) if c.solve_times else None,
        control_ticks=c.control_ticks,
        deadline_misses=c.deadline_misses,
        controllers=dict(c.controllers),
        fallbacks=dict(sorted(c.fallbacks.items())),
        fallback_reasons=dict(c.reasons),
        events=tuple(c.events),
        warnings=tuple(warnings),
        mission=run.get("mission", ""),
        controller=run.get("controller", ""),
        seed=run.get("seed", ""),
        version=run.get("version", ""),
        truth_source="plant" if c.has_truth else "estimate",
        velocity=c.velocity.stats(),
        global_error_m=seed003.global_error_m if seed003 is not None else None,
        seed003=seed003,
        flight_time_s=max(0.0, c.ref_t[1] - c.ref_t[0]) if c.ref_t[0] < math.inf else 0.0,
        airborne_s=c.airborne_s,
        steps=tuple(c.steps),
        disturbance=dist,
        mode_changes=tuple(c.mode_changes),
        saturation_fraction=c.saturated_ticks / c.armed_ticks if c.armed_ticks else None,
        feasibility=feasibility,
        feasibility_source=feasibility_source,
        parts=parts,
        control_period_s=period,
        model_drag_n_per_mps=tuple(c.model_drag.tolist()) if c.model_drag is not None else None,
        path_metrics=path_result,
        contouring=c.geometry.contouring_stats(),
        path_note=c.geometry.note,
        gate_passes=c.gates.result("plant" if c.has_truth else "estimate"),
        gate_note=c.gates.note,
    )


# --------------------------------------------------------------------------------------------- printing


def _cm(value_m: float) -> str:
    return f"{value_m * 100.0:.1f} cm"


def _error_row(stats: ErrorStats) -> str:
    axes = " ".join(f"{a}={_cm(v)}" for a, v in zip("xyz", stats.axis_rmse_m, strict=False))
    return (
        f"RMSE {_cm(stats.rmse_m)}  mean {_cm(stats.mean_m)} ± {_cm(stats.std_m)}  max {_cm(stats.max_m)}"
        f"  (RMSE per axis {axes}; n={stats.count})"
    )


def _mean_std(values: list[float]) -> str:
    arr = np.asarray(values, dtype=float)
    return f"{arr.mean():.2f} ± {arr.std():.2f}"


def describe_parts(summary: FlightSummary) -> list[str]:
    """One line per cut-short part: where it stops and how much the other process saw beyond that."""
    lines = []
    for p in summary.parts:
        if p.complete:
            continue
        text = f"{p.process or 'part'} log {p.path}: {p.why}"
        if p.end_s is not None:
            text += f"; its data ends at t={p.end_s:.2f} s"
        if p.lost_s is not None:
            text += f", {p.lost_s:.2f} s before the other process last saw it (lost)"
        lines.append(text)
    return lines or list(summary.incomplete_parts)


def path_rows(summary: FlightSummary) -> list[tuple[str, str]]:
    """The path metrics and a contouring controller's own view, as (label, text) rows."""
    rows = []
    if (p := summary.path_metrics) is not None:
        laps = ", ".join(f"{x:.2f}" for x in p.lap_times_s[:8]) + (" ..." if p.laps > 8 else "")
        lap_text = f"{p.laps} lap{'s' if p.laps != 1 else ''}" + (f": {laps} s" if p.laps else "")
        rows.append(("path", f"contour {_cm(p.contour_mean_m)} ± {_cm(p.contour_std_m)}  max {_cm(p.contour_max_m)}"
                             f"  {lap_text}  progress {p.progress_m:.2f} of {p.end_m:.2f} m, "
                             f"{p.progress_mean_mps:.2f} m/s mean, {p.progress_max_mps:.2f} max (n={p.samples})"))
    if (c := summary.contouring) is not None:
        rows.append(("contouring", f"controller's own: contour {_cm(c.contour_mean_m)} ± {_cm(c.contour_std_m)}  "
                                   f"max {_cm(c.contour_max_m)}  lag {_cm(c.lag_mean_m)} ± {_cm(c.lag_std_m)}  "
                                   f"v_s {c.progress_rate_mean_mps:.2f} m/s mean, {c.progress_rate_max_mps:.2f} max  "
                                   f"lap {c.laps}{'  done' if c.done else ''} (n={c.samples})"))
    if (g := summary.gate_passes) is not None:
        margin = g.min_margin_m
        missed = ", ".join(str(x.index) for x in g.gates if not x.passed)
        rows.append(("gates", f"{g.passed}/{g.total} passed{' in order' if g.in_order else ', not in order'}"
                              + (f", min margin {_cm(margin)}" if margin is not None else "")
                              + (f"  (missed: gate {missed})" if missed else "")))
    if summary.path_note and (summary.path_metrics is not None or summary.contouring is not None):
        rows.append(("path note", summary.path_note))
    return rows


def format_summary(summary: FlightSummary) -> str:
    """A compact two-column table for the terminal (plain text, no colour codes)."""
    table = Table(title=f"Flight summary: {summary.path.name}", show_header=False, box=None, padding=(0, 1))
    table.add_column(style="bold", no_wrap=True)
    table.add_column()
    if summary.log_complete:
        log_state = "complete"
    else:
        log_state = "INCOMPLETE" + "".join(f"\n{line}" for line in describe_parts(summary))
    table.add_row("log", log_state)
    if summary.mission:
        table.add_row("mission", f"{summary.mission} (controller {summary.controller or '?'}, seed {summary.seed})")
    table.add_row("duration", f"{summary.duration_s:.2f} s")
    if summary.track is not None:
        table.add_row("tracking", f"{_error_row(summary.track)}  over {summary.track_duration_s:.1f} s")
    if summary.hover is not None:
        table.add_row("hover", _error_row(summary.hover))
    if summary.track is None and summary.hover is None:
        table.add_row("tracking", "n/a")
    if (m := summary.seed003) is not None:
        vel = (f"{m.velocity_error_mps:.3f} m/s (sum {m.velocity_error_sum_mps:.2f})"
               if m.velocity_error_mps is not None and m.velocity_error_sum_mps is not None else "n/a")
        done = summary.completion_time_s
        when = (f"{done:.2f} s" if done is not None else "not completed") if summary.gate_passes is not None \
            else f"{done:.2f} s (track)" if done is not None else "n/a"
        table.add_row("003 metrics", f"global error {m.global_error_m:.3f} m  step error {m.step_error_m:.4f} m  "
                      f"velocity error {vel}  flight time {when}  (20 Hz, n={m.samples})")
    for label, text in path_rows(summary):
        table.add_row(label, text)
    if summary.steps:
        s = [x.metrics for x in summary.steps]
        rise = [m.rise_time_s for m in s if m.rise_time_s is not None]
        settle = [m.settling_time_s for m in s if m.settling_time_s is not None]
        table.add_row("step response", f"{len(s)} steps: rise {_mean_std(rise) if rise else 'n/a'} s  overshoot "
                      f"{_mean_std([m.overshoot_pct for m in s])} %  settling "
                      f"{_mean_std(settle) if settle else 'n/a'} s")
    if summary.estimate is not None:
        table.add_row("EKF position", _error_row(summary.estimate))
    if summary.disturbance is not None:
        d = summary.disturbance
        axes = " ".join(f"{a}={v:.3f}" for a, v in zip("xyz", d.error.axis_rmse_m, strict=False))
        table.add_row("disturbance", f"|d| {d.estimate_mean_n:.3f} ± {d.estimate_std_n:.3f} N (truth "
                      f"{d.truth_mean_n:.3f} N)  error per axis {axes} N rms")
    if summary.solve is not None:
        s = summary.solve
        table.add_row(
            "solve time",
            f"mean {s.mean_s * 1e3:.2f} ms  std {s.std_s * 1e3:.2f} ms  p99 {s.p99_s * 1e3:.2f} ms"
            f"  max {s.max_s * 1e3:.2f} ms (n={s.count})",
        )
    if summary.control_ticks:
        ctrl = ", ".join(f"{name} {n}" for name, n in sorted(summary.controllers.items()))
        table.add_row("control ticks", f"{summary.control_ticks} ({ctrl})")
        table.add_row("deadline misses", f"{summary.deadline_misses}")
        if summary.fallbacks:
            levels = ", ".join(f"level {lvl}: {n}" for lvl, n in summary.fallbacks.items())
            why = ", ".join(f"{r} {n}" for r, n in sorted(summary.fallback_reasons.items()))
            table.add_row("fallbacks", f"{levels} ticks ({why})")
        else:
            table.add_row("fallbacks", "none")
    if summary.feasibility:
        table.add_row("feasibility", "  ".join(f"{k.upper()} {100.0 * v:.1f} %" for k, v in summary.feasibility.items())
                      + f"  ({summary.feasibility_source})")
    if summary.mode_changes:
        modes = [f"{m.mode}{'' if m.armed else ' (disarmed)'}" for m in summary.mode_changes[:12]]
        table.add_row("modes", " → ".join(modes) + (" ..." if len(summary.mode_changes) > 12 else ""))
    if summary.saturation_fraction:
        table.add_row("saturation", f"{100.0 * summary.saturation_fraction:.1f} % of armed attitude-loop ticks")
    if summary.events:
        kinds = Counter(e.kind for e in summary.events)
        table.add_row("events", ", ".join(f"{k} {n}" for k, n in sorted(kinds.items())))
    for warning in summary.warnings:
        table.add_row("warning", warning)
    out = io.StringIO()
    Console(file=out, width=120, color_system=None, force_terminal=False, highlight=False).print(table)
    return out.getvalue()


def print_summary(path: Path, verb: str) -> FlightSummary | None:
    """Summarise a run's log and print it (stdout) as ``fly`` and ``run`` do after a flight; an unreadable log
    is one line on stderr naming ``verb``, not a crash: the flight itself is over."""
    try:
        summary = summarize(path)
    except (LogError, ValueError, OSError) as exc:
        print(f"{verb}: could not summarise {path}: {exc}", file=sys.stderr)
        return None
    print(format_summary(summary))
    return summary

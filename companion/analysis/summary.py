"""The summary ``fly`` prints after a run, computed from the merged run log.

Tracking error is p_true - p_ref at the reference (control) instants, truth interpolated from the plant's
100 Hz ground truth, in ENU (truth is logged in NED and converted with flightcore.frames).
"""

from __future__ import annotations

import io
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from companion.analysis.metrics import (
    ErrorStats,
    SolveTimeStats,
    error_stats,
    position_errors,
    solve_time_stats,
)
from flightcore.frames import ned_to_enu
from flightcore.logread import MERGE_METADATA, LogError, LogInfo, inspect, read_messages

__all__ = [
    "CONTROL_TOPIC",
    "ESTIMATE_TOPIC",
    "EVENT_TOPICS",
    "REFERENCE_TOPIC",
    "TRUTH_TOPIC",
    "FlightEvent",
    "FlightSummary",
    "format_summary",
    "summarize",
]

TRUTH_TOPIC = "/plant/truth"
REFERENCE_TOPIC = "/companion/reference"
CONTROL_TOPIC = "/companion/control"
ESTIMATE_TOPIC = "/companion/estimate"
EVENT_TOPICS = ("/plant/events", "/companion/events")
TRACK_PHASE = "track"
HOLD_PHASES = ("start_hold", "track", "end_hold")
_STATIONARY_M = 1e-3  # a reference that moves less than this (and has ~zero velocity) is a hover


@dataclass(frozen=True)
class FlightEvent:
    t_s: float
    source: str  # topic it came from
    kind: str
    message: str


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


class _Fields:
    """Typed access to one topic's payloads with errors that name the file, topic and field."""

    def __init__(self, path: Path, topic: str) -> None:
        self.path, self.topic = path, topic
        self.skipped = 0  # samples with a null (logged NaN) where a number was needed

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
        return np.asarray(value, dtype=float)

    def number(self, data: dict[str, Any], t_s: float, name: str) -> float | None:
        value = self.get(data, t_s, name)
        if value is None:
            return None
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise self.error(t_s, f"field '{name}' must be a number, got {value!r}")
        return float(value)


def _t_s(data: dict[str, Any], log_time_ns: int) -> float:
    t = data.get("t_s")
    if isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t):
        return float(t)
    return log_time_ns * 1e-9


def _incomplete_parts(info: LogInfo) -> tuple[str, ...]:
    merge = info.metadata.get(MERGE_METADATA)
    if not merge:
        return ()
    out = []
    for i in range(int(merge.get("parts", "0") or 0)):
        key = f"part{i}"
        if merge.get(f"{key}.complete") == "true" and f"{key}.error" not in merge:
            continue
        why = merge.get(f"{key}.error") or (
            f"unfinished, truncated at byte {merge.get(f'{key}.truncated_at_byte', '?')}"
        )
        out.append(f"{merge.get(f'{key}.path', key)}: {why}")
    return tuple(out)


def _truth_track(times: list[float], pos: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Sorted by time; repeated stamps keep the last sample (interpolation needs increasing times)."""
    t = np.asarray(times, dtype=float)
    p = np.asarray(pos, dtype=float).reshape(len(times), 3)
    order = np.argsort(t, kind="stable")
    t, p = t[order], p[order]
    keep = np.append(np.diff(t) > 0.0, True)
    return t[keep], p[keep]


def _errors_in(
    t_ref: np.ndarray, p_ref: np.ndarray, t_true: np.ndarray, p_true: np.ndarray, mask: np.ndarray
) -> tuple[ErrorStats | None, int]:
    """Error stats of the masked reference samples that fall inside the truth's time span."""
    if len(t_true) < 2:
        return None, int(np.count_nonzero(mask))
    inside = mask & (t_ref >= t_true[0]) & (t_ref <= t_true[-1])
    dropped = int(np.count_nonzero(mask & ~inside))
    if not np.any(inside):
        return None, dropped
    errors = position_errors(t_ref[inside], p_ref[inside], t_true, p_true)
    return error_stats(errors), dropped


def summarize(path: Path | str) -> FlightSummary:
    """The flight's headline numbers from a (merged) run log: one inspect pass, one read of five topics."""
    path = Path(path)
    info = inspect(path)
    warnings: list[str] = []

    truth_t: list[float] = []
    truth_p: list[np.ndarray] = []
    ref_t: list[float] = []
    ref_p: list[np.ndarray] = []
    ref_v: list[np.ndarray | None] = []
    ref_phase: list[str] = []
    est_t: list[float] = []
    est_p: list[np.ndarray] = []
    solve_times: list[float] = []
    deadline_misses = 0
    control_ticks = 0
    controllers: Counter[str] = Counter()
    fallbacks: Counter[int] = Counter()
    reasons: Counter[str] = Counter()
    events: list[FlightEvent] = []
    fields = {
        topic: _Fields(path, topic)
        for topic in (TRUTH_TOPIC, REFERENCE_TOPIC, CONTROL_TOPIC, ESTIMATE_TOPIC, *EVENT_TOPICS)
    }
    wanted = set(fields)

    for msg in read_messages(path, wanted):
        data, topic = msg.data, msg.topic
        t = _t_s(data, msg.log_time_ns)
        f = fields[topic]
        if topic == TRUTH_TOPIC:
            p_ned = f.vec(data, t, "pos_ned_m", 3)
            if p_ned is None:
                f.skipped += 1
                continue
            truth_t.append(t)
            truth_p.append(ned_to_enu(p_ned))
        elif topic == REFERENCE_TOPIC:
            p = f.vec(data, t, "pos_enu_m", 3)
            phase = f.get(data, t, "phase")
            if not isinstance(phase, str):
                raise f.error(t, f"field 'phase' must be a string, got {phase!r}")
            if p is None:
                f.skipped += 1
                continue
            ref_t.append(t)
            ref_p.append(p)
            ref_v.append(f.vec(data, t, "vel_enu_mps", 3) if "vel_enu_mps" in data else None)
            ref_phase.append(phase)
        elif topic == CONTROL_TOPIC:
            control_ticks += 1
            solve = f.number(data, t, "solve_time_s")
            if solve is not None and solve >= 0.0:
                solve_times.append(solve)
            if data.get("deadline_miss") is True:
                deadline_misses += 1
            controllers[str(data.get("controller", "?"))] += 1
            level = data.get("fallback_level")
            if isinstance(level, int | float) and not isinstance(level, bool) and level > 0:
                fallbacks[int(level)] += 1
                reasons[str(data.get("fallback_reason") or "?")] += 1
        elif topic == ESTIMATE_TOPIC:
            p = f.vec(data, t, "pos_enu_m", 3)
            if p is None:
                f.skipped += 1
                continue
            est_t.append(t)
            est_p.append(p)
        else:
            events.append(FlightEvent(t, topic, str(data.get("kind", "")), str(data.get("message", ""))))

    for f in fields.values():
        if f.skipped:
            warnings.append(f"{f.topic}: {f.skipped} samples with null (NaN) values skipped")
    if not truth_t:
        warnings.append(f"no {TRUTH_TOPIC} messages: no tracking error")
    if not ref_t:
        warnings.append(f"no {REFERENCE_TOPIC} messages: no tracking error")
    if not control_ticks:
        warnings.append(f"no {CONTROL_TOPIC} messages: no solver statistics")

    t_true, p_true = _truth_track(truth_t, truth_p) if truth_t else (np.zeros(0), np.zeros((0, 3)))
    t_ref = np.asarray(ref_t, dtype=float)
    p_ref = np.asarray(ref_p, dtype=float).reshape(len(ref_t), 3)
    phases = np.asarray(ref_phase, dtype=object)

    track_mask = phases == TRACK_PHASE
    track, dropped = _errors_in(t_ref, p_ref, t_true, p_true, track_mask)
    track_duration = float(t_ref[track_mask].max() - t_ref[track_mask].min()) if np.any(track_mask) else 0.0

    hold_mask = np.isin(phases, HOLD_PHASES) if len(phases) else np.zeros(0, dtype=bool)
    is_hover = False
    if np.any(hold_mask):
        spread = float(np.ptp(p_ref[hold_mask], axis=0).max())
        vels = [v for v, m in zip(ref_v, hold_mask, strict=True) if m and v is not None]
        speed = max((float(np.abs(v).max()) for v in vels), default=0.0)
        is_hover = spread < _STATIONARY_M and speed < _STATIONARY_M
    hover, hover_dropped = _errors_in(t_ref, p_ref, t_true, p_true, hold_mask) if is_hover else (None, 0)
    if max(dropped, hover_dropped):
        warnings.append(f"{max(dropped, hover_dropped)} reference samples outside the truth's time span")

    estimate = None  # p_true - p_estimate at the estimate's instants
    if est_t:
        t_est = np.asarray(est_t, dtype=float)
        estimate, _ = _errors_in(t_est, np.asarray(est_p), t_true, p_true, np.ones(len(t_est), dtype=bool))

    incomplete = _incomplete_parts(info)
    return FlightSummary(
        path=path,
        log_complete=info.complete and not incomplete,
        incomplete_parts=incomplete,
        duration_s=info.duration_s,
        is_hover=is_hover,
        track=track,
        track_duration_s=track_duration,
        hover=hover,
        estimate=estimate,
        solve=solve_time_stats(solve_times) if solve_times else None,
        control_ticks=control_ticks,
        deadline_misses=deadline_misses,
        controllers=dict(controllers),
        fallbacks=dict(sorted(fallbacks.items())),
        fallback_reasons=dict(reasons),
        events=tuple(events),
        warnings=tuple(warnings),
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


def format_summary(summary: FlightSummary) -> str:
    """A compact two-column table for the terminal (plain text, no colour codes)."""
    table = Table(title=f"Flight summary: {summary.path.name}", show_header=False, box=None, padding=(0, 1))
    table.add_column(style="bold", no_wrap=True)
    table.add_column()
    if summary.log_complete:
        log_state = "complete"
    else:
        log_state = "INCOMPLETE" + ("".join(f"\n{p}" for p in summary.incomplete_parts))
    table.add_row("log", log_state)
    table.add_row("duration", f"{summary.duration_s:.2f} s")
    if summary.track is not None:
        table.add_row("tracking", f"{_error_row(summary.track)}  over {summary.track_duration_s:.1f} s")
    if summary.hover is not None:
        table.add_row("hover", _error_row(summary.hover))
    if summary.track is None and summary.hover is None:
        table.add_row("tracking", "n/a")
    if summary.estimate is not None:
        table.add_row("EKF position", _error_row(summary.estimate))
    if summary.solve is not None:
        s = summary.solve
        table.add_row(
            "solve time",
            f"mean {s.mean_s * 1e3:.2f} ms  p99 {s.p99_s * 1e3:.2f} ms  max {s.max_s * 1e3:.2f} ms"
            f" (n={s.count})",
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
    if summary.events:
        kinds = Counter(e.kind for e in summary.events)
        table.add_row("events", ", ".join(f"{k} {n}" for k, n in sorted(kinds.items())))
    for warning in summary.warnings:
        table.add_row("warning", warning)
    out = io.StringIO()
    Console(file=out, width=120, color_system=None, force_terminal=False, highlight=False).print(table)
    return out.getvalue()

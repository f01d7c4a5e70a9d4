"""Path metrics: how closely and how fast a flight followed its mission's geometry, one definition for every
controller, so that contouring (MPCC) and time-based (LMPC, NMPC) flights compare on the same terms (seed 000's
table: lap time, mean / std / max contour error).

The path is the mission's own geometry (``companion.mission.paths.contouring_path`` of its track: a ``path``
trajectory's spline, or one lap of a closed shape), placed where the flight flew it. The placement (the take-off
point, docs/missions.md "Placement") is not in the log as a number; it is found from the logged reference: every
track-phase reference point of a time-based flight lies on the placed geometry (and so does an MPCC's progress
point), so the offset is the one that puts them on it (Gauss-Newton on their normal distances, from the first
track point against the path's start). ``reference_off_path_m`` says how well it fits (~0: the log's reference
is the mission's geometry).

The vehicle's position (the plant's truth, else the EKF estimate, at the track's reference instants: the samples
the tracking error uses) is projected onto the path in time order, each sample at the nearest point within a
window around the previous one (``ArcLengthPath.nearest_s``; never across a crossing of the path with itself),
and unwrapped over laps. Then:

* contour error: the distance from the position to its projection, over the track phase; mean / std / max.
* lap times: the time between crossings of multiples of the lap length (less ``LAP_TOLERANCE_M``, so a vehicle
  that settles a millimetre short of the end still completes its last lap), the first from the track's start.
  The end hold counts for the crossing only: a time-based controller lagging its reference reaches the end
  just after the track phase does.
* progress speed: the distance along the path per second, mean over the track, max over ``PROGRESS_BASELINE_S``.

A contouring flight's own view (``/companion/contouring``: its contour and lag errors against its progress
point, its progress speed) is summarised beside it (``ContouringStats``).
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.mission.paths import ArcLengthPath, contouring_path
from companion.mission.schema import Mission, MissionError, parse_mission
from companion.mission.trajectories import TrajectoryError
from mpcflight.analysis.metrics import ErrorAccumulator
from mpcflight.logread import LogError, LogInfo, read_attachments

__all__ = [
    "CONTOURING_TOPIC",
    "ContouringStats",
    "PathCollector",
    "PathMetrics",
    "fit_offset",
    "mission_geometry",
    "path_metrics",
    "project_sequence",
]

CONTOURING_TOPIC = "/companion/contouring"
MISSION_ATTACHMENT = "mission.yaml"
SHAPES = ("lissajous", "figure_eight", "circle", "polygon")  # judged when their geometry closes
WINDOW_M = 1.0  # projection window around the previous sample's s ...
WINDOW_LAP_FRACTION = 0.125  # ... and at most this share of a lap (a figure-eight's crossing is half a lap away)
LAP_TOLERANCE_M = 0.01  # a lap ends at k x length - this
PROGRESS_BASELINE_S = 0.2  # the max progress speed is over at least this long (noise of an estimate)
FIT_SPACING_S = 0.1  # reference points used for the placement fit: at most 10 per second ...
FIT_MAX_POINTS = 300  # ... and the first 300 of them (30 s of track: enough curvature to pin the offset)
FIT_ITERATIONS = 6
OFF_PATH_NOTE_M = 0.02  # a reference farther than this from the placed path: said in the note


def mission_geometry(mission: Mission) -> tuple[ArcLengthPath | None, float, str]:
    """(unplaced path, distance to the end, "") for a mission flown along a path or a closed shape, else
    (None, 0, why not)."""
    kind = mission.trajectory.type
    if kind != "path" and kind not in SHAPES:
        return None, 0.0, f"a {kind} trajectory is not a path or a closed shape"
    if kind == "polygon" and not getattr(mission.trajectory, "closed", True):
        return None, 0.0, "an open polygon is not a closed shape"
    try:
        path, end_m = contouring_path(mission.trajectory_obj())
    except (TrajectoryError, ValueError) as exc:
        return None, 0.0, f"no path from the trajectory ({exc})"
    if kind != "path" and not path.closed:
        return None, 0.0, f"the {kind} does not close (a part of its period)"
    return path, end_m, ""


def _window(path: ArcLengthPath) -> float:
    return min(WINDOW_M, WINDOW_LAP_FRACTION * path.length_m) if path.closed else min(WINDOW_M, path.length_m)


def project_sequence(path: ArcLengthPath, pos_enu_m: np.ndarray, s0_m: float = 0.0) -> np.ndarray:
    """The path parameter of each position (n, 3), in order: the nearest point within a window around the
    previous one (the first around ``s0_m``), unwrapped over laps of a closed path (it may go below 0 or past
    one lap)."""
    pos = np.asarray(pos_enu_m, dtype=float).reshape(-1, 3)
    out = np.empty(len(pos))
    window, length = _window(path), path.length_m
    s_un, s_wrapped = float(s0_m), float(path.wrap(s0_m))
    for i, p in enumerate(pos):
        s = path.nearest_s(p, s_wrapped, window)
        if path.closed:
            s_un += (s - s_wrapped + 0.5 * length) % length - 0.5 * length
        else:
            s_un = s
        s_wrapped = s
        out[i] = s_un
    return out


def fit_offset(path: ArcLengthPath, points_enu_m: np.ndarray, offset0_enu_m: np.ndarray
               ) -> tuple[np.ndarray, float]:
    """The shift that puts points known to lie on the placed path on ``path`` (least squares of their normal
    distances, Gauss-Newton from ``offset0_enu_m``), and the largest distance left. Along a straight stretch
    the along-path component cannot be seen; it stays the guess's."""
    pts = np.asarray(points_enu_m, dtype=float).reshape(-1, 3)
    offset = np.asarray(offset0_enu_m, dtype=float).reshape(3).copy()
    for _ in range(FIT_ITERATIONS):
        s = project_sequence(path, pts - offset)
        tangent = path.tangent(s)
        residual = pts - offset - path.position(s)
        normal = np.eye(3)[None, :, :] - tangent[:, :, None] * tangent[:, None, :]  # I - t t^T per point
        step = np.linalg.lstsq(normal.sum(axis=0), np.einsum("nij,nj->i", normal, residual), rcond=1e-6)[0]
        offset += step
        if float(np.linalg.norm(step)) < 1e-9:
            break
    s = project_sequence(path, pts - offset)
    residual = pts - offset - path.position(s)
    return offset, float(np.max(np.linalg.norm(residual, axis=1))) if len(pts) else math.nan


@dataclass(frozen=True)
class PathMetrics:
    """The vehicle against the mission's placed path over the track (lengths m, times s)."""

    source: str  # whose position: "plant" (ground truth) or "estimate"
    samples: int  # track-phase samples projected
    length_m: float  # one lap
    end_m: float  # the track's distance along the path (laps x length for a closed one)
    closed: bool
    offset_enu_m: tuple[float, float, float]  # the placement found
    reference_off_path_m: float  # the largest distance of the logged reference from the placed path
    contour_mean_m: float
    contour_std_m: float
    contour_max_m: float
    lap_times_s: tuple[float, ...]  # one per completed lap (an open path: its end reached)
    progress_m: float  # along the path (unwrapped) at the track's last sample
    progress_mean_mps: float
    progress_max_mps: float
    track_duration_s: float

    @property
    def laps(self) -> int:
        return len(self.lap_times_s)

    @property
    def lap_time_mean_s(self) -> float | None:
        return float(np.mean(self.lap_times_s)) if self.lap_times_s else None


@dataclass(frozen=True)
class ContouringStats:
    """A contouring controller's own view, from ``/companion/contouring`` (its errors against its progress point)."""

    samples: int
    contour_mean_m: float
    contour_std_m: float
    contour_max_m: float
    lag_mean_m: float  # signed: + ahead of the progress point
    lag_std_m: float
    lag_max_abs_m: float
    progress_rate_mean_mps: float  # the planned progress speed v_s
    progress_rate_max_mps: float
    progress_m: float  # the last logged
    end_m: float
    length_m: float
    laps: int  # completed, the last logged
    done: bool  # the controller said it reached the end


def _crossings(t: np.ndarray, s: np.ndarray, targets: list[float]) -> list[float]:
    """The first time ``s`` reaches each target (in order), interpolated between samples; stops at the first
    target never reached."""
    out: list[float] = []
    for target in targets:
        idx = np.flatnonzero(s >= target)
        if idx.size == 0:
            break
        i = int(idx[0])
        if i == 0:
            out.append(float(t[0]))
            continue
        w = (target - s[i - 1]) / (s[i] - s[i - 1]) if s[i] != s[i - 1] else 1.0
        out.append(float(t[i - 1] + w * (t[i] - t[i - 1])))
    return out


def _max_rate(t: np.ndarray, s: np.ndarray) -> float:
    """The largest progress per second over at least ``PROGRESS_BASELINE_S`` (the whole span if shorter)."""
    if len(t) < 2:
        return math.nan
    if t[-1] - t[0] <= PROGRESS_BASELINE_S:
        return float((s[-1] - s[0]) / (t[-1] - t[0])) if t[-1] > t[0] else math.nan
    j = np.flatnonzero(t - t[0] >= PROGRESS_BASELINE_S)
    i = np.searchsorted(t, t[j] - PROGRESS_BASELINE_S, side="right") - 1
    return float(np.max((s[j] - s[i]) / (t[j] - t[i])))


def path_metrics(
    path: ArcLengthPath, end_m: float, t_s: np.ndarray, pos_enu_m: np.ndarray, ref_enu_m: np.ndarray,
    source: str = "plant", after_t_s: np.ndarray | None = None, after_pos_enu_m: np.ndarray | None = None,
) -> PathMetrics | None:
    """The metrics of positions ``pos_enu_m`` at the track's instants ``t_s`` (ascending) whose reference was
    ``ref_enu_m``, against the unplaced ``path``; ``after_*``: positions after the track (the end hold), for
    the last lap's crossing only. None without track samples."""
    t = np.asarray(t_s, dtype=float)
    pos = np.asarray(pos_enu_m, dtype=float).reshape(-1, 3)
    ref = np.asarray(ref_enu_m, dtype=float).reshape(-1, 3)
    if len(t) == 0:
        return None
    keep = [0]
    for i in range(1, len(t)):
        if len(keep) >= FIT_MAX_POINTS:
            break
        if t[i] - t[keep[-1]] >= FIT_SPACING_S:
            keep.append(i)
    offset, off_path = fit_offset(path, ref[keep], ref[0] - path.position(0.0))
    placed = path.moved(offset)
    t_after = np.zeros(0) if after_t_s is None else np.asarray(after_t_s, dtype=float)
    p_after = np.zeros((0, 3)) if after_pos_enu_m is None else np.asarray(after_pos_enu_m, dtype=float).reshape(-1, 3)
    s_all = project_sequence(placed, np.vstack([pos, p_after]))
    s = s_all[: len(t)]
    contour = np.linalg.norm(pos - placed.position(s), axis=1)
    length = placed.length_m
    laps_planned = max(1, round(end_m / length)) if placed.closed else 1
    # laps beyond the planned ones are counted too (a contouring controller might not stop): up to the furthest
    reached = int(max(laps_planned, math.floor((float(np.max(s_all)) + LAP_TOLERANCE_M) / length)))
    targets = [k * length - LAP_TOLERANCE_M for k in range(1, reached + 1)]
    times = _crossings(np.concatenate([t, t_after]), s_all, targets)
    starts = [float(t[0]), *times][: len(times)]  # no lap crossed (a flight cut short): no lap time
    laps = tuple(float(b - a) for a, b in zip(starts, times, strict=True))
    span = float(t[-1] - t[0])
    return PathMetrics(
        source=source, samples=len(t), length_m=length, end_m=float(end_m), closed=placed.closed,
        offset_enu_m=(float(offset[0]), float(offset[1]), float(offset[2])), reference_off_path_m=off_path,
        contour_mean_m=float(contour.mean()), contour_std_m=float(contour.std()), contour_max_m=float(contour.max()),
        lap_times_s=laps, progress_m=float(s[-1]),
        progress_mean_mps=float((s[-1] - s[0]) / span) if span > 0 else math.nan,
        progress_max_mps=_max_rate(t, s), track_duration_s=span,
    )


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    return float(value)


def attached_mission(log_path: str, info: LogInfo) -> tuple[Mission | None, str]:
    """The log's attached mission (parsed once for every analysis of it), or why there is none."""
    if MISSION_ATTACHMENT not in info.attachments:
        return None, "the log has no mission.yaml attachment"
    try:
        text = read_attachments(log_path, {MISSION_ATTACHMENT}).get(MISSION_ATTACHMENT, b"")
        return parse_mission(text.decode("utf-8", "replace"), f"{log_path}:{MISSION_ATTACHMENT}",
                             check_vehicle_model=False), ""
    except (LogError, MissionError, ValueError) as exc:
        return None, f"the attached mission could not be read ({str(exc).splitlines()[0]})"


class PathCollector:
    """What the summary's pass hands over (track samples paired with the truth, the contouring topic), turned
    into ``PathMetrics`` and ``ContouringStats`` at the end. Keeps 7 numbers per track tick (56 bytes)."""

    def __init__(self, path: ArcLengthPath | None, end_m: float, note: str) -> None:
        self.path, self.end_m, self.note = path, end_m, note
        self._track = array("d")  # t, p (3), ref (3)
        self._hold = array("d")  # t, p (3)
        self._contouring = ErrorAccumulator(3)  # contour, lag, progress rate
        self._last: dict[str, float] = {}
        self._done = False

    @classmethod
    def for_mission(cls, mission: Mission | None, why: str = "") -> PathCollector:
        """From the log's attached mission (``attached_mission``): a path to judge against, or why there is none."""
        if mission is None:
            return cls(None, 0.0, why)
        path, end_m, why = mission_geometry(mission)
        return cls(path, end_m, why)

    def track(self, t_s: float, pos_enu_m: np.ndarray, ref_enu_m: np.ndarray) -> None:
        if self.path is not None and np.all(np.isfinite(pos_enu_m)):
            self._track.extend((t_s, *pos_enu_m.tolist(), *ref_enu_m.tolist()))

    def hold(self, t_s: float, pos_enu_m: np.ndarray) -> None:
        if self.path is not None and np.all(np.isfinite(pos_enu_m)):
            self._hold.extend((t_s, *pos_enu_m.tolist()))

    def contouring(self, data: dict[str, Any]) -> None:
        """One ``/companion/contouring`` sample (fields as ``companion.control.contouring.ContouringState``)."""
        values = [_number(data.get(k)) for k in ("contour_m", "lag_m", "progress_rate_mps")]
        if all(v is not None for v in values):
            self._contouring.add(np.asarray(values))
        for key in ("progress_m", "end_m", "length_m", "lap"):
            v = _number(data.get(key))
            if v is not None:
                self._last[key] = v
        self._done = self._done or data.get("done") is True

    def contouring_stats(self) -> ContouringStats | None:
        stats = self._contouring.stats()
        if stats is None:
            return None
        last = self._last
        return ContouringStats(
            samples=stats.count, contour_mean_m=stats.axis_mean_m[0], contour_std_m=stats.axis_std_m[0],
            contour_max_m=stats.axis_max_abs_m[0], lag_mean_m=stats.axis_mean_m[1], lag_std_m=stats.axis_std_m[1],
            lag_max_abs_m=stats.axis_max_abs_m[1], progress_rate_mean_mps=stats.axis_mean_m[2],
            progress_rate_max_mps=stats.axis_max_abs_m[2], progress_m=last.get("progress_m", math.nan),
            end_m=last.get("end_m", math.nan), length_m=last.get("length_m", math.nan),
            laps=int(last.get("lap", 0)), done=self._done,
        )

    def metrics(self, source: str) -> PathMetrics | None:
        if self.path is None:
            return None
        track = np.frombuffer(self._track, dtype=float).reshape(-1, 7)
        if len(track) == 0:
            self.note = "no track-phase samples paired with a position"
            return None
        track = track[np.argsort(track[:, 0], kind="stable")]
        hold = np.frombuffer(self._hold, dtype=float).reshape(-1, 4)
        after = hold[hold[:, 0] > track[-1, 0]]
        after = after[np.argsort(after[:, 0], kind="stable")]
        result = path_metrics(self.path, self.end_m, track[:, 0], track[:, 1:4], track[:, 4:7], source,
                              after[:, 0], after[:, 1:4])
        if result is not None and result.reference_off_path_m > OFF_PATH_NOTE_M:
            self.note = (f"the logged reference is up to {100 * result.reference_off_path_m:.1f} cm from the "
                         "mission's placed path: the path metrics may not describe this flight")
        return result

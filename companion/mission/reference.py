"""A mission's whole reference timeline: takeoff to the start point, start hold, track (x repeats), end hold.

Mission time 0 is the moment the companion takes over (armed, offboard). Each sample carries its phase label
so that tracking metrics can be computed over the "track" phase only. The mission's positions are relative to
the take-off point and its yaw defaults to the vehicle's heading there (``frame: takeoff``, docs/missions.md,
"Placement"): the reference itself is in the autopilot's local ENU frame, as the EKF and the log are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from companion.mission.minsnap import min_snap_within_limits
from companion.mission.trajectories import (
    Concatenation,
    Hover,
    Placed,
    PolynomialTrajectory,
    Trajectory,
    TrajectorySample,
    clamp,
)

if TYPE_CHECKING:
    from companion.mission.schema import Mission

PHASES = ("takeoff", "start_hold", "track", "end_hold")
_MIN_MOVE_M = 0.02  # closer than this the takeoff leg is skipped


@dataclass(frozen=True)
class ReferenceSample(TrajectorySample):
    """A trajectory sample plus the mission phase of each instant."""

    phase: np.ndarray = None  # type: ignore[assignment]  # (n,) str, one of PHASES


class MissionReference(Concatenation):
    """The reference as a function of mission time; also a Trajectory (clipped at both ends)."""

    def __init__(self, pieces: list[Trajectory], labels: list[str]):
        super().__init__(pieces)
        self.labels = labels
        self.phase_spans_s: dict[str, tuple[float, float]] = {}
        for label, t0, t1 in zip(labels, self.starts_s[:-1], self.starts_s[1:], strict=True):
            lo, hi = self.phase_spans_s.get(label, (float(t0), float(t1)))
            self.phase_spans_s[label] = (min(lo, float(t0)), max(hi, float(t1)))
        self._goal_changes_s = self.goal_changes_s()
        self._label_array = np.array(labels, dtype="<U10")

    @property
    def track_start_s(self) -> float:
        return self.phase_spans_s["track"][0]

    @property
    def track_end_s(self) -> float:
        return self.phase_spans_s["track"][1]

    def phase_at(self, t_s: float | np.ndarray) -> np.ndarray:
        """Phase label per time; before 0 is "takeoff", after the end is "end_hold" (the end point, held)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        return self._label_array[self.piece_index(clamp(t, 0.0, self.duration_s))]

    def sample(self, t_s: float | np.ndarray) -> ReferenceSample:
        s = super().sample(t_s)
        return ReferenceSample(s.pos_enu_m, s.vel_enu_mps, s.acc_enu_mps2, s.yaw_rad, self.phase_at(t_s))

    def window(self, t_s: float | np.ndarray) -> ReferenceSample:
        """The reference a controller may know over its horizon ``t_s`` (ascending, ``t_s[0]`` = now).

        Up to the next goal change after now (an un-previewed way-point step, ``goal_changes_s``) it is the
        reference itself; from that instant on every sample holds the last one before it, at rest (zero
        velocity and acceleration): the goal active now. Without goal changes it equals ``sample``.
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        s = self.sample(t)
        if t.size > 1 and np.any(np.diff(t) < 0.0):
            raise ValueError("window times must be ascending (t_s[0] is now)")
        k = int(np.searchsorted(self._goal_changes_s, t[0], side="right"))
        if k == self._goal_changes_s.size:
            return s
        hidden = t >= self._goal_changes_s[k]  # t[0] is before the change, so sample 0 is always known
        if not np.any(hidden):
            return s
        last = int(np.flatnonzero(~hidden)[-1])
        pos, vel, acc, yaw = s.pos_enu_m.copy(), s.vel_enu_mps.copy(), s.acc_enu_mps2.copy(), s.yaw_rad.copy()
        pos[hidden], vel[hidden], acc[hidden], yaw[hidden] = pos[last], 0.0, 0.0, yaw[last]
        return ReferenceSample(pos, vel, acc, yaw, s.phase)


def _leg(a: np.ndarray, b: np.ndarray, speed_mps: float, acc_mps2: float, yaw_rad: float) -> Trajectory:
    return PolynomialTrajectory(min_snap_within_limits(np.vstack([a, b]), speed_mps, acc_mps2), yaw_rad)


def mission_reference(
    mission: Mission,
    home_enu_m: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    transit_speed_mps: float = 0.8,
    transit_acc_mps2: float = 1.0,
    *,
    takeoff_enu_m: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    heading_rad: float = 0.0,
) -> MissionReference:
    """Takeoff (vertical climb to ``takeoff_altitude_m``, then a straight leg to the trajectory's start, both
    rest-to-rest minimum-snap within the transit limits), start hold, the trajectory, end hold.

    ``home_enu_m`` is where the vehicle is when the companion takes over (the climb starts there; if it is
    already at or above the take-off altitude the climb is skipped). ``takeoff_enu_m`` is the take-off point,
    the origin of the mission's positions and of ``takeoff_altitude_m`` (``frame: takeoff``; ignored for
    ``frame: local``), and ``heading_rad`` the vehicle's heading there, flown when the trajectory gives no
    ``yaw_rad``. Both default to the local origin facing east, for consumers that know no vehicle (plan,
    check, analysis): the reference the companion flies is the same shape moved by the take-off point.
    """
    home = _finite3(home_enu_m, "home_enu_m")
    origin = _finite3(takeoff_enu_m, "takeoff_enu_m") if mission.frame == "takeoff" else np.zeros(3)
    if not math.isfinite(heading_rad):
        raise ValueError("heading_rad must be finite")
    track: Trajectory = mission.trajectory_obj()
    yaw = None if mission.trajectory.yaw_rad is not None else float(heading_rad)
    if yaw is not None or np.any(origin != 0.0):
        track = Placed(track, origin, yaw)
    start, end = track.start_pos_enu_m, track.end_pos_enu_m
    yaw0 = float(track.sample(0.0).yaw_rad[0])
    yaw1 = float(track.sample(track.duration_s).yaw_rad[0])
    pieces: list[Trajectory] = []
    labels: list[str] = []
    top = np.array([home[0], home[1], max(home[2], origin[2] + mission.takeoff_altitude_m)])
    if top[2] - home[2] > _MIN_MOVE_M:
        pieces.append(_leg(home, top, transit_speed_mps, transit_acc_mps2, yaw0))
        labels.append("takeoff")
    if np.linalg.norm(start - top) > _MIN_MOVE_M:
        pieces.append(_leg(top, start, transit_speed_mps, transit_acc_mps2, yaw0))
        labels.append("takeoff")
    if mission.start_hold_s > 0.0:
        pieces.append(Hover(start, mission.start_hold_s, yaw0))
        labels.append("start_hold")
    pieces.append(track)
    labels.append("track")
    if mission.end_hold_s > 0.0:
        pieces.append(Hover(end, mission.end_hold_s, yaw1))
        labels.append("end_hold")
    return MissionReference(pieces, labels)


def _finite3(value: np.ndarray | tuple[float, float, float], name: str) -> np.ndarray:
    out = np.asarray(value, dtype=float).reshape(3)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} must be finite")
    return out

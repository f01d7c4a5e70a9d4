"""Gate passes: did a flight of a ``gates`` mission fly through every gate's opening, forwards, in order.

A gate (``trajectory.gates[k]``: ``centre_enu_m``, ``yaw_rad``, ``opening_m``) is a square opening of side
``opening_m`` centred on its centre, in the vertical plane whose normal is n = (cos yaw, sin yaw, 0) (the
heading of the crossing, ENU, 0 = east). The mission is placed at the take-off point: the placement is found
as the path metrics find theirs (``path_metrics.fit_offset`` of the logged track reference onto the mission's
own geometry), and the gates move with it.

The vehicle's position (the plant's truth, else the EKF estimate, at the reference instants of the track and
hold phases: the samples the tracking error uses) is taken in time order. Its signed distance to each gate's
plane, d = (p - c) . n, changes sign at a crossing; the crossing point is interpolated linearly. A crossing
from d < 0 to d >= 0 is in the direction of the normal (forwards); its lateral offset is along
(-sin yaw, cos yaw, 0) (left of the heading), its vertical offset along up. It is within the opening when both
|offsets| <= opening / 2; the margin is opening / 2 - max(|lateral|, |vertical|) (to the nearest edge;
negative: outside by that much).

A gate is passed when a forward crossing lies within its opening. The gates are passed in order when each has
such a crossing after the previous gate's (gate k's first valid pass after gate k-1's). Per gate the crossing
reported is that one (else its first valid pass, else the forward crossing with the largest margin). A flight that
passed them in order completes when it then reaches the track's last reference point (seed 003's flight time).
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, replace

import numpy as np

from companion.mission.paths import ArcLengthPath, contouring_path
from companion.mission.schema import Mission
from companion.mission.trajectories import TrajectoryError
from mpcflight.analysis.path_metrics import FIT_MAX_POINTS, FIT_SPACING_S, fit_offset
from mpcflight.analysis.seed003 import completion_time_s

__all__ = ["GateCollector", "GatePass", "GatePasses", "GateSpec", "gate_passes", "gate_specs"]


@dataclass(frozen=True)
class GateSpec:
    """One gate, unplaced (as the mission says)."""

    centre_enu_m: tuple[float, float, float]
    yaw_rad: float
    opening_m: float


@dataclass(frozen=True)
class GatePass:
    """One gate's verdict. Offsets and margin at the crossing reported (None: no forward crossing at all)."""

    index: int
    passed: bool  # a forward crossing within the opening
    t_s: float | None
    lateral_m: float | None  # + left of the crossing heading
    vertical_m: float | None  # + up
    margin_m: float | None  # opening / 2 - max(|lateral|, |vertical|); < 0: outside
    crossings: int  # forward crossings of the gate's plane (anywhere on it)
    backward: int  # crossings of the plane against the normal


@dataclass(frozen=True)
class GatePasses:
    source: str  # whose position: "plant" (ground truth) or "estimate"
    gates: tuple[GatePass, ...]
    in_order: bool  # every gate passed, each after the previous one
    offset_enu_m: tuple[float, float, float]  # the placement found
    samples: int
    completion_time_s: float | None = None  # track start to the end point after the last gate (seed003.py)

    @property
    def passed(self) -> int:
        return sum(g.passed for g in self.gates)

    @property
    def total(self) -> int:
        return len(self.gates)

    @property
    def min_margin_m(self) -> float | None:
        margins = [g.margin_m for g in self.gates if g.passed and g.margin_m is not None]
        return min(margins) if margins else None


def gate_specs(mission: Mission) -> tuple[list[GateSpec], str]:
    """The gates of a ``gates`` mission, else ([], why not)."""
    traj = mission.trajectory
    if traj.type != "gates":
        return [], f"a {traj.type} trajectory has no gates"
    return [GateSpec(tuple(float(v) for v in g.centre_enu_m), float(g.yaw_rad), float(g.opening_m))  # type: ignore[arg-type]
            for g in traj.gates], ""


def _crossings(t: np.ndarray, pos: np.ndarray, gate: GateSpec, centre: np.ndarray
               ) -> tuple[list[tuple[float, float, float]], int]:
    """Forward crossings of the gate's plane as (t, lateral, vertical), and the count of backward ones."""
    c, s = math.cos(gate.yaw_rad), math.sin(gate.yaw_rad)
    d = (pos - centre) @ np.array([c, s, 0.0])
    neg = d < 0.0
    idx = np.flatnonzero(neg[:-1] != neg[1:]) + 1
    forward: list[tuple[float, float, float]] = []
    backward = 0
    for i in idx:
        if not neg[i - 1]:
            backward += 1
            continue
        w = float(d[i - 1] / (d[i - 1] - d[i]))
        p = pos[i - 1] + w * (pos[i] - pos[i - 1]) - centre
        forward.append((float(t[i - 1] + w * (t[i] - t[i - 1])), float(-s * p[0] + c * p[1]), float(p[2])))
    return forward, backward


def gate_passes(gates: list[GateSpec], t_s: np.ndarray, pos_enu_m: np.ndarray, offset_enu_m: np.ndarray,
                source: str = "plant") -> GatePasses:
    """The verdict on positions ``pos_enu_m`` at ``t_s`` (ascending) for gates placed by ``offset_enu_m``."""
    t = np.asarray(t_s, dtype=float)
    pos = np.asarray(pos_enu_m, dtype=float).reshape(-1, 3)
    offset = np.asarray(offset_enu_m, dtype=float).reshape(3)
    out: list[GatePass] = []
    after, in_order = -math.inf, True
    for k, gate in enumerate(gates):
        half = 0.5 * gate.opening_m
        forward, backward = _crossings(t, pos, gate, np.asarray(gate.centre_enu_m) + offset)
        scored = [(tc, lat, vert, half - max(abs(lat), abs(vert))) for tc, lat, vert in forward]
        valid = [x for x in scored if x[3] >= 0.0]
        chosen = next((x for x in valid if x[0] > after), None)
        if chosen is not None:
            after = chosen[0]
        else:
            in_order = False
            chosen = valid[0] if valid else max(scored, key=lambda x: x[3], default=None)
        if chosen is None:
            out.append(GatePass(k, False, None, None, None, None, 0, backward))
        else:
            out.append(GatePass(k, bool(valid), *chosen, len(forward), backward))
    return GatePasses(source, tuple(out), in_order and bool(out),
                      (float(offset[0]), float(offset[1]), float(offset[2])), len(t))


class GateCollector:
    """What the summary's pass hands over (positions at the track and hold reference instants, the track's
    reference), turned into ``GatePasses`` at the end. Keeps 4 numbers per hold tick and 7 per track tick,
    only for a ``gates`` mission."""

    def __init__(self, gates: list[GateSpec], path: ArcLengthPath | None, note: str = "") -> None:
        self.gates, self.path, self.note = gates, path, note
        self._pos = array("d")  # t, p (3)
        self._ref = array("d")  # t, ref (3): track phase

    @classmethod
    def for_mission(cls, mission: Mission | None, why: str = "") -> GateCollector:
        """From the log's attached mission (``path_metrics.attached_mission``): its gates, or why there are none."""
        if mission is None:
            return cls([], None, why)
        gates, why = gate_specs(mission)
        if not gates:
            return cls([], None, why)
        try:
            path, _ = contouring_path(mission.trajectory_obj())  # its geometry, unplaced: for the placement
        except (TrajectoryError, ValueError) as exc:
            return cls([], None, f"no path from the trajectory ({exc})")
        return cls(gates, path)

    def sample(self, t_s: float, pos_enu_m: np.ndarray, ref_enu_m: np.ndarray | None = None) -> None:
        if self.path is None or not np.all(np.isfinite(pos_enu_m)):
            return
        self._pos.extend((t_s, *pos_enu_m.tolist()))
        if ref_enu_m is not None:
            self._ref.extend((t_s, *ref_enu_m.tolist()))

    def result(self, source: str) -> GatePasses | None:
        if self.path is None:
            return None
        ref = np.frombuffer(self._ref, dtype=float).reshape(-1, 4)
        pos = np.frombuffer(self._pos, dtype=float).reshape(-1, 4)
        if len(ref) == 0 or len(pos) < 2:
            self.note = "no track-phase samples paired with a position"
            return None
        ref = ref[np.argsort(ref[:, 0], kind="stable")]
        pos = pos[np.argsort(pos[:, 0], kind="stable")]
        keep = [0]  # the reference points the placement is fitted to: as the path metrics take them
        for i in range(1, len(ref)):
            if len(keep) >= FIT_MAX_POINTS:
                break
            if ref[i, 0] - ref[keep[-1], 0] >= FIT_SPACING_S:
                keep.append(i)
        points = ref[keep, 1:4]
        offset, _ = fit_offset(self.path, points, points[0] - self.path.position(0.0))
        result = gate_passes(self.gates, pos[:, 0], pos[:, 1:4], offset, source)
        last = result.gates[-1].t_s if result.gates else None
        if not result.in_order or last is None:
            return result
        done = completion_time_s(pos[:, 0], pos[:, 1:4], ref[-1, 1:4], last)
        return replace(result, completion_time_s=None if done is None else done - float(ref[0, 0]))

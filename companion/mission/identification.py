"""The identification mission: a hover with attitude and thrust doublets, then straight legs, flown in offboard.

What ``mpcflight identify`` needs from a flight, and what a tracking mission does not give it:

* each attitude axis and the thrust moved on their own, quickly, by a known signal (doublets or 3-2-1-1
  multisteps), so the attitude loop's time constant, gain and dead time show against its command;
* steady speeds along x, y and z (legs flown rest to rest), so drag shows against tilt and thrust.

The reference is an ordinary trajectory the MPC tracks (hover, then the legs); the excitation is added to the
MPC's setpoint on its way out (``companion.flight.track.Tracker``), so the MPC keeps the vehicle in place between
pulses and the amplitudes stay the ones asked for. Times here are the trajectory's own (0 = the track starts).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.mission.trajectories import (
    Concatenation,
    Hover,
    Repeated,
    Trajectory,
    TrajectoryError,
    config_heading,
    polygon,
    register_builder,
)

EXCITED_AXES = ("roll", "pitch", "yaw", "thrust")
# Pulse sequences as (sign, length in pulse units): a doublet, and the 3-2-1-1 of flight-test practice (its
# spectrum is flatter over a decade, at the cost of a longer excursion).
SIGNALS: dict[str, tuple[tuple[int, int], ...]] = {
    "doublet": ((1, 1), (-1, 1)),
    "3211": ((1, 3), (-1, 2), (1, 1), (-1, 1)),
}
_LEG_STOP_S = 1.5  # at rest at each leg's end: the drag fit sees the deceleration end, the MPC settles


@dataclass(frozen=True)
class Excitation:
    """One pulse sequence on one axis, in trajectory time; ``amplitude`` in rad (attitude) or as a fraction of
    the hover thrust (thrust)."""

    axis: str
    index: int
    t0_s: float
    pulse_s: float
    amplitude: float
    pattern: tuple[tuple[int, int], ...]

    @property
    def name(self) -> str:
        return f"{self.axis}_{self.index}"

    @property
    def t1_s(self) -> float:
        return self.t0_s + self.pulse_s * sum(n for _, n in self.pattern)

    def value(self, t_s: float) -> float:
        if not self.t0_s <= t_s < self.t1_s:
            return 0.0
        edge = self.t0_s
        for sign, units in self.pattern:
            edge += units * self.pulse_s
            if t_s < edge:
                return sign * self.amplitude
        return 0.0


@dataclass(frozen=True)
class ExcitationSample:
    """What to add to the MPC's setpoint now: roll/pitch/yaw (rad), thrust (fraction of the hover thrust)."""

    att_rad: np.ndarray
    thrust_frac: float
    name: str | None


NO_EXCITATION = ExcitationSample(np.zeros(3), 0.0, None)


class IdentificationTrajectory(Concatenation):
    """Hover at ``position_enu_m`` through the excitations, then legs of ``leg_m`` centred on it along x and y
    (flown +half, across to -half, back) and a climb of ``climb_m`` and back."""

    def __init__(
        self,
        position_enu_m: Sequence[float],
        axes: Sequence[str] = EXCITED_AXES,
        amplitudes: dict[str, float] | None = None,
        pulses_s: dict[str, float] | None = None,
        signal: str = "doublet",
        repeats_per_axis: int = 3,
        settle_s: float = 2.0,
        leg_m: float = 2.5,
        leg_speed_mps: float = 1.0,
        climb_m: float = 1.0,
        leg_acc_mps2: float = 2.0,
        yaw_rad: float = 0.0,
    ) -> None:
        if signal not in SIGNALS:
            raise TrajectoryError(f"signal must be one of {', '.join(SIGNALS)}, got {signal!r}", ("signal",))
        unknown = [a for a in axes if a not in EXCITED_AXES]
        if unknown:
            raise TrajectoryError(f"unknown axis {unknown[0]!r} (axes: {', '.join(EXCITED_AXES)})", ("axes",))
        amplitudes = {**DEFAULT_AMPLITUDES, **(amplitudes or {})}
        pulses_s = {**DEFAULT_PULSES_S, **(pulses_s or {})}
        pattern = SIGNALS[signal]
        excitations: list[Excitation] = []
        t = settle_s
        for axis in axes:
            for k in range(repeats_per_axis):
                sign = 1 if k % 2 == 0 else -1  # alternate, so a repeat does not drift the same way
                exc = Excitation(axis, k, t, pulses_s[axis], sign * amplitudes[axis], pattern)
                excitations.append(exc)
                t = exc.t1_s + settle_s
        position = np.asarray(position_enu_m, dtype=float)
        pieces: list[Trajectory] = [Hover(position, max(t, 0.1), yaw_rad)]
        vertices = [position]
        half = 0.5 * leg_m  # each horizontal leg is centred on the hover point: out, across, back
        for axis_offset in ((half, 0.0, 0.0), (0.0, half, 0.0)):
            if half > 0.0:
                out = np.asarray(axis_offset)
                vertices += [position + out, position - out, position]
        if climb_m > 0.0:
            vertices += [position + np.array([0.0, 0.0, climb_m]), position]
        if len(vertices) > 1:
            pieces.append(polygon(vertices, leg_speed_mps, leg_acc_mps2, _LEG_STOP_S, closed=False, yaw_rad=yaw_rad))
        super().__init__(pieces)
        self.excitations = tuple(excitations)

    def excitation(self, t_s: float) -> ExcitationSample:
        for exc in self.excitations:
            if exc.t0_s <= t_s < exc.t1_s:
                att = np.zeros(3)
                value = exc.value(t_s)
                if exc.axis == "thrust":
                    return ExcitationSample(att, value, exc.name)
                att[("roll", "pitch", "yaw").index(exc.axis)] = value
                return ExcitationSample(att, 0.0, exc.name)
        return NO_EXCITATION


DEFAULT_AMPLITUDES = {"roll": 0.1, "pitch": 0.1, "yaw": 0.2, "thrust": 0.1}
DEFAULT_PULSES_S = {"roll": 0.3, "pitch": 0.3, "yaw": 1.0, "thrust": 0.3}


def identification_of(traj: Trajectory) -> IdentificationTrajectory | None:
    """The identification trajectory inside a mission's (repeated or not), None for any other."""
    base = traj.base if isinstance(traj, Repeated) else traj
    return base if isinstance(base, IdentificationTrajectory) else None


def excitation_at(traj: Trajectory, t_track_s: float) -> ExcitationSample:
    """The excitation ``t_track_s`` into the track phase of a mission flying ``traj`` (none outside it)."""
    ident = identification_of(traj)
    if ident is None or not 0.0 <= t_track_s < traj.duration_s:
        return NO_EXCITATION
    return ident.excitation(t_track_s % ident.duration_s)


def _identification(cfg: Any) -> Trajectory:
    return IdentificationTrajectory(
        cfg.position_enu_m, cfg.axes, cfg.amplitude.model_dump(), cfg.pulse_s.model_dump(), cfg.signal,
        cfg.repeats_per_axis, cfg.settle_s, cfg.leg_m, cfg.leg_speed_mps, cfg.climb_m, cfg.leg_acc_mps2,
        config_heading(cfg),
    )


register_builder("identify", _identification)

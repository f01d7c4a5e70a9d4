"""Sizing shipped trajectories to the paper's tables (``python -m mpcflight.mission_design`` prints them).

A Lissajous shape scaled by s in space and k in time has max speed s k V0 and max acceleration s k^2 A0, where
V0, A0 belong to the unit shape; two targets (a_max, v_max) therefore fix k = (a/v)(V0/A0) and s = v/(k V0)
exactly. V0 and A0 are measured by dense sampling of the unit shape.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.mission.trajectories import Helix, Lissajous

# Table III of the LMPC/NMPC paper: (a_max m/s², v_max m/s) of Lissajous (1)..(5).
TABLE_III = ((0.17, 0.49), (0.37, 0.74), (0.76, 1.05), (1.48, 1.47), (4.12, 2.45))
# Table V: screw (mild), screw (agile).
TABLE_V_SCREW = ((0.35, 0.73), (0.73, 1.05))

# The shipped family: a figure-eight in x-y (1:2) with a tilt in z, started at a slow point of the curve.
LISSAJOUS_SHAPE_AMPLITUDE = (1.0, 1.0, 0.4)
LISSAJOUS_SHAPE_OMEGA = (1.0, 2.0, 1.0)
LISSAJOUS_SHAPE_PHASE = (0.25 * math.pi, 0.5 * math.pi, 0.75 * math.pi)
ROOM_CENTRE_ENU_M = (0.0, 0.0, 1.5)


@dataclass(frozen=True)
class LissajousFit:
    amplitude_m: tuple[float, float, float]
    omega_radps: tuple[float, float, float]
    phase_rad: tuple[float, float, float]
    period_s: float
    max_acc_mps2: float
    max_speed_mps: float


def _unit_maxima(n: int = 200_001) -> tuple[float, float]:
    unit = Lissajous((0, 0, 0), LISSAJOUS_SHAPE_AMPLITUDE, LISSAJOUS_SHAPE_OMEGA, LISSAJOUS_SHAPE_PHASE)
    s = unit.sample(np.linspace(0.0, unit.duration_s, n))
    return float(np.max(np.linalg.norm(s.vel_enu_mps, axis=1))), float(
        np.max(np.linalg.norm(s.acc_enu_mps2, axis=1))
    )


def fit_lissajous(a_max_mps2: float, v_max_mps: float) -> LissajousFit:
    """Scale the shipped Lissajous shape so that max ‖a‖ and max ‖v‖ hit the targets."""
    v0, a0 = _unit_maxima()
    k = (a_max_mps2 / v_max_mps) * (v0 / a0)
    s = v_max_mps / (k * v0)
    amp = tuple(round(s * c, 4) for c in LISSAJOUS_SHAPE_AMPLITUDE)
    k = round(k, 5)
    omega = tuple(k * c for c in LISSAJOUS_SHAPE_OMEGA)
    traj = Lissajous(ROOM_CENTRE_ENU_M, amp, omega, LISSAJOUS_SHAPE_PHASE)
    return LissajousFit(
        amp, omega, LISSAJOUS_SHAPE_PHASE, traj.duration_s, traj.max_acc_mps2(), traj.max_speed_mps()
    )


def fit_screw(a_max_mps2: float, v_max_mps: float, radius_m: float) -> tuple[float, float]:
    """Constant-speed helix of a given radius: speed = v_max and r w² = a_max fix the climb rate.

    Returns (turn rate rad/s, climb rate m/s); needs sqrt(r a_max) <= v_max (horizontal speed fits).
    """
    omega = math.sqrt(a_max_mps2 / radius_m)
    horiz = radius_m * omega
    if horiz > v_max_mps:
        raise ValueError(f"radius {radius_m} m too large: horizontal speed {horiz:.3f} > {v_max_mps}")
    return omega, math.sqrt(v_max_mps**2 - horiz**2)


def main() -> None:
    for i, (a, v) in enumerate(TABLE_III, start=1):
        f = fit_lissajous(a, v)
        print(
            f"lissajous_{i}: amplitude_m {list(f.amplitude_m)} omega_radps {list(f.omega_radps)} "
            f"period {f.period_s:.2f} s -> a_max {f.max_acc_mps2:.4f} (target {a}) "
            f"v_max {f.max_speed_mps:.4f} (target {v})"
        )
    for name, (a, v) in zip(("screw_mild", "screw_agile"), TABLE_V_SCREW, strict=True):
        r = 1.45
        omega, climb_rate = fit_screw(a, v, r)
        turn_s = 2.0 * math.pi / omega
        h = Helix((0, 0, 0.5), r, climb_rate * turn_s, 1.0, v)
        print(
            f"{name}: radius {r} climb per turn {climb_rate * turn_s:.4f} m, turn {turn_s:.2f} s -> "
            f"a_max {h.max_acc_mps2():.4f} (target {a}) v_max {h.max_speed_mps():.4f} (target {v})"
        )


if __name__ == "__main__":
    main()

"""How far the hover linearisation holds: the tilt up to which its thrust direction [pitch, -roll, 1] stays within
a tolerance of the true R e_z. The LMPC's tilt bound (the paper's X_L, "state constraint due to small attitude
angle assumption") and the recipe's LMPC set both come from it; docs/recipe.md justifies the default.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy.optimize import brentq

from flightcore.frames import matrix_from_euler_zyx

SMALL_ANGLE_TOLERANCE = 0.01  # linearised thrust direction within 1 % of the true one (of the thrust)
_DIRECTIONS = np.linspace(0.0, 2.0 * math.pi, 721)


def linearisation_error(tilt_rad: float) -> float:
    """Worst ||R(roll, pitch) e_z - [pitch, -roll, 1]|| over the directions of a tilt of ``tilt_rad``.

    (roll, pitch) range over the circle hypot(roll, pitch) = tilt (the LMPC's tilt constraint is that disc);
    the error is the part of the unit thrust direction the hover linearisation drops (about tilt² / 2).
    """
    worst = 0.0
    for ang in _DIRECTIONS:
        roll, pitch = tilt_rad * math.sin(ang), tilt_rad * math.cos(ang)
        body_z = matrix_from_euler_zyx(roll, pitch, 0.0)[:, 2]
        worst = max(worst, float(np.linalg.norm(body_z - np.array([pitch, -roll, 1.0]))))
    return worst


@functools.lru_cache(maxsize=16)  # a root search (~60 ms) that every flight's controller set-up asks for
def small_angle_tilt_rad(tolerance: float = SMALL_ANGLE_TOLERANCE) -> float:
    """Largest tilt whose linearisation error (``linearisation_error``) is ``tolerance``."""
    if not (math.isfinite(tolerance) and 0.0 < tolerance < 0.2):
        raise ValueError(f"small-angle tolerance: must be in (0, 0.2), got {tolerance}")
    return float(brentq(lambda t: linearisation_error(t) - tolerance, 1e-4, 1.0, xtol=1e-10))

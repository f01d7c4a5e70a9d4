"""Each controller's set of achievable accelerations, from eq. (1b), the vehicle model and the MPC limits.

Accelerations are world ENU, m/s², with gravity included (hover is 0). Drag is not part of these sets: at a
reference velocity v it shifts them by -D v / m (``drag_shift``), applied per sample by the metrics.

* NMPC: R(roll, pitch) [0, 0, T] / m - g e_z for T in [T_min, T_max] and tilt <= max_tilt: a shell sector
  around the apex -g e_z (:class:`TiltedThrustShell`).
* LMPC: its hover linearisation gives a_xy = g [pitch_hf, -roll_hf] and a_z = (T_z - m g) / m; the tilt disc
  hypot(roll, pitch) <= min(max_tilt, small-angle bound) and the thrust range make it a vertical cylinder.
  The small-angle bound is the paper's X_L ("state constraint due to small attitude angle assumption"):
  the tilt up to which the linearised thrust direction [pitch, -roll, 1] stays within a tolerance of the true
  R e_z (``small_angle_tilt_rad``; docs/recipe.md justifies the default).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.control.types import ResolvedLimits
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel
from companion.recipe.sets import TiltedThrustShell, VerticalCylinder


@dataclass(frozen=True)
class AccelerationSets:
    """Both controllers' sets and the numbers they were built from (for reports)."""

    lmpc: VerticalCylinder
    nmpc: TiltedThrustShell
    lmpc_tilt_rad: float
    lmpc_tilt_source: str  # "small-angle bound" or "controller tilt limit"
    lmpc_limits: ResolvedLimits
    nmpc_limits: ResolvedLimits
    mass_kg: float
    drag_n_per_mps: np.ndarray

    def describe(self) -> dict:
        g = GRAVITY_MPS2
        return {
            "mass_kg": self.mass_kg,
            "drag_lin_n_per_mps": self.drag_n_per_mps.tolist(),
            "lmpc": {
                "set": self.lmpc.describe(),
                "tilt_rad": self.lmpc_tilt_rad,
                "tilt_source": self.lmpc_tilt_source,
                "controller_max_tilt_rad": self.lmpc_limits.max_tilt_rad,
                "thrust_n": [self.lmpc_limits.min_thrust_n, self.lmpc_limits.max_thrust_n],
                "horizontal_max_mps2": self.lmpc.radius,
                "vertical_mps2": [self.lmpc.z_lo, self.lmpc.z_hi],
            },
            "nmpc": {
                "set": self.nmpc.describe(),
                "max_tilt_rad": self.nmpc_limits.max_tilt_rad,
                "thrust_n": [self.nmpc_limits.min_thrust_n, self.nmpc_limits.max_thrust_n],
                "hover_margin_up_mps2": self.nmpc.rho_max - g,
                "hover_margin_down_mps2": g - self.nmpc.rho_min,
            },
        }


def acceleration_sets(
    model: VehicleModel, lmpc_limits: ResolvedLimits, nmpc_limits: ResolvedLimits, lmpc_small_angle_rad: float
) -> AccelerationSets:
    """The LMPC's cylinder and the NMPC's shell for this model and these (resolved) controller limits."""
    if not (math.isfinite(lmpc_small_angle_rad) and 0.0 < lmpc_small_angle_rad < 0.5 * math.pi):
        raise ValueError(f"lmpc_small_angle_rad: must be in (0, pi/2), got {lmpc_small_angle_rad}")
    m, g = model.mass_kg, GRAVITY_MPS2
    tilt = min(lmpc_small_angle_rad, lmpc_limits.max_tilt_rad)
    source = "small-angle bound" if lmpc_small_angle_rad <= lmpc_limits.max_tilt_rad else "controller tilt limit"
    lmpc = VerticalCylinder(g * tilt, lmpc_limits.min_thrust_n / m - g, lmpc_limits.max_thrust_n / m - g)
    nmpc = TiltedThrustShell(
        np.array([0.0, 0.0, -g]), nmpc_limits.min_thrust_n / m, nmpc_limits.max_thrust_n / m, nmpc_limits.max_tilt_rad
    )
    return AccelerationSets(lmpc, nmpc, tilt, source, lmpc_limits, nmpc_limits, m, model.drag.copy())


def drag_shift(model: VehicleModel, vel_enu_mps: np.ndarray) -> np.ndarray:
    """-D v / m (n, 3): where the linear drag moves the achievable set at each reference velocity."""
    return -np.asarray(vel_enu_mps, dtype=float) * model.drag / model.mass_kg

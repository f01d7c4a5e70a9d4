"""Yaw outside the MPC and the heading-free frame of eq. 3.

The LMPC predicts roll/pitch in a heading-free frame {hf} (psi_hf = 0): the roll/pitch the vehicle would
have at yaw 0 to tilt its thrust the same way, so pitch_hf tilts towards world +x and roll_hf towards world
-y whatever the heading, and the model of eq. 6 does not depend on yaw. Eq. 3 maps those angles to the
world Euler roll/pitch the autopilot receives. Yaw itself is commanded here: the reference yaw (or the yaw
held at start), rate-limited along the short way.
"""

from __future__ import annotations

import math

import numpy as np

from flightcore.frames import wrap_pi


def world_from_hf(roll_hf_rad: float, pitch_hf_rad: float, yaw_rad: float) -> tuple[float, float]:
    """Eq. 3: heading-free roll/pitch -> world Euler roll/pitch at heading ``yaw_rad``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return c * roll_hf_rad + s * pitch_hf_rad, -s * roll_hf_rad + c * pitch_hf_rad


def hf_from_world(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float]:
    """Inverse of eq. 3 (the matrix is a rotation, so its transpose)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return c * roll_rad - s * pitch_rad, s * roll_rad + c * pitch_rad


class YawCommander:
    """Commanded yaw = reference yaw (or the yaw held at the first call), rate-limited and continuous.

    The command is kept unwrapped (no jump at +-pi) and always turns the short way to the target, so a
    reference that crosses +-pi never makes the vehicle spin round.
    """

    def __init__(self, max_rate_radps: float, dt_s: float) -> None:
        if not (np.isfinite(max_rate_radps) and max_rate_radps > 0.0):
            raise ValueError(f"max_rate_radps: must be finite and > 0, got {max_rate_radps}")
        if not (np.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s: must be finite and > 0, got {dt_s}")
        self.max_step_rad = max_rate_radps * dt_s
        self._cmd_rad: float | None = None
        self._hold_rad: float | None = None

    def reset(self) -> None:
        self._cmd_rad = None
        self._hold_rad = None

    @property
    def yaw_cmd_rad(self) -> float | None:
        """Last command (unwrapped), None before the first update."""
        return self._cmd_rad

    def update(self, yaw_now_rad: float, yaw_ref_rad: float | None = None) -> float:
        """One controller tick: returns the yaw command (rad, unwrapped)."""
        if self._cmd_rad is None:
            if not np.isfinite(yaw_now_rad):
                raise ValueError(f"yaw_now_rad: the first yaw must be finite, got {yaw_now_rad}")
            self._cmd_rad = float(yaw_now_rad)
            self._hold_rad = float(yaw_now_rad)
        target = self._hold_rad if yaw_ref_rad is None or not np.isfinite(yaw_ref_rad) else float(yaw_ref_rad)
        error = float(wrap_pi(target - self._cmd_rad))
        self._cmd_rad += min(max(error, -self.max_step_rad), self.max_step_rad)  # np.clip costs ~5 us on a float
        return self._cmd_rad

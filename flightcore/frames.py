"""NED/FRD (MAVLink, PX4) <-> ENU/FLU (the papers' z-up frame).

The companion converts in exactly one place (its link layer) by calling these; the plant lives in NED/FRD.
Quaternions are scalar-first ``[w, x, y, z]`` and rotate body vectors into the world frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

# NED <-> ENU swaps x/y and negates z; the same matrix maps FRD <-> FLU up to a 180 deg roll.
_NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])
_R_NED_TO_ENU = Rotation.from_matrix(_NED_TO_ENU)
_R_FLU_TO_FRD = Rotation.from_matrix(_FRD_TO_FLU)


def _floats(values: np.ndarray | Sequence[float]) -> list[float]:
    """A small vector as Python floats in one call (a generator of float() costs ~1 us per element)."""
    return np.asarray(values, dtype=float).tolist()


def ned_to_enu(vec_ned: np.ndarray) -> np.ndarray:
    """Vector (or rows of vectors) from NED to ENU."""
    v = np.asarray(vec_ned, dtype=float)
    if v.ndim == 1:
        return np.array([v[1], v[0], -v[2]])
    return v @ _NED_TO_ENU.T


def enu_to_ned(vec_enu: np.ndarray) -> np.ndarray:
    """Vector (or rows of vectors) from ENU to NED (the map is its own inverse)."""
    return ned_to_enu(vec_enu)


def frd_to_flu(vec_frd: np.ndarray) -> np.ndarray:
    v = np.asarray(vec_frd, dtype=float)
    if v.ndim == 1:
        return np.array([v[0], -v[1], -v[2]])
    return v @ _FRD_TO_FLU.T


def flu_to_frd(vec_flu: np.ndarray) -> np.ndarray:
    return frd_to_flu(vec_flu)


def wxyz_to_rotation(q_wxyz: np.ndarray) -> Rotation:
    q = np.asarray(q_wxyz, dtype=float)
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


def rotation_to_wxyz(rot: Rotation) -> np.ndarray:
    x, y, z, w = rot.as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0.0 else -q


_S = math.sqrt(0.5)


def quat_frd_ned_to_flu_enu(q_frd_to_ned_wxyz: np.ndarray) -> np.ndarray:
    """Attitude body FRD -> NED (MAVLink) into body FLU -> ENU (z-up).

    q_enu = a * q * b with a the NED->ENU half turn about (1, 1, 0)/sqrt 2 and b the FLU->FRD half turn
    about x, multiplied out (this runs on every message, so no Rotation objects here).
    """
    w, x, y, z = _floats(q_frd_to_ned_wxyz)
    q = np.array([-(w + z), -(x + y), y - x, z - w]) * _S
    return q if q[0] >= 0.0 else -q


def quat_flu_enu_to_frd_ned(q_flu_to_enu_wxyz: np.ndarray) -> np.ndarray:
    """Attitude body FLU -> ENU (z-up) into body FRD -> NED; both half turns are their own inverses."""
    return quat_frd_ned_to_flu_enu(q_flu_to_enu_wxyz)


def euler_zyx_from_wxyz(q_wxyz: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad), intrinsic Z-Y-X, of a unit body->world quaternion."""
    return np.array(euler_zyx_floats(*(float(c) for c in q_wxyz)))


def euler_zyx_floats(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """``euler_zyx_from_wxyz`` on Python floats (per-message telemetry: no array in, none out)."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def wxyz_from_euler_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = math.cos(roll / 2.0), math.sin(roll / 2.0)
    cp, sp = math.cos(pitch / 2.0), math.sin(pitch / 2.0)
    cy, sy = math.cos(yaw / 2.0), math.sin(yaw / 2.0)
    q = np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )
    return q if q[0] >= 0.0 else -q


def rotate_wxyz(q_wxyz: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """Rotate ``vec`` by the unit quaternion (body -> world for our attitudes), without Rotation objects."""
    w, x, y, z = _floats(q_wxyz)
    vx, vy, vz = _floats(vec)
    # v' = v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
    cx, cy, cz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx
    return np.array([
        vx + 2.0 * (w * cx + y * cz - z * cy),
        vy + 2.0 * (w * cy + z * cx - x * cz),
        vz + 2.0 * (w * cz + x * cy - y * cx),
    ])


def wrap_pi(angle_rad: float | np.ndarray) -> float | np.ndarray:
    """Wrap to [-pi, pi)."""
    if type(angle_rad) is float:  # a float every controller tick: the same remainder without numpy's dispatch
        return (angle_rad + math.pi) % math.tau - math.pi
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi

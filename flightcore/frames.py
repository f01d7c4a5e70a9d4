"""NED/FRD (MAVLink, PX4) <-> ENU/FLU (the papers' z-up frame).

The companion converts in exactly one place (its link layer) by calling these; the plant lives in NED/FRD.
Quaternions are scalar-first ``[w, x, y, z]`` and rotate body vectors into the world frame.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# NED <-> ENU swaps x/y and negates z; the same matrix maps FRD <-> FLU up to a 180 deg roll.
_NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])
_R_NED_TO_ENU = Rotation.from_matrix(_NED_TO_ENU)
_R_FLU_TO_FRD = Rotation.from_matrix(_FRD_TO_FLU)


def ned_to_enu(vec_ned: np.ndarray) -> np.ndarray:
    """Vector (or rows of vectors) from NED to ENU."""
    return np.asarray(vec_ned, dtype=float) @ _NED_TO_ENU.T


def enu_to_ned(vec_enu: np.ndarray) -> np.ndarray:
    """Vector (or rows of vectors) from ENU to NED (the map is its own inverse)."""
    return np.asarray(vec_enu, dtype=float) @ _NED_TO_ENU.T


def frd_to_flu(vec_frd: np.ndarray) -> np.ndarray:
    return np.asarray(vec_frd, dtype=float) @ _FRD_TO_FLU.T


def flu_to_frd(vec_flu: np.ndarray) -> np.ndarray:
    return np.asarray(vec_flu, dtype=float) @ _FRD_TO_FLU.T


def wxyz_to_rotation(q_wxyz: np.ndarray) -> Rotation:
    q = np.asarray(q_wxyz, dtype=float)
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


def rotation_to_wxyz(rot: Rotation) -> np.ndarray:
    x, y, z, w = rot.as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0.0 else -q


def quat_frd_ned_to_flu_enu(q_frd_to_ned_wxyz: np.ndarray) -> np.ndarray:
    """Attitude body FRD -> NED (MAVLink) into body FLU -> ENU (z-up)."""
    rot = _R_NED_TO_ENU * wxyz_to_rotation(q_frd_to_ned_wxyz) * _R_FLU_TO_FRD
    return rotation_to_wxyz(rot)


def quat_flu_enu_to_frd_ned(q_flu_to_enu_wxyz: np.ndarray) -> np.ndarray:
    """Attitude body FLU -> ENU (z-up) into body FRD -> NED (MAVLink)."""
    rot = _R_NED_TO_ENU.inv() * wxyz_to_rotation(q_flu_to_enu_wxyz) * _R_FLU_TO_FRD.inv()
    return rotation_to_wxyz(rot)


def euler_zyx_from_wxyz(q_wxyz: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad), intrinsic Z-Y-X, of a body->world quaternion."""
    yaw, pitch, roll = wxyz_to_rotation(q_wxyz).as_euler("ZYX")
    return np.array([roll, pitch, yaw])


def wxyz_from_euler_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return rotation_to_wxyz(Rotation.from_euler("ZYX", [yaw, pitch, roll]))


def wrap_pi(angle_rad: float | np.ndarray) -> float | np.ndarray:
    """Wrap to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi

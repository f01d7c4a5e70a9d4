"""NED/FRD (MAVLink, PX4) <-> ENU/FLU (the papers' z-up frame), and the Python side's one rotation kit.

The companion converts in exactly one place (its link layer) by calling these; the plant lives in NED/FRD.
Quaternions are scalar-first ``[w, x, y, z]`` (Hamilton) and rotate body vectors into the world frame; Euler
angles are intrinsic Z-Y-X ``(roll, pitch, yaw)``. Every quaternion, Euler and rotation-matrix helper on
floats and NumPy lives here (the ``*_floats`` ones take and return Python floats for per-sample hot paths);
``plant.autopilot.quat`` is the same algebra for CasADi symbols, which the autopilot compiles to C.

Several helpers compute the same rotation by different formulas (scipy's ``Rotation``, hand-written ones):
they agree to rounding, not bit for bit, so each caller keeps the one it has always used.
"""

from __future__ import annotations

import math
import warnings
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


def yaw_zyx_floats(w: float, x: float, y: float, z: float) -> float:
    """The yaw of ``euler_zyx_floats`` alone (a heading hold needs no roll or pitch): the same formula."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def wxyz_from_yaw(yaw_rad: float) -> tuple[float, float, float, float]:
    """A level attitude with this heading (about z), w not made >= 0 (unlike ``wxyz_from_euler_zyx``)."""
    half = 0.5 * float(yaw_rad)
    return float(np.cos(half)), 0.0, 0.0, float(np.sin(half))


def matrix_from_euler_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body -> world rotation matrix for Z-Y-X Euler angles (eq. 1's thrust direction is its third column)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


# Quaternion pieces on lists of floats, for the plant's per-sample sensor path (a scipy Rotation round trip costs
# ~0.1-0.2 ms, a numpy 3-vector operation ~1 us); the sensors inline them in this operation order.
def wxyz_mul_floats(p: list[float], q: list[float]) -> list[float]:
    """Hamilton product of [w, x, y, z] quaternions (p then q applied in p's frame: body-frame q)."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return [
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ]


def wxyz_from_rotvec_floats(rotvec: list[float]) -> list[float]:
    """The rotation of ``|rotvec|`` rad about ``rotvec``; first order below 1e-12 rad (not normalised there)."""
    angle = math.sqrt(rotvec[0] * rotvec[0] + rotvec[1] * rotvec[1] + rotvec[2] * rotvec[2])
    if angle < 1e-12:
        return [1.0, 0.5 * rotvec[0], 0.5 * rotvec[1], 0.5 * rotvec[2]]
    s = math.sin(0.5 * angle) / angle
    return [math.cos(0.5 * angle), s * rotvec[0], s * rotvec[1], s * rotvec[2]]


def matrix_rows_floats(q: list[float]) -> tuple[tuple[float, float, float], ...]:
    """Body -> world rotation matrix of a unit [w, x, y, z] quaternion, as rows."""
    w, x, y, z = q
    return (
        (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)),
        (2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)),
        (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)),
    )


def wxyz_nlerp_floats(q1: list[float], q0: list[float], w: float) -> list[float]:
    """``q1`` moved the fraction ``w`` back towards ``q0`` (w <= 0: ``q1`` itself), renormalised: over one
    physics block the rotation is small, so this is slerp to far below the sensor noise."""
    if w <= 0.0:
        return q1
    a0, a1, a2, a3 = q0
    b0, b1, b2, b3 = q1
    if a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3 < 0.0:  # the same rotation from the other hemisphere
        a0, a1, a2, a3 = -a0, -a1, -a2, -a3
    q = (b0 + w * (a0 - b0), b1 + w * (a1 - b1), b2 + w * (a2 - b2), b3 + w * (a3 - b3))
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return [q[0] / n, q[1] / n, q[2] / n, q[3] / n]


def wxyz_times_rotvec(q_wxyz: np.ndarray, rotvec: Sequence[float]) -> np.ndarray:
    """``q`` followed by a body-frame rotation ``rotvec`` (rad), w >= 0, through scipy (an occasional fault,
    not a hot path: these are scipy's numbers, not ``wxyz_mul_floats``')."""
    return rotation_to_wxyz(wxyz_to_rotation(q_wxyz) * Rotation.from_rotvec(rotvec))


def _euler_zyx_rows(rot: Rotation) -> np.ndarray:
    with warnings.catch_warnings():  # at +-90 deg pitch scipy warns of gimbal lock; the angles are still valid
        warnings.simplefilter("ignore", UserWarning)
        return rot.as_euler("ZYX")[:, ::-1]


def euler_zyx_flu_enu_from_wxyz_frd_ned_rows(q_frd_ned_wxyz: np.ndarray) -> np.ndarray:
    """(n, 4) unit FRD -> NED quaternions -> (n, 3) roll, pitch, yaw of FLU -> ENU, through scipy for many rows
    at once (``euler_zyx_from_wxyz(quat_frd_ned_to_flu_enu(q))`` to rounding, not bit for bit)."""
    q = np.asarray(q_frd_ned_wxyz, dtype=float).reshape(-1, 4)
    return _euler_zyx_rows(_R_NED_TO_ENU * Rotation.from_quat(q[:, [1, 2, 3, 0]]) * _R_FLU_TO_FRD)


def euler_zyx_flu_enu_from_euler_frd_ned_rows(rpy_frd_ned_rad: np.ndarray) -> np.ndarray:
    """(n, 3) roll, pitch, yaw of FRD -> NED (aeronautical) -> FLU -> ENU, through scipy for many rows at once."""
    rpy = np.asarray(rpy_frd_ned_rad, dtype=float).reshape(-1, 3)
    return _euler_zyx_rows(_R_NED_TO_ENU * Rotation.from_euler("ZYX", rpy[:, ::-1]) * _R_FLU_TO_FRD)


def wrap_pi(angle_rad: float | np.ndarray) -> float | np.ndarray:
    """Wrap to [-pi, pi)."""
    if type(angle_rad) is float:  # a float every controller tick: the same remainder without numpy's dispatch
        return (angle_rad + math.pi) % math.tau - math.pi
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi

"""The few quaternion operations the 100 Hz loops need, on plain ``[w, x, y, z]`` arrays.

scipy's Rotation is the reference (and the tests check these against it), but in scipy 1.17 each Rotation
operation costs ~50-100 us of array-API dispatch; the attitude and position laws need a dozen per tick, which
would make the emulated autopilot the slowest part of a lockstep flight. Hamilton convention, ``q`` rotates
body vectors into the world frame, as in flightcore.frames.
"""

from __future__ import annotations

import math

import numpy as np


def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (apply b, then a)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def normalized(q: np.ndarray) -> np.ndarray:
    return q / math.sqrt(float(q @ q))


def body_z(q: np.ndarray) -> np.ndarray:
    """Third column of the rotation matrix: the body z axis in world coordinates."""
    w, x, y, z = q
    return np.array([2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product (np.cross costs ~20 us of axis handling for one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def from_two_vectors(u: np.ndarray, v: np.ndarray) -> np.ndarray | None:
    """Shortest rotation taking unit vector ``u`` onto unit vector ``v``; None if they are opposite."""
    d = float(u @ v)
    if d < -1.0 + 1e-9:
        return None
    c = cross(u, v)
    return normalized(np.array([1.0 + d, c[0], c[1], c[2]]))


def about_z(angle_rad: float) -> np.ndarray:
    return np.array([math.cos(0.5 * angle_rad), 0.0, 0.0, math.sin(0.5 * angle_rad)])


def from_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion with w >= 0 (Shepperd's method: the largest diagonal term)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = np.array([(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s])
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = np.array([(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = np.array([(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s])
    q = normalized(q)
    return q if q[0] >= 0.0 else -q


def yaw_rad(q: np.ndarray) -> float:
    """Z-Y-X yaw of a body -> world quaternion."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

"""The few quaternion (and scalar) operations the 100 Hz loops need, written once for numbers and CasADi SX.

The attitude and position laws are CasADi expressions compiled to C (``flightcore.codegen``), so these helpers
build SX graphs there; called with numpy arrays they compute numbers, so tests can pin them to scipy's Rotation
and to the generated C. Code that only ever computes numbers uses ``flightcore.frames``, the one float kit
(``frames.yaw_zyx_floats`` is ``yaw_rad``'s formula, ``frames.wxyz_mul_floats`` is ``mul``'s). A branch is
``_select(cond, a, b)``: a Python ``if`` on numbers, an ``if_else`` node on symbols. Hamilton convention,
``[w, x, y, z]``, ``q`` rotates body vectors into the world frame, as in flightcore.frames.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

Vec = Any  # np.ndarray of floats, or a CasADi SX column
_F64 = np.dtype(np.float64)


FLOAT_MAX = 1.7976931348623157e308  # |x| <= this is false for NaN and inf: a finiteness test C keeps


def all_finite(x: ca.SX) -> ca.SX:
    """SX: 1 where every element of ``x`` is finite (NaN and inf fail the comparison)."""
    return ca.mmin(ca.fabs(x) <= FLOAT_MAX)


def is_nan(x: ca.SX) -> ca.SX:
    """SX, per element: 1 where ``x`` is NaN (CasADi folds ``x != x`` to 0, so NaN is "neither <= nor >")."""
    return ca.logic_not(ca.logic_or(ca.fabs(x) <= FLOAT_MAX, ca.fabs(x) > FLOAT_MAX))


def number(x: object) -> float:
    """``float(x)``, NaN for anything that is not a number (the compiled laws then treat it as missing)."""
    try:
        return float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


def floats(x: Any, n: int) -> list[float] | None:
    """``x`` as n Python floats, None if it does not have n components (numpy scalars are slow to compute on)."""
    if type(x) is np.ndarray and x.dtype is _F64 and x.shape == (n,):
        return x.tolist()
    v = np.asarray(x, dtype=float).reshape(-1)
    return v.tolist() if v.shape == (n,) else None


_SYMBOLIC = (ca.SX, ca.MX)


def is_symbolic(*xs: Any) -> bool:
    for x in xs:  # noqa: SIM110  (a loop: any(<generator>) costs more, and this runs per scalar operation)
        if type(x) is not float and isinstance(x, _SYMBOLIC):
            return True
    return False


def vec(*xs: Any) -> Vec:
    """Column of the given scalars: an SX column if any is symbolic, else a float array."""
    return ca.vertcat(*xs) if is_symbolic(*xs) else np.array(xs, dtype=float)


def select(cond: Any, a: Any, b: Any) -> Any:
    """``a if cond else b``; on symbols both sides are built and the C code picks one (NaN-safe)."""
    if isinstance(cond, bool | np.bool_):
        return a if cond else b
    return ca.if_else(cond, a, b)


def both(a: Any, b: Any) -> Any:
    """Logical and of two conditions."""
    return ca.logic_and(a, b) if is_symbolic(a, b) else bool(a and b)


def sqrt(x: Any) -> Any:
    return ca.sqrt(x) if is_symbolic(x) else math.sqrt(x)


def sin(x: Any) -> Any:
    return ca.sin(x) if is_symbolic(x) else math.sin(x)


def cos(x: Any) -> Any:
    return ca.cos(x) if is_symbolic(x) else math.cos(x)


def acos(x: Any) -> Any:
    return ca.acos(x) if is_symbolic(x) else math.acos(x)


def atan2(y: Any, x: Any) -> Any:
    return ca.atan2(y, x) if is_symbolic(y, x) else math.atan2(y, x)


def fmin(a: Any, b: Any) -> Any:
    return ca.fmin(a, b) if is_symbolic(a, b) else min(a, b)


def fmax(a: Any, b: Any) -> Any:
    return ca.fmax(a, b) if is_symbolic(a, b) else max(a, b)


def dot3(a: Vec, b: Vec) -> Any:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def norm3(a: Vec) -> Any:
    return sqrt(dot3(a, a))


def mul(a: Vec, b: Vec) -> Vec:
    """Hamilton product a * b (apply b, then a)."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return vec(
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def conj(q: Vec) -> Vec:
    return vec(q[0], -q[1], -q[2], -q[3])


def normalized(q: Vec) -> Vec:
    return q / sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])


def body_z(q: Vec) -> Vec:
    """Third column of the rotation matrix: the body z axis in world coordinates."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return vec(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))


def cross(a: Vec, b: Vec) -> Vec:
    return vec(a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def tilt_between(u: Vec, v: Vec) -> tuple[Vec, Any]:
    """(shortest rotation taking unit vector ``u`` onto unit vector ``v``, whether they are opposite).

    When they are opposite the rotation is undefined and the returned one is not meaningful.
    """
    d = dot3(u, v)
    opposite = d < -1.0 + 1e-9
    c = cross(u, v)
    q = vec(1.0 + d, c[0], c[1], c[2])
    n = sqrt(dot3(c, c) + (1.0 + d) * (1.0 + d))
    return q / select(n > 1e-12, n, 1.0), opposite


def from_two_vectors(u: Vec, v: Vec) -> Vec | None:
    """Shortest rotation taking unit vector ``u`` onto unit vector ``v``; None if they are opposite (numbers)."""
    q, opposite = tilt_between(np.asarray(u, dtype=float), np.asarray(v, dtype=float))
    return None if opposite else q


def about_z(angle_rad: Any) -> Vec:
    return vec(cos(0.5 * angle_rad), 0.0, 0.0, sin(0.5 * angle_rad))


def from_matrix(r: Any) -> Vec:
    """Rotation matrix -> unit quaternion with w >= 0 (Shepperd's method: the largest diagonal term).

    ``r`` is a 3x3 array or SX, or the three columns ``(x, y, z)`` as a tuple.
    """
    if isinstance(r, tuple):
        cols = r
        m = [[cols[j][i] for j in range(3)] for i in range(3)]
    else:
        m = [[r[i, j] for j in range(3)] for i in range(3)]
    tr = m[0][0] + m[1][1] + m[2][2]
    cands = []
    s = 2.0 * sqrt(fmax(1.0 + tr, 1e-300))
    cands.append(vec(0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s))
    s = 2.0 * sqrt(fmax(1.0 + m[0][0] - m[1][1] - m[2][2], 1e-300))
    cands.append(vec((m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s))
    s = 2.0 * sqrt(fmax(1.0 + m[1][1] - m[0][0] - m[2][2], 1e-300))
    cands.append(vec((m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s))
    s = 2.0 * sqrt(fmax(1.0 + m[2][2] - m[0][0] - m[1][1], 1e-300))
    cands.append(vec((m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s))
    q = select(
        tr > 0.0,
        cands[0],
        select(
            both(m[0][0] > m[1][1], m[0][0] > m[2][2]),
            cands[1],
            select(m[1][1] > m[2][2], cands[2], cands[3]),
        ),
    )
    q = normalized(q)
    return select(q[0] >= 0.0, q, -q)


def yaw_rad(q: Vec) -> Any:
    """Z-Y-X yaw of a body -> world quaternion."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

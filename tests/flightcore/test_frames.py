"""The one NED/FRD <-> ENU/FLU conversion, checked against scipy's Rotation and by hand, both ways."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from flightcore import frames

NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])


def _random_quats(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_vectors_both_ways():
    v = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(frames.ned_to_enu(v), [2.0, 1.0, -3.0])
    np.testing.assert_allclose(frames.enu_to_ned(frames.ned_to_enu(v)), v)
    rows = np.arange(12.0).reshape(4, 3)
    np.testing.assert_allclose(frames.ned_to_enu(rows), rows @ NED_TO_ENU.T)
    np.testing.assert_allclose(frames.frd_to_flu(v), [1.0, -2.0, -3.0])
    np.testing.assert_allclose(frames.flu_to_frd(frames.frd_to_flu(rows)), rows)


def test_quaternion_conversion_matches_the_matrix_definition():
    for q in _random_quats(200):
        q_enu = frames.quat_frd_ned_to_flu_enu(q)
        r_frd_ned = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        expected = NED_TO_ENU @ r_frd_ned @ FLU_TO_FRD
        got = Rotation.from_quat([q_enu[1], q_enu[2], q_enu[3], q_enu[0]]).as_matrix()
        np.testing.assert_allclose(got, expected, atol=1e-12)
        back = frames.quat_flu_enu_to_frd_ned(q_enu)
        assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-12
        assert q_enu[0] >= 0.0


def test_heading_conventions_by_hand():
    # Facing north, level, in NED is facing +y (yaw +90 deg) in ENU.
    rpy = frames.euler_zyx_from_wxyz(frames.quat_frd_ned_to_flu_enu(np.array([1.0, 0, 0, 0])))
    np.testing.assert_allclose(rpy, [0.0, 0.0, math.pi / 2], atol=1e-12)
    # Nose down 10 deg in NED/FRD (negative pitch) stays nose down: FLU pitch about +y(left) is +10 deg.
    q = frames.wxyz_from_euler_zyx(0.0, math.radians(-10.0), 0.0)
    rpy = frames.euler_zyx_from_wxyz(frames.quat_frd_ned_to_flu_enu(q))
    np.testing.assert_allclose(rpy, [0.0, math.radians(10.0), math.pi / 2], atol=1e-12)


def test_euler_matches_scipy_both_ways():
    for q in _random_quats(200, seed=1):
        rpy = frames.euler_zyx_from_wxyz(q)
        yaw, pitch, roll = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_euler("ZYX")
        np.testing.assert_allclose(rpy, [roll, pitch, yaw], atol=1e-9)
        q2 = frames.wxyz_from_euler_zyx(*rpy)
        assert min(np.abs(q2 - q).max(), np.abs(q2 + q).max()) < 1e-9


def test_wrap_pi():
    np.testing.assert_allclose(frames.wrap_pi(np.array([3 * math.pi, -3.5 * math.pi, 0.1])),
                               [-math.pi, 0.5 * math.pi, 0.1], atol=1e-12)


def test_rotate_matches_scipy():
    rng = np.random.default_rng(4)
    for q in _random_quats(100, seed=3):
        v = rng.normal(size=3)
        expected = Rotation.from_quat([q[1], q[2], q[3], q[0]]).apply(v)
        np.testing.assert_allclose(frames.rotate_wxyz(q, v), expected, atol=1e-12)


def test_float_quaternion_pieces_match_scipy():
    """The plant sensors' per-sample pieces (on lists of floats) against scipy's Rotation."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        p, q = Rotation.random(random_state=rng), Rotation.random(random_state=rng)
        pw, qw = frames.rotation_to_wxyz(p).tolist(), frames.rotation_to_wxyz(q).tolist()
        prod = np.array(frames.wxyz_mul_floats(pw, qw))
        np.testing.assert_allclose(prod * np.sign(prod[0]), frames.rotation_to_wxyz(p * q), atol=1e-12)
        np.testing.assert_allclose(np.array(frames.matrix_rows_floats(pw)), p.as_matrix(), atol=1e-12)
        rv = rng.normal(size=3) * rng.choice([1e-14, 1e-3, 1.0])
        qv = np.array(frames.wxyz_from_rotvec_floats(rv.tolist()))
        np.testing.assert_allclose(qv / np.linalg.norm(qv), frames.rotation_to_wxyz(Rotation.from_rotvec(rv)),
                                   atol=1e-12)
        expected = frames.rotation_to_wxyz(p * Rotation.from_rotvec(rv))
        np.testing.assert_allclose(frames.wxyz_times_rotvec(pw, rv), expected, atol=1e-15)


def test_nlerp_ends_and_hemisphere():
    a, b = frames.wxyz_from_euler_zyx(0.1, 0.2, 0.3).tolist(), frames.wxyz_from_euler_zyx(0.1, 0.2, 0.35).tolist()
    assert frames.wxyz_nlerp_floats(b, a, 0.0) is b
    np.testing.assert_allclose(frames.wxyz_nlerp_floats(b, a, 1.0), a, atol=1e-15)
    # the other hemisphere's sign of ``a`` is the same rotation: the result does not flip
    np.testing.assert_allclose(frames.wxyz_nlerp_floats(b, [-c for c in a], 0.5), frames.wxyz_nlerp_floats(b, a, 0.5),
                               atol=1e-15)


def test_matrix_and_yaw_helpers_agree_with_the_quaternion_ones():
    for rpy in np.random.default_rng(5).uniform(-1.2, 1.2, size=(100, 3)):
        q = frames.wxyz_from_euler_zyx(*rpy)
        np.testing.assert_allclose(frames.matrix_from_euler_zyx(*rpy), wxyz_matrix(q), atol=1e-12)
        assert frames.yaw_zyx_floats(*q.tolist()) == frames.euler_zyx_floats(*q.tolist())[2]
    w, x, y, z = frames.wxyz_from_yaw(2.5 * math.pi)  # no hemisphere flip: w < 0 here
    assert w < 0.0 and x == y == 0.0
    np.testing.assert_allclose(frames.euler_zyx_from_wxyz(np.array([w, x, y, z])), [0.0, 0.0, 0.5 * math.pi],
                               atol=1e-12)


def wxyz_matrix(q: np.ndarray) -> np.ndarray:
    return Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()


def test_vectorised_euler_rows_match_the_per_message_path():
    q = _random_quats(50, seed=6)
    rows = frames.euler_zyx_flu_enu_from_wxyz_frd_ned_rows(q)
    expected = np.array([frames.euler_zyx_from_wxyz(frames.quat_frd_ned_to_flu_enu(row)) for row in q])
    np.testing.assert_allclose(rows, expected, atol=1e-9)
    rpy = np.random.default_rng(7).uniform(-1.0, 1.0, size=(50, 3))
    rows = frames.euler_zyx_flu_enu_from_euler_frd_ned_rows(rpy)
    expected = np.array([frames.euler_zyx_from_wxyz(frames.quat_frd_ned_to_flu_enu(frames.wxyz_from_euler_zyx(*r)))
                         for r in rpy])
    np.testing.assert_allclose(rows, expected, atol=1e-9)

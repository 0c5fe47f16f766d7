"""nodes/arm/rotations.py, once, against scipy's Rotation (an independent implementation):
both quaternion orders, matrices, roll-pitch-yaw, Rodrigues, products, means."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nodes.arm import rotations as ro

RNG = np.random.default_rng(11)
R = Rotation.random(500, random_state=7)


def _canon_xyzw(q):
    return np.where(q[..., 3:] < 0, -q, q)


def test_matrix_and_quaternion_xyzw_agree_with_scipy():
    q = R.as_quat()                                   # scipy: (x, y, z, w)
    np.testing.assert_allclose(ro.matrix_from_quat_xyzw(q), R.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(ro.quat_xyzw_from_matrix(R.as_matrix()), _canon_xyzw(q), atol=1e-12)
    for m, qq in zip(R.as_matrix()[:50], _canon_xyzw(q)[:50], strict=True):
        np.testing.assert_allclose(ro.quat_xyzw_from_matrix_1(m.tolist()), qq, atol=1e-12)
    # any norm > 0 is accepted on the way in
    np.testing.assert_allclose(ro.matrix_from_quat_xyzw(3.0 * q), R.as_matrix(), atol=1e-12)


def test_wxyz_is_the_same_rotation_in_mujoco_order():
    q_wxyz = R.as_quat(scalar_first=True)
    np.testing.assert_allclose(ro.matrix_from_quat_wxyz(q_wxyz), R.as_matrix(), atol=1e-12)
    back = ro.quat_wxyz_from_matrix(R.as_matrix())
    np.testing.assert_allclose(back, np.where(q_wxyz[:, :1] < 0, -q_wxyz, q_wxyz), atol=1e-12)
    np.testing.assert_allclose(ro.xyzw_from_wxyz(q_wxyz), R.as_quat(), atol=0)
    np.testing.assert_allclose(ro.wxyz_from_xyzw(R.as_quat()), q_wxyz, atol=0)
    p = RNG.normal(size=(500, 3))
    g = ro.pose_matrices_wxyz(p, q_wxyz)
    np.testing.assert_allclose(g[:, :3, :3], R.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(g[:, :3, 3], p)
    np.testing.assert_allclose(g[:, 3], np.tile([0, 0, 0, 1.0], (500, 1)))


def test_roll_pitch_yaw_is_fixed_axes_xyz():
    rpy = RNG.uniform(-np.pi, np.pi, size=(200, 3))
    ref = Rotation.from_euler("xyz", rpy)             # scipy lower case: extrinsic x, y, z
    np.testing.assert_allclose(ro.matrix_from_rpy(rpy), ref.as_matrix(), atol=1e-12)
    for a, q in zip(rpy[:50], ref.as_quat(scalar_first=True)[:50], strict=True):
        got = ro.quat_wxyz_from_rpy(a)
        assert min(np.abs(got - q).max(), np.abs(got + q).max()) < 1e-12


def test_exp_so3_products_and_conjugates():
    v = R.as_rotvec()
    np.testing.assert_allclose(ro.exp_so3(v), R.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(ro.exp_so3(np.zeros(3)), np.eye(3), atol=0)
    a, b = R[:250], R[250:]
    prod = ro.quat_mul_xyzw(a.as_quat(), b.as_quat())
    np.testing.assert_allclose(ro.matrix_from_quat_xyzw(prod), (a * b).as_matrix(), atol=1e-12)
    inv = ro.quat_conj_xyzw(a.as_quat())
    np.testing.assert_allclose(ro.matrix_from_quat_xyzw(inv), a.inv().as_matrix(), atol=1e-12)
    w = RNG.normal(size=(100, 3))
    x = RNG.normal(size=(100, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", ro.skew(w), x), np.cross(w, x), atol=1e-12)


def test_rotation_between_and_the_mean():
    a = RNG.normal(size=(100, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = RNG.normal(size=(100, 3))
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    for u, v in zip(a, b, strict=True):
        m = ro.rotation_between(u, v)
        np.testing.assert_allclose(m @ u, v, atol=1e-10)
        np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-10)
    m = ro.rotation_between(np.array([0, 0, 1.0]), np.array([0, 0, -1.0]))   # opposite
    np.testing.assert_allclose(m @ [0, 0, 1.0], [0, 0, -1.0], atol=1e-12)
    base = Rotation.random(random_state=3)
    near = base * Rotation.from_rotvec(RNG.normal(scale=1e-3, size=(50, 3)))
    q = near.as_quat()
    q[::2] *= -1                                      # the mean aligns signs itself
    mean = ro.quat_mean_xyzw(q)
    ref = near.mean().as_quat()
    assert min(np.abs(mean - ref).max(), np.abs(mean + ref).max()) < 1e-6


@pytest.mark.parametrize("fn", [ro.matrix_from_quat_xyzw, ro.matrix_from_quat_wxyz])
def test_batch_shapes_are_kept(fn):
    q = R.as_quat().reshape(5, 100, 4)
    assert fn(q).shape == (5, 100, 3, 3)


@pytest.mark.parametrize("sa, sb", [((5, 3), (5, 3)), ((4, 1, 3), (1, 6, 3)), ((3,), (7, 3)),
                                    ((2, 3, 1, 1, 3), (1, 1, 4, 5, 3))])
def test_cross_is_numpys_cross_broadcast(sa, sb):
    a, b = RNG.normal(size=sa), RNG.normal(size=sb)
    np.testing.assert_allclose(ro.cross(a, b), np.cross(a, b), rtol=1e-12, atol=1e-15)

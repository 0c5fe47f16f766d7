"""Rotation maths, in one place: quaternions, rotation matrices, roll-pitch-yaw, so(3).

Every quaternion name carries its component order: ``_xyzw`` is NatNet's (and scipy's) order,
``_wxyz`` MuJoCo's and rerun's. Functions are vectorised over leading axes (``(..., 4)``,
``(..., 3, 3)``) unless their name ends in ``_1`` (one rotation in plain floats, for per-frame
hot paths where numpy's call overhead dominates). Quaternions returned are unit with the
scalar part >= 0. Roll-pitch-yaw is ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (fixed axes x, y, z:
roll first), the URDF convention. Tested once against scipy (``tests/test_rotations.py``).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "skew", "cross", "exp_so3", "rotation_between",
    "matrix_from_quat_xyzw", "quat_xyzw_from_matrix", "quat_xyzw_from_matrix_1",
    "matrix_from_quat_wxyz", "quat_wxyz_from_matrix",
    "xyzw_from_wxyz", "wxyz_from_xyzw",
    "quat_mul_xyzw", "quat_conj_xyzw", "quat_mean_xyzw",
    "matrix_from_rpy", "quat_wxyz_from_rpy", "pose_matrices_wxyz",
]


# --- so(3) -------------------------------------------------------------------------------------

def skew(w: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices: ``skew(a) @ b == a x b``."""
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape + (3,))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` over (..., 3), broadcast; as ``np.cross`` but by components, without its axis
    handling, which costs more than the arithmetic on the arm's small arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def exp_so3(w: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors [rad] -> (..., 3, 3) rotation matrices (Rodrigues)."""
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    k = skew(w)
    small = th < 1e-12
    a = np.where(small, 1.0, np.sin(th) / np.where(small, 1.0, th))
    b = np.where(small, 0.5, (1 - np.cos(th)) / np.where(small, 1.0, th * th))
    return np.eye(3) + a * k + b * (k @ k)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking unit vector ``a`` onto unit vector ``b``."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:                       # opposite: any perpendicular axis, half turn
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = skew(v)
    return np.eye(3) + k + k @ k / (1 + c)


# --- quaternions (x, y, z, w) --------------------------------------------------------------------

def matrix_from_quat_xyzw(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w), any norm > 0 -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=float)
    n2 = np.sum(q * q, axis=-1)
    s = 2.0 / np.where(n2 > 0, n2, 1.0)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xs, ys, zs = x * s, y * s, z * s
    wx, wy, wz = w * xs, w * ys, w * zs
    xx, xy, xz = x * xs, x * ys, x * zs
    yy, yz, zz = y * ys, y * zs, z * zs
    return np.stack([
        np.stack([1 - yy - zz, xy - wz, xz + wy], -1),
        np.stack([xy + wz, 1 - xx - zz, yz - wx], -1),
        np.stack([xz - wy, yz + wx, 1 - xx - yy], -1)], -2)


def quat_xyzw_from_matrix(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (x, y, z, w), w >= 0."""
    r = np.asarray(r, dtype=float)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    # Four candidate square roots; the largest is well conditioned (Shepperd's method).
    t = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                  1 - m00 - m11 + m22], -1)
    k = np.argmax(t, axis=-1)[..., None]
    tk = np.take_along_axis(t, k, -1)[..., 0]
    s = 0.5 / np.sqrt(tk)
    a = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                  r[..., 1, 0] - r[..., 0, 1]], -1)          # 4w(x, y, z)
    b = np.stack([r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0],
                  r[..., 1, 2] + r[..., 2, 1]], -1)          # 4(xy, xz, yz)
    cands = np.stack([
        np.stack([a[..., 0], a[..., 1], a[..., 2], tk], -1),
        np.stack([tk, b[..., 0], b[..., 1], a[..., 0]], -1),
        np.stack([b[..., 0], tk, b[..., 2], a[..., 1]], -1),
        np.stack([b[..., 1], b[..., 2], tk, a[..., 2]], -1)], -2)
    q = np.take_along_axis(cands, k[..., None], -2)[..., 0, :] * s[..., None]
    q = np.where(q[..., 3:] < 0, -q, q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_xyzw_from_matrix_1(r) -> tuple[float, float, float, float]:
    """One rotation (3 rows of 3 floats) -> (x, y, z, w), w >= 0, in plain floats."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = r
    t = (1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22)
    k = max(range(4), key=t.__getitem__)
    h = 0.5 / math.sqrt(t[k])
    if k == 0:
        q = (m21 - m12, m02 - m20, m10 - m01, t[0])
    elif k == 1:
        q = (t[1], m01 + m10, m02 + m20, m21 - m12)
    elif k == 2:
        q = (m01 + m10, t[2], m12 + m21, m02 - m20)
    else:
        q = (m02 + m20, m12 + m21, t[3], m10 - m01)
    sign = h if q[3] >= 0 else -h
    x, y, z, w = (c * sign for c in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return x / n, y / n, z / n, w / n


def quat_mul_xyzw(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (..., 4) quaternions (x, y, z, w): rotation a after b."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=float), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], -1)


def quat_conj_xyzw(q: np.ndarray) -> np.ndarray:
    """The conjugate (the inverse, for a unit quaternion) of (..., 4) quaternions (x, y, z, w)."""
    return np.asarray(q, dtype=float) * np.array([-1.0, -1.0, -1.0, 1.0])


def quat_mean_xyzw(q: np.ndarray, axis: int = 0, weights: np.ndarray | None = None) -> np.ndarray:
    """Mean of unit quaternions (x, y, z, w) along ``axis`` (signs aligned to the first): the
    chordal L2 mean, exact for identical inputs and accurate to second order for nearby ones."""
    q = np.moveaxis(np.asarray(q, dtype=float), axis, 0)
    ref = q[0]
    sign = np.where(np.sum(q * ref, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    w = 1.0 if weights is None else np.moveaxis(np.asarray(weights, float), axis, 0)[..., None]
    m = np.sum(q * sign * w, axis=0)
    return m / np.linalg.norm(m, axis=-1, keepdims=True)


def slerp_xyzw(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation of two unit quaternions (x, y, z, w), ``s`` in [0, 1], the short
    way round (linear and renormalised when they are within ~2 deg)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    d = float(np.dot(a, b))
    if d < 0.0:
        b, d = -b, -d
    if d > 0.9995:
        q = a + s * (b - a)
        return q / np.linalg.norm(q)
    th = math.acos(d)
    return (math.sin((1.0 - s) * th) * a + math.sin(s * th) * b) / math.sin(th)


def nlerp_xyzw(a: np.ndarray, b: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Normalised linear interpolation of (..., 4) unit quaternions (x, y, z, w) the short way,
    ``s`` (...,) in [0, 1]: slerp's path, its speed uneven by < 1e-4 relative for steps under
    2 deg (vectorised, for dense resampling)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    b = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0.0, -b, b)
    q = a + np.asarray(s, dtype=float)[..., None] * (b - a)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# --- quaternions (w, x, y, z) --------------------------------------------------------------------

def xyzw_from_wxyz(q_wxyz: np.ndarray) -> np.ndarray:
    return np.roll(np.asarray(q_wxyz, dtype=float), -1, axis=-1)


def wxyz_from_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    return np.roll(np.asarray(q_xyzw, dtype=float), 1, axis=-1)


def matrix_from_quat_wxyz(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices."""
    return matrix_from_quat_xyzw(xyzw_from_wxyz(q_wxyz))


def quat_wxyz_from_matrix(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z), w >= 0."""
    return wxyz_from_xyzw(quat_xyzw_from_matrix(r))


def pose_matrices_wxyz(p_m: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """(k, 4, 4) homogeneous transforms from (k, 3) positions [m] and (k, 4) quaternions
    (w, x, y, z), MuJoCo's ``xpos`` / ``xquat``."""
    p_m = np.asarray(p_m, dtype=float)
    g = np.tile(np.eye(4), p_m.shape[:-1] + (1, 1))
    g[..., :3, :3] = matrix_from_quat_wxyz(q_wxyz)
    g[..., :3, 3] = p_m
    return g


# --- roll, pitch, yaw ----------------------------------------------------------------------------

def matrix_from_rpy(rpy_rad) -> np.ndarray:
    """(..., 3) roll, pitch, yaw [rad] -> (..., 3, 3) ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    r = np.asarray(rpy_rad, dtype=float)
    cr, sr = np.cos(r[..., 0]), np.sin(r[..., 0])
    cp, sp = np.cos(r[..., 1]), np.sin(r[..., 1])
    cy, sy = np.cos(r[..., 2]), np.sin(r[..., 2])
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1)], -2)


def quat_wxyz_from_rpy(rpy_rad) -> np.ndarray:
    """Quaternion (w, x, y, z) of one roll-pitch-yaw [rad] (``Rz(yaw) Ry(pitch) Rx(roll)``)."""
    r, p, y = (0.5 * float(a) for a in rpy_rad)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    ])


def quat_integrate_wxyz(q_wxyz: np.ndarray, w_body_rad_s: np.ndarray, dt_s: float) -> np.ndarray:
    """``q`` (w, x, y, z; world <- body) turned by the body rate ``w`` [rad/s] held for ``dt`` [s]:
    q * exp(w dt / 2), exact for a constant rate, renormalised."""
    w = np.asarray(w_body_rad_s, dtype=float)
    th = float(np.linalg.norm(w)) * dt_s
    if th < 1e-12:
        return np.asarray(q_wxyz, dtype=float).copy()
    axis = w / np.linalg.norm(w)
    dq = np.array([*(axis * math.sin(th / 2.0)), math.cos(th / 2.0)])     # xyzw
    q = quat_mul_xyzw(xyzw_from_wxyz(q_wxyz), dq)
    return wxyz_from_xyzw(q / np.linalg.norm(q))

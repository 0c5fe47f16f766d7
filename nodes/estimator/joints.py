"""Exact U-joint angles, the tool pose and joint velocities from the mocap rigid bodies.

What is observable (hardware-facts section 5): every body rides on a rigid *piece* (piece 0 =
base, piece s >= 1 = the plate-spacer-plate piece below segment s), none on a central rod. For
segment s (0-based) the rod hangs from the top U-joint centre ``u[2s]`` (fixed in piece s) to
the bottom U-joint centre ``u[2s+1]`` (fixed in piece s+1), and

    R_rod    = R_s   . Rot(a1, q0) Rot(a2, q1)        (top U-joint: axes a1, a2 of the arm)
    R_{s+1}  = R_rod . Rot(b1, q2) Rot(b2, q3)        (bottom U-joint: axes b1, b2)

with all frames parallel to the base frame at q = 0. So:

1. Top angles (q0, q1) from the rod direction d = unit(u[2s+1] - u[2s]), both points measured
   (body positions, or a piece pose for a point without its own body), expressed in piece s's
   frame. In the top joint's basis B = [a1 a2 a1xa2], with the rod along sigma*(a1xa2) at q = 0,
   B^T R_s^T d = sigma (sin q1, -sin q0 cos q1, cos q0 cos q1).
2. With q0, q1 the rod's rotation is known (including its twist about its own axis, which no
   body sees but the U-joint's kinematics fixes), and (q2, q3) follow from where the piece
   below's normal m = b1xb2 points in the rod frame: in the basis C = [b1 b2 m],
   C^T R_rod^T R_{s+1} m = (sin q3, -sin q2 cos q3, cos q2 cos q3). Using only that column
   makes the bottom angles blind to rotation noise about the lower piece's own normal, which the
   joint cannot produce anyway.

No small-angle or swing-only approximation: with exact inputs the angles are exact (float64
round-off) anywhere the U-joints are not at +-90 degrees. Pieces carrying two bodies average
them (quaternion mean; point positions mean of each body's estimate), and still work with either
body alone, so a joint is invalid only when a piece adjacent to it has no tracked body.

Body frames relate to their piece's frame by the zero-pose calibration (``calibration.py``):
``R_piece = R_body R_pb^T``, origin ``o = p_body - R_piece t_pb``. Everything here is pure and
vectorised over any leading batch shape; :class:`JointEstimator` adds the per-frame state (held
values, validity, filtered velocities).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from ..arm.description import ArmDescription
from ..arm.rotations import (
    matrix_from_quat_xyzw,
    quat_conj_xyzw,
    quat_mul_xyzw,
    quat_xyzw_from_matrix_1,
)
from ..config import positive
from ..errors import UmarmError

if TYPE_CHECKING:
    from .calibration import MocapCalibration


# --- the per-arm constants ---------------------------------------------------------------------

class ReconstructionError(UmarmError, ValueError):
    """The arm description does not allow the exact reconstruction (names what is wrong)."""


@dataclass(frozen=True, eq=False)
class Geometry:
    """Constants of the reconstruction for one arm and one calibration. Build with
    :meth:`from_arm`. Body order = ``arm.mocap_bodies``; K = n_segments + 1 pieces."""

    body_ids: np.ndarray        # (B,)
    body_piece: np.ndarray      # (B,)
    q_pb_inv: np.ndarray        # (B, 4) inverse of each body's orientation in its piece
    in_piece: np.ndarray        # (K, B) 1.0 where body b rides on piece k
    point_piece: np.ndarray     # (J,) piece of each point: tops, bottoms, tool, base origin
    point_bodies: np.ndarray    # (J, B) 1.0 where body b can locate point j (same piece)
    lever_m: np.ndarray         # (J, B, 3) point minus body origin, piece frame
    top_basis: np.ndarray       # (S, 3, 3) columns a1, a2, a1 x a2 (piece frame = base at q=0)
    top_sigma: np.ndarray       # (S,) +-1: rod along sigma * (a1 x a2) at q = 0
    bottom_normal: np.ndarray   # (S, 3) m = b1 x b2
    bottom_from_top: np.ndarray  # (S, 3, 3) C^T B
    n_segments: int

    @property
    def n_joints(self) -> int:
        return 4 * self.n_segments

    @cached_property
    def fast(self) -> tuple:
        """The same constants as plain floats, for :func:`reconstruct_1`."""
        qinv = [tuple(map(float, r)) for r in self.q_pb_inv]
        pieces = [[b for b in range(len(self.body_ids)) if self.in_piece[k, b]]
                  for k in range(self.in_piece.shape[0])]
        points = [(int(self.point_piece[j]),
                   [(b, tuple(map(float, self.lever_m[j, b]))) for b in range(len(self.body_ids))
                    if self.point_bodies[j, b]]) for j in range(len(self.point_piece))]
        segs = [(tuple(map(float, self.top_basis[s].ravel())), float(self.top_sigma[s]),
                 tuple(map(float, self.bottom_normal[s])),
                 tuple(map(float, self.bottom_from_top[s].ravel())))
                for s in range(self.n_segments)]
        return qinv, pieces, points, segs

    @classmethod
    def from_arm(cls, arm: ArmDescription, calibration: MocapCalibration | None = None) -> Geometry:
        """Precompute everything; ``calibration`` None = bodies exactly at their nominal pivots
        with their piece's axes."""
        n = arm.n_segments
        k_pieces = n + 1
        bodies = arm.mocap_bodies
        ids = np.array([b.id for b in bodies], dtype=np.int64)
        piece = np.array([b.piece for b in bodies], dtype=np.int64)
        origins = np.zeros((k_pieces, 3))
        for k in range(1, k_pieces):
            origins[k] = arm.link_frames0[arm.piece_link(k)][:3, 3]
        if calibration is None:
            q_pb = np.tile([0.0, 0.0, 0.0, 1.0], (len(bodies), 1))
            t_pb = np.array([b.pivot_m - origins[b.piece] for b in bodies])
        else:
            q_pb, t_pb = calibration.arrays(arm)
        in_piece = (piece[None, :] == np.arange(k_pieces)[:, None]).astype(float)
        missing = [k for k in range(k_pieces) if not in_piece[k].any()]
        if missing:
            raise ReconstructionError(f"{arm.file}: pieces {missing} carry no mocap body; every "
                                      f"piece needs at least one for the exact angles")
        centres = arm.ujoint_centres_m
        pts = [centres[2 * s] for s in range(n)] + [centres[2 * s + 1] for s in range(n)]
        pts += [arm.tool_point_m, origins[0]]
        pp = np.array([s for s in range(n)] + [s + 1 for s in range(n)] + [n, 0])
        point_bodies = (piece[None, :] == pp[:, None]).astype(float)
        local = np.array(pts) - origins[pp]                       # (J, 3) piece frame
        lever = (local[:, None, :] - t_pb[None, :, :]) * point_bodies[..., None]

        top_basis, sigma, normal, cb = [], [], [], []
        for s in range(n):
            a1, a2 = arm.joints[4 * s].axis, arm.joints[4 * s + 1].axis
            b1, b2 = arm.joints[4 * s + 2].axis, arm.joints[4 * s + 3].axis
            if not (np.allclose(arm.joints[4 * s].point_m, arm.joints[4 * s + 1].point_m)
                    and np.allclose(arm.joints[4 * s + 2].point_m, arm.joints[4 * s + 3].point_m)):
                raise ReconstructionError(f"{arm.file}: segment {s}: the two axes of a U-joint "
                                          f"must meet at its centre")
            bt = np.stack([a1, a2, np.cross(a1, a2)], -1)
            cbm = np.stack([b1, b2, np.cross(b1, b2)], -1)
            d0 = centres[2 * s + 1] - centres[2 * s]
            d0 = d0 / np.linalg.norm(d0)
            e0 = bt.T @ d0
            if abs(e0[0]) > 1e-9 or abs(e0[1]) > 1e-9:
                raise ReconstructionError(
                    f"{arm.file}: segment {s}: the rod must be perpendicular to both top axes at "
                    f"q = 0 (components {e0[:2]}) for the exact top angles")
            top_basis.append(bt)
            sigma.append(np.sign(e0[2]))
            normal.append(cbm[:, 2])
            cb.append(cbm.T @ bt)
        return cls(
            body_ids=ids, body_piece=piece, q_pb_inv=quat_conj_xyzw(q_pb), in_piece=in_piece,
            point_piece=pp, point_bodies=point_bodies, lever_m=lever,
            top_basis=np.array(top_basis), top_sigma=np.array(sigma),
            bottom_normal=np.array(normal), bottom_from_top=np.array(cb), n_segments=n)


@dataclass(frozen=True)
class Reconstruction:
    """One frame (or a batch) of measured joint angles and tool pose, before any state.

    ``q_rad`` (..., n) [rad] (meaningless where not ``valid``); ``tool_p_m`` (..., 3) [m] and
    ``tool_r`` (..., 3, 3) in the base frame; ``piece_valid`` (..., K): a piece has a tracked body.
    """

    q_rad: np.ndarray
    valid: np.ndarray
    tool_p_m: np.ndarray
    tool_r: np.ndarray
    tool_valid: np.ndarray
    piece_valid: np.ndarray


def reconstruct(geom: Geometry, p_m: np.ndarray, quat_xyzw: np.ndarray, tracked: np.ndarray
                ) -> Reconstruction:
    """Joint angles and tool pose from body poses in any fixed world frame (Motive's).

    ``p_m`` (..., B, 3) body positions [m], ``quat_xyzw`` (..., B, 4), ``tracked`` (..., B) the
    tracking-valid bits, bodies in ``geom`` order. A body with a non-finite or zero pose counts as
    untracked.
    """
    with np.errstate(invalid="ignore", over="ignore"):
        return _reconstruct(geom, np.asarray(p_m, dtype=float),
                            np.asarray(quat_xyzw, dtype=float), tracked)


def _reconstruct(geom: Geometry, p: np.ndarray, q: np.ndarray, tracked: np.ndarray
                 ) -> Reconstruction:
    n2 = np.sum(q * q, axis=-1)
    ok = (np.asarray(tracked, dtype=bool) & np.isfinite(p).all(-1) & np.isfinite(n2)
          & (n2 > 0.25))
    okf = ok.astype(float)
    s = geom.n_segments

    # piece orientations: each tracked body's estimate, sign-aligned to the first tracked body
    # of its piece, averaged
    qp = quat_mul_xyzw(q, geom.q_pb_inv)
    qp = qp / np.sqrt(np.where(ok, n2, 1.0))[..., None]
    mask = geom.in_piece * okf[..., None, :]                              # (..., K, B)
    first = np.argmax(mask, axis=-1)                                      # (..., K)
    ref = np.take_along_axis(qp, first[..., None], -2)                    # (..., K, 4)
    ref_b = np.take(ref, geom.body_piece, axis=-2)                        # (..., B, 4)
    sign = np.where(np.sum(qp * ref_b, axis=-1) < 0, -okf, okf)
    q_sum = np.einsum("...kb,...bi->...ki", geom.in_piece * sign[..., None, :], qp)
    piece_valid = mask.any(-1)
    r_piece = matrix_from_quat_xyzw(np.where(piece_valid[..., None], q_sum, [0.0, 0.0, 0.0, 1.0]))

    # points: every tracked body on the point's piece locates it; mean of those estimates
    r_pt = np.take(r_piece, geom.point_piece, axis=-3)                    # (..., J, 3, 3)
    est = p[..., None, :, :] + np.einsum("...jik,jbk->...jbi", r_pt, geom.lever_m)
    w = geom.point_bodies * okf[..., None, :]                             # (..., J, B)
    wsum = w.sum(-1)
    pts = np.einsum("...jb,...jbi->...ji", w, est) / np.where(wsum > 0, wsum, 1.0)[..., None]
    tops, bottoms = pts[..., :s, :], pts[..., s:2 * s, :]
    tool, origin = pts[..., 2 * s, :], pts[..., 2 * s + 1, :]

    # top U-joints: the rod direction in the top joint's basis
    d = bottoms - tops
    d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    a = r_piece[..., :s, :, :] @ geom.top_basis                           # (..., S, 3, 3)
    e = np.einsum("...sji,...sj->...si", a, d) * geom.top_sigma[:, None]
    q0 = np.arctan2(-e[..., 1], e[..., 2])
    q1 = np.arctan2(e[..., 0], np.hypot(e[..., 1], e[..., 2]))

    # bottom U-joints: the lower piece's normal in the rod frame
    m_w = np.einsum("...sij,sj->...si", r_piece[..., 1:, :, :], geom.bottom_normal)
    u = np.einsum("...sji,...sj->...si", a, m_w)
    c0, s0, c1, s1 = np.cos(q0), np.sin(q0), np.cos(q1), np.sin(q1)
    u1 = c0 * u[..., 1] + s0 * u[..., 2]
    u2 = -s0 * u[..., 1] + c0 * u[..., 2]
    ur = np.stack([c1 * u[..., 0] - s1 * u2, u1, s1 * u[..., 0] + c1 * u2], -1)
    v = np.einsum("sij,...sj->...si", geom.bottom_from_top, ur)
    q3 = np.arctan2(v[..., 0], np.hypot(v[..., 1], v[..., 2]))
    q2 = np.arctan2(-v[..., 1], v[..., 2])

    q_rad = np.stack([q0, q1, q2, q3], -1).reshape(q0.shape[:-1] + (4 * s,))
    seg_valid = piece_valid[..., :s] & piece_valid[..., 1:]
    valid = np.repeat(seg_valid, 4, axis=-1)

    # tool pose in the base frame (piece 0 = base)
    r_base = r_piece[..., 0, :, :]
    rt = np.swapaxes(r_base, -1, -2)
    tool_p = np.einsum("...ij,...j->...i", rt, tool - origin)
    tool_r = rt @ r_piece[..., s, :, :]
    tool_valid = piece_valid[..., 0] & piece_valid[..., s]
    return Reconstruction(q_rad, valid, tool_p, tool_r, tool_valid, piece_valid)


def base_pose(geom: Geometry, bodies: dict[int, tuple]) -> tuple[np.ndarray, np.ndarray] | None:
    """The base frame in Motive's world from one frame's rigid bodies: (r_wb (3, 3), origin_w
    (3,)), or None when no body on the base piece is tracked. ``bodies``: id -> (position (3,),
    quat_xyzw (4,), tracked). The frame :func:`reconstruct` puts the tool in: the first tracked
    base body's piece orientation and the base origin it locates (the calibration applied)."""
    s = geom.n_segments
    for i in np.flatnonzero(geom.in_piece[0]):
        base = bodies.get(int(geom.body_ids[i]))
        if base is None or not base[2]:
            continue
        qb, pb = np.asarray(base[1], dtype=float), np.asarray(base[0], dtype=float)
        if not (np.all(np.isfinite(qb)) and np.all(np.isfinite(pb)) and qb @ qb > 0.25):
            continue
        r_wb = matrix_from_quat_xyzw(quat_mul_xyzw(qb / np.linalg.norm(qb), geom.q_pb_inv[i]))
        return r_wb, pb + r_wb @ geom.lever_m[2 * s + 1, i]
    return None


def body_in_base(geom: Geometry, bodies: dict[int, tuple], body_id: int
                 ) -> tuple[np.ndarray, np.ndarray] | None:
    """A body that rides on no piece of the arm (the wand) in the base frame: (p_m (3,),
    r (3, 3)) or None when it, or every body on the base piece, is untracked in this frame
    (``bodies`` as for :func:`base_pose`)."""
    b = bodies.get(body_id)
    if b is None or not b[2]:
        return None
    qw, pw = np.asarray(b[1], dtype=float), np.asarray(b[0], dtype=float)
    if not (np.all(np.isfinite(qw)) and np.all(np.isfinite(pw)) and qw @ qw > 0.25):
        return None
    pose = base_pose(geom, bodies)
    if pose is None:
        return None
    r_wb, origin = pose
    return r_wb.T @ (pw - origin), r_wb.T @ matrix_from_quat_xyzw(qw / np.linalg.norm(qw))


def reconstruct_1(geom: Geometry, p_m, quat_xyzw, tracked
                  ) -> tuple[list[float], list[bool], tuple[float, float, float], tuple, bool]:
    """:func:`reconstruct` for one frame in plain Python floats (no numpy call overhead): the
    per-frame path. Returns (q_rad, valid, tool_p_m, tool_r as 3 row tuples, tool_valid)."""
    qinv, pieces, points, segs = geom.fast
    p = p_m.tolist() if hasattr(p_m, "tolist") else p_m
    qs = quat_xyzw.tolist() if hasattr(quat_xyzw, "tolist") else quat_xyzw
    tr = tracked.tolist() if hasattr(tracked, "tolist") else tracked
    n_b = len(qinv)
    ok = [False] * n_b
    qp: list = [None] * n_b
    for b in range(n_b):
        x, y, z, w = qs[b]
        n2 = x * x + y * y + z * z + w * w
        px, py, pz = p[b]
        if not (tr[b] and n2 > 0.25 and math.isfinite(n2) and math.isfinite(px + py + pz)):
            continue
        ok[b] = True
        bx, by, bz, bw = qinv[b]
        inv = 1.0 / math.sqrt(n2)
        qp[b] = ((w * bx + x * bw + y * bz - z * by) * inv, (w * by - x * bz + y * bw + z * bx) * inv,
                 (w * bz + x * by - y * bx + z * bw) * inv, (w * bw - x * bx - y * by - z * bz) * inv)
    rot: list = []
    piece_ok: list[bool] = []
    for members in pieces:
        sx = sy = sz = sw = 0.0
        ref = None
        for b in members:
            if not ok[b]:
                continue
            x, y, z, w = qp[b]
            if ref is None:
                ref = qp[b]
            elif x * ref[0] + y * ref[1] + z * ref[2] + w * ref[3] < 0:
                x, y, z, w = -x, -y, -z, -w
            sx += x
            sy += y
            sz += z
            sw += w
        if ref is None:
            piece_ok.append(False)
            rot.append((1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0))
            continue
        piece_ok.append(True)
        s2 = 2.0 / (sx * sx + sy * sy + sz * sz + sw * sw)
        xs, ys, zs = sx * s2, sy * s2, sz * s2
        wx, wy, wz = sw * xs, sw * ys, sw * zs
        xx, xy, xz = sx * xs, sx * ys, sx * zs
        yy, yz, zz = sy * ys, sy * zs, sz * zs
        rot.append((1 - yy - zz, xy - wz, xz + wy, xy + wz, 1 - xx - zz, yz - wx,
                    xz - wy, yz + wx, 1 - xx - yy))
    pts = []
    for k, members in points:
        r = rot[k]
        cx = cy = cz = 0.0
        cnt = 0
        for b, (lx, ly, lz) in members:
            if ok[b]:
                px, py, pz = p[b]
                cx += px + r[0] * lx + r[1] * ly + r[2] * lz
                cy += py + r[3] * lx + r[4] * ly + r[5] * lz
                cz += pz + r[6] * lx + r[7] * ly + r[8] * lz
                cnt += 1
        pts.append((cx / cnt, cy / cnt, cz / cnt) if cnt else (0.0, 0.0, 0.0))
    n_s = len(segs)
    q_out: list[float] = []
    valid: list[bool] = []
    for s, (bt, sigma, (mx, my, mz), cb) in enumerate(segs):
        r, rn = rot[s], rot[s + 1]
        # A = R_s B: world directions of a1, a2, a1 x a2
        a = [r[3 * i] * bt[j] + r[3 * i + 1] * bt[3 + j] + r[3 * i + 2] * bt[6 + j]
             for i in range(3) for j in range(3)]
        tx, ty, tz = pts[s]
        bx, by, bz = pts[n_s + s]
        dx, dy, dz = bx - tx, by - ty, bz - tz
        dn = math.sqrt(dx * dx + dy * dy + dz * dz) or 1.0
        dx, dy, dz = dx / dn * sigma, dy / dn * sigma, dz / dn * sigma
        e0 = a[0] * dx + a[3] * dy + a[6] * dz
        e1 = a[1] * dx + a[4] * dy + a[7] * dz
        e2 = a[2] * dx + a[5] * dy + a[8] * dz
        q0 = math.atan2(-e1, e2)
        q1 = math.atan2(e0, math.hypot(e1, e2))
        wx = rn[0] * mx + rn[1] * my + rn[2] * mz
        wy = rn[3] * mx + rn[4] * my + rn[5] * mz
        wz = rn[6] * mx + rn[7] * my + rn[8] * mz
        u0 = a[0] * wx + a[3] * wy + a[6] * wz
        u1 = a[1] * wx + a[4] * wy + a[7] * wz
        u2 = a[2] * wx + a[5] * wy + a[8] * wz
        c0, s0, c1, s1 = math.cos(q0), math.sin(q0), math.cos(q1), math.sin(q1)
        u1, u2 = c0 * u1 + s0 * u2, -s0 * u1 + c0 * u2
        u0, u2 = c1 * u0 - s1 * u2, s1 * u0 + c1 * u2
        v0 = cb[0] * u0 + cb[1] * u1 + cb[2] * u2
        v1 = cb[3] * u0 + cb[4] * u1 + cb[5] * u2
        v2 = cb[6] * u0 + cb[7] * u1 + cb[8] * u2
        q_out += [q0, q1, math.atan2(-v1, v2), math.atan2(v0, math.hypot(v1, v2))]
        seg_ok = piece_ok[s] and piece_ok[s + 1]
        valid += [seg_ok] * 4
    r0, rt = rot[0], rot[n_s]
    ox, oy, oz = pts[2 * n_s + 1]
    tx, ty, tz = pts[2 * n_s]
    tx, ty, tz = tx - ox, ty - oy, tz - oz
    tool_p = (r0[0] * tx + r0[3] * ty + r0[6] * tz, r0[1] * tx + r0[4] * ty + r0[7] * tz,
              r0[2] * tx + r0[5] * ty + r0[8] * tz)
    tool_r = tuple(tuple(r0[i] * rt[j] + r0[3 + i] * rt[3 + j] + r0[6 + i] * rt[6 + j]
                         for j in range(3)) for i in range(3))
    return q_out, valid, tool_p, tool_r, piece_ok[0] and piece_ok[n_s]


# --- the stateful estimator --------------------------------------------------------------------

@dataclass(frozen=True)
class VelocityFilterParams:
    """Joint velocities: the backward difference over the measured frame interval, low-passed by
    a first-order filter ``dq += alpha (raw - dq)``, ``alpha = 1 - exp(-2 pi cutoff_hz dt)`` (so a
    dropped frame is weighted by its real interval). At 120 Hz and 20 Hz cutoff alpha = 0.65; the
    filter's group delay is about 1 / (2 pi cutoff_hz) = 8 ms. A joint that was invalid, or a gap
    longer than ``max_gap_s``, restarts its filter at dq = 0."""

    cutoff_hz: float = field(default=20.0, metadata={"check": positive})
    max_gap_s: float = field(default=0.1, metadata={"check": positive})


@dataclass(frozen=True, slots=True)
class JointEstimate:
    """The estimator's output for one frame. ``valid[j]``: joint j measured in this frame (else
    ``q_rad[j]`` is the last measured value, held, and ``dq_rad_s[j]`` is 0). Times [ns] are the
    frame's measurement (camera mid-exposure) in the host's monotonic and wall clocks."""

    frame: int
    t_meas_mono_ns: int
    t_meas_wall_ns: int
    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    valid: np.ndarray
    tool_p_m: np.ndarray
    tool_quat_wxyz: np.ndarray
    tool_valid: bool


class JointEstimator:
    """Per-frame state around :func:`reconstruct_1`: hold, validity, filtered velocities."""

    def __init__(self, arm: ArmDescription, calibration: MocapCalibration | None = None,
                 velocity: VelocityFilterParams = VelocityFilterParams()) -> None:
        self.arm = arm
        self.geometry = Geometry.from_arm(arm, calibration)
        self.velocity = velocity
        n = self.geometry.n_joints
        self._q = [0.0] * n
        self._dq = [0.0] * n
        self._has = [False] * n                 # measured in the previous frame: differentiable
        self._t_ns = [0] * n
        self._tool_p = np.zeros(3)
        self._tool_q = np.array([1.0, 0.0, 0.0, 0.0])
        self._k = -2.0 * math.pi * velocity.cutoff_hz

    @property
    def body_ids(self) -> np.ndarray:
        return self.geometry.body_ids

    def reset(self) -> None:
        """Forget the held values and velocities (e.g. after a calibration change)."""
        n = self.geometry.n_joints
        self._has = [False] * n
        self._dq = [0.0] * n

    def update(self, p_m, quat_xyzw, tracked, *, frame: int, t_meas_mono_ns: int,
               t_meas_wall_ns: int) -> JointEstimate:
        """One frame of body poses (``geometry`` order: (B, 3), (B, 4), (B,)) -> an estimate."""
        q_new, valid, tool_p, tool_r, tool_valid = reconstruct_1(self.geometry, p_m, quat_xyzw,
                                                                 tracked)
        q, dq, has, t_ns = self._q, self._dq, self._has, self._t_ns
        max_gap = self.velocity.max_gap_s
        for j, v in enumerate(valid):
            if not v:
                dq[j] = 0.0
                has[j] = False                  # held; the filter restarts when it returns
                continue
            dt = (t_meas_mono_ns - t_ns[j]) * 1e-9
            if has[j] and 0.0 < dt <= max_gap:
                alpha = 1.0 - math.exp(self._k * dt)
                dq[j] += alpha * ((q_new[j] - q[j]) / dt - dq[j])
            else:
                dq[j] = 0.0
            q[j] = q_new[j]
            t_ns[j] = t_meas_mono_ns
            has[j] = True
        if tool_valid:
            self._tool_p = np.array(tool_p)
            x, y, z, w = quat_xyzw_from_matrix_1(tool_r)
            self._tool_q = np.array([w, x, y, z])
        return JointEstimate(
            frame=frame, t_meas_mono_ns=t_meas_mono_ns, t_meas_wall_ns=t_meas_wall_ns,
            q_rad=np.array(q), dq_rad_s=np.array(dq), valid=np.array(valid, dtype=bool),
            tool_p_m=self._tool_p.copy(), tool_quat_wxyz=self._tool_q.copy(),
            tool_valid=tool_valid)

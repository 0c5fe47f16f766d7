"""The arm's statics at a posture: anchor-distance gradients and Hessians, gravity and its stiffness.

One place for the geometry that the gravity feedforward (nodes/controller/feedforward.py), the
compliance model (nodes/arm/compliance.py) and, through the same anchors and McKibben arrays,
the simulator's tendons share, so the three cannot disagree on where an actuator pulls.

Every point of interest (actuator anchors, link centres of mass, the tool's payload) is fixed in
one link; link -1 is the base. With ``w_j`` the current axis of joint j and ``c_j`` a point on
it, the velocity of a point x on a link that joint j moves, per unit ``q_j`` rate, is
``v_j(x) = w_j x (x - c_j)``, and the second derivative is (j <= k, both moving the point)

    d²x / dq_j dq_k = w_j x v_k(x)

(moving ``q_j`` rotates ``w_k``, ``c_k`` and ``x`` together). For an actuator with anchors a, b,
``d = |b - a|``, ``u = (b - a) / d``, ``r_j = v_j(b) - v_j(a)``:

    dd/dq_j        = u . r_j
    d²d/dq_j dq_k  = (r_j . r_k - (u . r_j)(u . r_k)) / d + u . (d²b - d²a)_jk

Gravity's generalised force is ``tau_g[j] = sum_l m_l g . v_j(x_l)`` (the feedforward balances
it) and its stiffness ``K_g = -d tau_g / dq = -sum_l m_l g . d²x_l/dq dq``: positive for a
hanging arm (a pendulum's restoring stiffness), negative for one standing up.

Units: q [rad], lengths [m], masses [kg], g [m/s²], torques [N m], stiffness [N m/rad].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .description import ArmDescription
from .kinematics import kinematics_of
from .rotations import cross, matrix_from_rpy


@dataclass(frozen=True, eq=False)
class Posture:
    """What the statics need at one configuration q (base frame)."""

    q_rad: np.ndarray
    anchor_distance_m: np.ndarray          # (na,)
    dd_dq_m: np.ndarray                    # (n, na): dd_i/dq_j, a tension F_i makes -F_i dd_i/dq
    tau_grav_nm: np.ndarray                # (n,): gravity's generalised force
    d2d_dq2_m: np.ndarray | None = None    # (n, n, na) when asked for
    K_grav_nm_rad: np.ndarray | None = None  # (n, n) when asked for


class ArmStatics:
    """Anchors and masses of one arm as offsets in their links' frames, and :meth:`posture`.

    Gravity in the base frame is the mount's (``g_base_fixed``) until :meth:`set_base_rotation`
    gives the base's measured orientation (a moving base)."""

    def __init__(self, arm: ArmDescription, *, payload_kg: float | None = None,
                 mount_rpy_rad=None) -> None:
        """``payload_kg``: the tool's mass instead of the arm file's; ``mount_rpy_rad``: the fixed
        mount's orientation instead of the arm file's."""
        self.arm = arm
        self.kin = kinematics_of(arm)
        n = arm.n_joints
        self.g_world = np.array([0.0, 0.0, -arm.spec.gravity_m_s2])
        rpy = arm.spec.mount.rpy_rad if mount_rpy_rad is None else mount_rpy_rad
        self.g_base_fixed = matrix_from_rpy(rpy).T @ self.g_world
        self.g_base = self.g_base_fixed.copy()
        frames0 = np.asarray(arm.link_frames0)
        origins0 = np.vstack([np.zeros(3), frames0[:, :3, 3]])       # row 0: the base
        # frames at q = 0 are base-aligned: a point's offset in its link frame is a difference
        acts = arm.actuators
        self.link_a = np.array([a.link_a for a in acts])
        self.link_b = np.array([a.link_b for a in acts])
        self.off_a = np.array([a.anchor_a_m for a in acts]) - origins0[self.link_a + 1]
        self.off_b = np.array([a.anchor_b_m for a in acts]) - origins0[self.link_b + 1]
        links = [lk for lk in arm.links if lk.mass_kg > 0 and lk.joint >= 0]
        self.m_kg = np.array([lk.mass_kg for lk in links])
        self.m_link = np.array([lk.joint for lk in links])
        self.m_off = np.array([lk.com_m for lk in links]) - origins0[self.m_link + 1]
        tool_mass = arm.spec.tool.mass_kg if payload_kg is None else payload_kg
        if tool_mass > 0:
            self.m_kg = np.append(self.m_kg, tool_mass)
            self.m_link = np.append(self.m_link, n - 1)
            self.m_off = np.vstack([self.m_off, arm.tool_point_m - origins0[n]])
        # joint j moves a point on link l iff j <= l
        jj = np.arange(n)[:, None]
        self.moves_a = jj <= self.link_a[None, :]          # (n, na)
        self.moves_b = jj <= self.link_b[None, :]
        self.moves_m = jj <= self.m_link[None, :]
        # for the Hessian: joint pair (j, k) moves a point iff max(j, k) <= its link
        self._jk_max = np.maximum(jj, jj.T)                # (n, n)
        self._j_le_k = jj <= jj.T                          # (n, n): j <= k
        self._eye3, self._zero3 = np.eye(3)[None], np.zeros((1, 3))   # the base's frame

    def set_base_rotation(self, r_world_base: np.ndarray | None) -> None:
        """The base's orientation (3, 3) in the world, measured; None: back to the mount."""
        if r_world_base is None:
            self.g_base = self.g_base_fixed.copy()
        else:
            self.g_base = np.asarray(r_world_base, dtype=float).T @ self.g_world

    @staticmethod
    def _points(R0: np.ndarray, t0: np.ndarray, link: np.ndarray, off: np.ndarray) -> np.ndarray:
        """Base-frame positions of points given as offsets in their link frames; ``R0``, ``t0``:
        the link frames with the base's in row 0."""
        return t0[link + 1] + np.einsum("kij,kj->ki", R0[link + 1], off)

    def _second(self, w: np.ndarray, v: np.ndarray, link: np.ndarray) -> np.ndarray:
        """(n, n, k, 3) d²x/dq_j dq_k of k points from their velocities v (n, k, 3)."""
        # j <= k: w_j x v_k ; j > k: w_k x v_j  (v already zero where the joint does not move x)
        a = cross(w[:, None, None, :], v[None, :, :, :])             # [j, k] = w_j x v_k
        h = np.where(self._j_le_k[:, :, None, None], a, np.swapaxes(a, 0, 1))
        return h * (self._jk_max[:, :, None] <= link[None, None, :])[..., None]

    def _dd_dq(self, w, c, xa, xb, u) -> np.ndarray:
        """(n, na) u_k . (v_j(b_k) - v_j(a_k)) without the (n, na, 3) velocities: by the triple
        product, u . (w x (x - c)) = w . (x x u) - u . (w x c), so the crosses are per joint and
        per actuator, and two products of (n, 3) by (3, na) make the rest (the feedforward runs
        this on every state)."""
        wc_u = cross(w, c) @ u.T                                       # (n, na): u_k . (w_j x c_j)
        b = w @ cross(xb, u).T - wc_u
        a = w @ cross(xa, u).T - wc_u
        return b * self.moves_b - a * self.moves_a

    def _tau_grav(self, w, c, xm) -> np.ndarray:
        """(n,) sum_l m_l g . (w_j x (x_l - c_j)) over the masses joint j moves, as
        sum_l m_l (x_l - c_j) . (g x w_j)."""
        gw = cross(self.g_base, w)                                     # (n, 3)
        mx = (self.moves_m * self.m_kg) @ xm                           # (n, 3): sum_l m_l x_l
        m = self.moves_m @ self.m_kg                                   # (n,): sum_l m_l
        return np.einsum("ji,ji->j", mx - m[:, None] * c, gw)

    def posture(self, q_rad: np.ndarray, *, second_order: bool = False) -> Posture:
        """The statics at ``q_rad``; ``second_order`` adds the Hessians (for stiffness)."""
        q = np.asarray(q_rad, dtype=float)
        G = self.kin.links(q)
        R, t = G[:, :3, :3], G[:, :3, 3]
        w = np.einsum("nij,nj->ni", R, self.kin.omega)          # current joint axes
        c = t                                                   # link frame origin = axis point
        R0, t0 = np.concatenate([self._eye3, R]), np.concatenate([self._zero3, t])
        xa = self._points(R0, t0, self.link_a, self.off_a)
        xb = self._points(R0, t0, self.link_b, self.off_b)
        xm = self._points(R0, t0, self.m_link, self.m_off)
        d_vec = xb - xa
        d = np.linalg.norm(d_vec, axis=1)
        u = d_vec / d[:, None]
        dd_dq, tau_g = self._dd_dq(w, c, xa, xb, u), self._tau_grav(w, c, xm)
        if not second_order:
            return Posture(q, d, dd_dq, tau_g)
        # the Hessians need the points' velocities themselves, (n, k, 3)
        va = cross(w[:, None, :], xa[None, :, :] - c[:, None, :]) * self.moves_a[..., None]
        vb = cross(w[:, None, :], xb[None, :, :] - c[:, None, :]) * self.moves_b[..., None]
        vm = cross(w[:, None, :], xm[None, :, :] - c[:, None, :]) * self.moves_m[..., None]
        r = vb - va                                              # (n, na, 3)
        h = self._second(w, vb, self.link_b) - self._second(w, va, self.link_a)   # (n, n, na, 3)
        rr = np.einsum("jai,kai->jka", r, r)
        d2d = (rr - dd_dq[:, None, :] * dd_dq[None, :, :]) / d + np.einsum("jkai,ai->jka", h, u)
        hm = self._second(w, vm, self.m_link)                    # (n, n, nm, 3)
        K_g = -np.einsum("jkmi,i,m->jk", hm, self.g_base, self.m_kg)
        return Posture(q, d, dd_dq, tau_g, d2d, 0.5 * (K_g + K_g.T))


def balance_delta_kpa(MC_nm_kpa: np.ndarray, tau_grav_nm: np.ndarray, pairs: np.ndarray,
                      p_antg_kpa) -> np.ndarray:
    """The pair differential delta (n,) [kPa] that holds a posture against gravity with
    co-contraction ``p_antg_kpa``: ``M C (P p_antg + S delta) = -tau_g`` (act0 = p_antg + delta,
    act1 = p_antg - delta), from the torque per kPa ``MC_nm_kpa`` (n, na) and gravity's
    generalised force. Least squares where the pairs cannot span the torques (a singular M C S).
    The gravity feedforward's output is this over k_p; the compliance model's pressures are it."""
    a = np.asarray(p_antg_kpa, dtype=float)
    p0 = np.zeros(MC_nm_kpa.shape[1])
    p0[pairs[:, 0]] = a
    p0[pairs[:, 1]] = a
    A = MC_nm_kpa[:, pairs[:, 0]] - MC_nm_kpa[:, pairs[:, 1]]
    b = -tau_grav_nm - MC_nm_kpa @ p0
    try:
        return np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, b, rcond=None)[0]

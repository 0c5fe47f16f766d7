"""Gaits: a cycle of bend keyframes turned into the 24 VEMA setpoints, open loop.

A keyframe bends each U-joint by ``pitch_u`` (+: the chain ahead rises) and ``yaw_u`` (+: it
turns left), controller outputs in [-1, 1], and co-contracts each segment at ``p_antg_kpa``.
A U-joint's two hinges (axes ``a0``, ``a1``, horizontal in the base frame) share a bend as a
rotation vector: hinge j gets ``u_j = (pitch * -y_b + yaw * x_b) . a_j`` -- the base frame's
x is world up on the floor (the yaw axis), y is across the spine (the pitch axis, and a
rotation about +y tips the chain ahead down). The diagonal hinges of the lower U-joints thus
share a pitch at 1/sqrt(2) each. Between keyframes the outputs and the co-contraction are
interpolated linearly (the pressure ramps); the cycle wraps from the last keyframe to the
first. Pressures come from the controller's own mapping (the paper's eq. 1), clipped to the
arm's [p_min, p_max]; the bridge clamps them again, as it does every command.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..arm.description import ArmDescription
from ..arm.inchworm import GaitSpec
from ..controller.mapping import actuator_pressures_kpa


def bend_matrix(arm: ArmDescription) -> np.ndarray:
    """(n_joints, 2): hinge j's output per unit (pitch, yaw) of its U-joint (j // 2)."""
    axes = np.array([jt.axis for jt in arm.joints])
    return np.stack([-axes[:, 1], axes[:, 0]], axis=1)


@dataclass(frozen=True)
class Frame:
    at: float                       # fraction of the cycle
    u: np.ndarray                   # (n_joints,) controller outputs
    p_antg_kpa: np.ndarray          # (n_joints,)


def frames(arm: ArmDescription, gait: GaitSpec, *, mirror: bool = False) -> list[Frame]:
    """The gait's keyframes as hinge outputs; ``mirror`` negates the yaw (left <-> right)."""
    B = bend_matrix(arm)
    n_u = 2 * arm.n_segments
    seg = np.array([jt.segment for jt in arm.joints])
    base_antg = np.array([jt.p_antg_kpa for jt in arm.joints])
    out = []
    for k in gait.keyframes:
        pitch = np.asarray(k.pitch_u or (0.0,) * n_u, dtype=float)
        yaw = np.asarray(k.yaw_u or (0.0,) * n_u, dtype=float) * (-1.0 if mirror else 1.0)
        ujoint = np.arange(arm.n_joints) // 2
        u = np.clip(B[:, 0] * pitch[ujoint] + B[:, 1] * yaw[ujoint], -1.0, 1.0)
        antg = np.asarray(k.p_antg_kpa, dtype=float)[seg] if k.p_antg_kpa else base_antg
        out.append(Frame(k.at, u, antg))
    return out


class Gait:
    """Setpoints [kPa] of ``arm``'s 24 actuators at any time of a cyclic gait."""

    def __init__(self, arm: ArmDescription, gait: GaitSpec, period_s: float, *, mirror: bool = False) -> None:
        if not period_s > 0.0:
            raise ValueError(f"a gait's period must be > 0 s, got {period_s}")
        self.arm = arm
        self.period_s = float(period_s)
        self.frames = frames(arm, gait, mirror=mirror)
        self._at = np.array([f.at for f in self.frames] + [1.0])
        self._u = np.stack([f.u for f in self.frames] + [self.frames[0].u])
        self._antg = np.stack([f.p_antg_kpa for f in self.frames] + [self.frames[0].p_antg_kpa])
        a = arm.spec.actuation
        self._pairs = np.array([[jt.act0, jt.act1] for jt in arm.joints])
        self._p_min = np.full(arm.n_actuators, a.p_min_kpa)
        self._p_max = np.full(arm.n_actuators, a.p_max_kpa)

    def outputs(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(u, p_antg_kpa) per hinge at ``t_s`` into the gait (cyclic)."""
        phase = (t_s / self.period_s) % 1.0
        i = int(np.searchsorted(self._at, phase, side="right")) - 1
        i = min(max(i, 0), len(self.frames) - 1)
        span = self._at[i + 1] - self._at[i]
        w = 0.0 if span <= 0.0 else (phase - self._at[i]) / span
        return ((1.0 - w) * self._u[i] + w * self._u[i + 1],
                (1.0 - w) * self._antg[i] + w * self._antg[i + 1])

    def setpoints_kpa(self, t_s: float) -> np.ndarray:
        return self.pressures_kpa(*self.outputs(t_s))

    def pressures_kpa(self, u: np.ndarray, p_antg_kpa: np.ndarray) -> np.ndarray:
        """The 24 setpoints [kPa] for hinge outputs ``u`` at co-contraction ``p_antg_kpa``."""
        return actuator_pressures_kpa(u, self._pairs, self.arm.n_actuators, p_antg_kpa,
                                      self.arm.spec.actuation.k_p_kpa, self._p_min, self._p_max)

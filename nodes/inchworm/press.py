"""Pressing a switch after the crawl: the rig's press gait with the head steered under the lever.

The approach (navigate.py) ends with the head within a few centimetres of the lever, but a
stride leaves the head up to 60 mm to one side and the lever is 8 mm wide. And after a walk
the body is bent with its legs set, so raising the first segment swings the head across as it
rises (docs/inchworm.md: 120 mm in one bench run), which an open-loop press cannot know about.

So the press closes the loop on the head's position across the heading the press started
with, the way mocap gives it: the press gait's outputs (the rear segments co-contracted, the
first segment raised by its pitch ramp) plus a yaw on the first segment's two U-joints,

    yaw_u = k_p * e_lat + k_i * integral(e_lat dt),    clipped to +/- yaw_u_max

with ``e_lat`` the lever's offset to the head's left [m] (positive turns the head left). The
integral takes up the bent body's steady pull; the proportional term the swing while rising.
The gait keeps its own timing: ``aim_s`` of aiming before its clock starts, so the head is
under the lever before it rises.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..arm.description import ArmDescription
from .gait import Gait, bend_matrix


@dataclass(frozen=True)
class PressParams:
    """The closed-loop press: yaw gains [output per m, per m s], how long to aim before the
    gait's clock starts [s], the yaw's limit and the U-joints that steer (the first segment's)."""

    # through the real nodes (mocap, estimator, mission, controller, bus: ~50 ms) 8 and 20
    # made the head hunt +-20 mm on the spikes' stick-slip; 2 and 8 settle it in ~0.5 s
    k_p_per_m: float = 2.0
    k_i_per_m_s: float = 8.0
    yaw_u_max: float = 1.0
    aim_s: float = 1.0
    steer_ujoints: tuple[int, ...] = (4, 5)


def lateral_error_m(head_xy: np.ndarray, heading_rad: float, lever_xy: np.ndarray) -> float:
    """The lever's offset to the head's left [m], across ``heading_rad``."""
    d = np.asarray(lever_xy, dtype=float) - np.asarray(head_xy, dtype=float)
    return float(-math.sin(heading_rad) * d[0] + math.cos(heading_rad) * d[1])


class SteeredPress:
    """The press gait's setpoints [kPa] plus the closed-loop yaw; ``update`` once per tick."""

    def __init__(self, arm: ArmDescription, gait: Gait, p: PressParams = PressParams()) -> None:
        n_u = 2 * arm.n_segments
        bad = [j for j in p.steer_ujoints if not 0 <= j < n_u]
        if bad:
            raise ValueError(f"press: steer_ujoints {bad} are not U-joints of this arm (0..{n_u - 1})")
        self.arm, self.gait, self.p = arm, gait, p
        ujoint = np.arange(arm.n_joints) // 2
        # hinge outputs per unit of yaw on the steering U-joints
        self._yaw_dir = bend_matrix(arm)[:, 1] * np.isin(ujoint, p.steer_ujoints)
        self.integral_m_s = 0.0
        self.yaw_u = 0.0
        # the gait holds its last keyframe (a press does not cycle back down)
        self._t_last_s = gait.frames[-1].at * gait.period_s

    def update(self, t_s: float, e_lat_m: float, dt_s: float) -> np.ndarray:
        """Setpoints at ``t_s`` since the press began, the lever ``e_lat_m`` to the head's left
        now (NaN: no fresh head pose -- the yaw holds where it is)."""
        p = self.p
        if math.isfinite(e_lat_m):
            raw = p.k_p_per_m * e_lat_m + p.k_i_per_m_s * (self.integral_m_s + e_lat_m * dt_s)
            if abs(raw) < p.yaw_u_max:          # no wind-up while the yaw is at its limit
                self.integral_m_s += e_lat_m * dt_s
            self.yaw_u = float(np.clip(raw, -p.yaw_u_max, p.yaw_u_max))
        u, antg = self.gait.outputs(min(max(t_s - p.aim_s, 0.0), self._t_last_s))
        return self.gait.pressures_kpa(np.clip(u + self.yaw_u * self._yaw_dir, -1.0, 1.0), antg)

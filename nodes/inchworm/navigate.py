"""Crawling up to a point on the floor and aiming the head at it: pure functions.

The inchworm moves a gait cycle at a time, open loop within the cycle; between cycles it looks
where its head is (motion capture in the lab: ``state/base`` from the estimator plus the tool
point, or the simulator's truth in the bench) and chooses the next cycle:

- ``left`` / ``right`` (the turning gait, mirrored) while the goal's bearing from the head is
  off by more than ``bearing_tol_rad`` and the head would miss it sideways;
- ``forward`` (the long stride) while the goal is farther than ``crawl_within_m`` ahead, then
  ``crawl`` (a third of the stride) for the last part;
- ``arrived`` once the head is within ``along_tol_m`` of the goal along its heading and within
  ``lateral_tol_m`` across it; ``missed`` (within along, not across) and ``overshot`` (past it)
  end the approach without arriving.

What the stride leaves across the heading is for the press to aim: :func:`aim_yaw_u` turns a
lateral error into the yaw of the first segment's top U-joint, from a gain measured on the rig
(metres of head travel per unit of yaw output).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..arm.inchworm import GaitSpec


@dataclass(frozen=True)
class ApproachParams:
    along_tol_m: float = 0.012
    lateral_tol_m: float = 0.03
    bearing_tol_rad: float = math.radians(4.0)
    crawl_within_m: float = 0.2
    max_cycles: int = 30


def head_error(head_xy: np.ndarray, heading_rad: float, goal_xy: np.ndarray) -> tuple[float, float]:
    """(along, lateral) [m]: the goal from the head, along its heading and to its left."""
    d = np.asarray(goal_xy, dtype=float) - np.asarray(head_xy, dtype=float)
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return float(c * d[0] + s * d[1]), float(-s * d[0] + c * d[1])


def approach_move(head_xy: np.ndarray, heading_rad: float, goal_xy: np.ndarray,
                  p: ApproachParams = ApproachParams()) -> str:
    """The next cycle: "left", "right", "forward", "crawl", or the end: "arrived", "missed",
    "overshot"."""
    along, lateral = head_error(head_xy, heading_rad, goal_xy)
    if along < -p.along_tol_m:
        return "overshot"
    if along <= p.along_tol_m:
        return "arrived" if abs(lateral) <= p.lateral_tol_m else "missed"
    bearing = math.atan2(lateral, along)
    if abs(bearing) > p.bearing_tol_rad and abs(lateral) > 0.5 * p.lateral_tol_m:
        return "left" if bearing > 0 else "right"
    return "forward" if along > p.crawl_within_m else "crawl"


def aim_yaw_u(lateral_m: float, m_per_u: float, u_max: float = 1.0) -> float:
    """The yaw output that swings the head ``lateral_m`` to its left (``m_per_u``: measured)."""
    if not m_per_u > 0.0:
        raise ValueError(f"the aim's gain must be > 0 m per unit, got {m_per_u}")
    return float(np.clip(lateral_m / m_per_u, -u_max, u_max))


def aimed(gait: GaitSpec, yaw_u: float, ujoint: int, n_u: int) -> GaitSpec:
    """``gait`` with U-joint ``ujoint`` (of ``n_u``) yawed by ``yaw_u`` in every keyframe after
    the first (the press: the head swings across as it rises, and back at the cycle's end)."""
    ks = list(gait.keyframes)
    out = [ks[0]]
    for k in ks[1:]:
        yaw = list(k.yaw_u or (0.0,) * n_u)
        yaw[ujoint] = yaw_u
        out.append(replace(k, yaw_u=tuple(yaw)))
    return replace(gait, keyframes=tuple(out), description=f"{gait.description} (aimed {yaw_u:+.2f})")

"""The hand-held wand, as the Motive emulator streams it: a rigid body moved along a path.

A person holding the lab's wand (body 1007) moves it about in front of the arm. Here the path is a
pure function of time, in the arm's base frame, centred on where the tool is when the simulator
starts plus ``center_offset_m`` (so a default path lies inside the reach):

- ``circle``: radius ``radius_m`` in the base's horizontal plane, ``period_s`` per turn;
- ``figure8``: a Lissajous figure eight (x at the period, y at twice it), the same radius;
- ``hold``: still at the centre.

The wand holds the path's first point for ``start_s`` (the operator getting ready), then moves.
Its orientation is the base's. Losing it is a fault of the simulator (``wand_lost``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..config import non_negative, positive


@dataclass(frozen=True)
class WandParams:
    """``[nodes.sim.params.wand]``: the path; ``enabled = false`` streams no wand."""

    enabled: bool = True
    shape: Literal["circle", "figure8", "hold"] = "circle"
    center_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.05)
    radius_m: float = field(default=0.08, metadata={"check": positive})
    period_s: float = field(default=8.0, metadata={"check": positive})
    start_s: float = field(default=2.0, metadata={"check": non_negative})


def wand_offset_m(p: WandParams, t_s: float) -> np.ndarray:
    """The wand's position relative to the path's centre [m, base frame] at ``t_s`` since start."""
    tau = max(0.0, t_s - p.start_s)
    w = 2.0 * math.pi / p.period_s
    r = p.radius_m
    if p.shape == "circle":
        # starts at (r, 0, 0) and goes counter-clockwise seen from above
        return np.array([r * math.cos(w * tau), r * math.sin(w * tau), 0.0])
    if p.shape == "figure8":
        return np.array([r * math.sin(w * tau), 0.5 * r * math.sin(2.0 * w * tau), 0.0])
    return np.zeros(3)


def wand_speed_max_m_s(p: WandParams) -> float:
    """The path's largest speed [m/s] (what a follower must keep up with)."""
    w = 2.0 * math.pi / p.period_s
    if p.shape == "circle":
        return p.radius_m * w
    if p.shape == "figure8":
        return p.radius_m * w * math.sqrt(2.0)    # at the crossing: (r w, r w)
    return 0.0


def wand_pose_world(p: WandParams, t_s: float, base_world: np.ndarray, center_base_m: np.ndarray
                    ) -> np.ndarray:
    """The wand's world pose (4x4) at ``t_s``: the base's orientation, at the path point."""
    g = np.array(base_world, dtype=float, copy=True)
    g[:3, 3] = base_world[:3, :3] @ (center_base_m + wand_offset_m(p, t_s)) + base_world[:3, 3]
    return g

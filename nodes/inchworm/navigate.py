"""Crawling up to a point on the floor and aiming the head at it: pure functions.

The inchworm moves a gait cycle at a time, open loop within the cycle; between cycles it looks
where its head is (motion capture in the lab: ``state/base`` from the estimator plus the tool
point, or the simulator's truth in the bench) and chooses the next cycle:

- ``left`` / ``right`` (the turning gait, mirrored) while the goal's bearing from the head is
  off by more than ``bearing_tol_rad`` and the head would miss it sideways, unless the goal
  is within ``no_turn_within_m`` ahead (a turning cycle advances too: it would overshoot);
- ``forward`` (the long stride) while the goal is farther than ``crawl_within_m`` ahead, then
  ``crawl`` (a third of the stride) for the last part;
- ``arrived`` once the head is within ``along_tol_m`` of the goal along its heading and within
  ``lateral_tol_m`` across it; ``missed`` (within along, not across) and ``overshot`` (past it)
  end the approach without arriving.

The strides are coarse (docs/inchworm.md: the long stride ends with the head up to 60 mm to
one side, the crawl drifts 13 mm a cycle to the left), so the tolerances are wide; what is left
is for the steered press to take up (press.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ApproachParams:
    """The approach's tolerances [m, rad] (an ``approach`` step's fields, in mm and deg) and
    the most cycles it may take."""

    along_tol_m: float = 0.012
    lateral_tol_m: float = 0.03
    bearing_tol_rad: float = math.radians(4.0)
    crawl_within_m: float = 0.2
    max_cycles: int = 30
    # no turning this close: a turning cycle also advances ~80 mm (docs/inchworm.md), so a turn
    # decided inside that overshoots the goal; crawl on and leave the side to the press
    no_turn_within_m: float = 0.0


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
    off = abs(bearing) > p.bearing_tol_rad and abs(lateral) > 0.5 * p.lateral_tol_m
    if off and along > p.no_turn_within_m:
        return "left" if bearing > 0 else "right"
    return "forward" if along > p.crawl_within_m else "crawl"

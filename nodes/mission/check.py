"""Reachability of a mission's targets, checked with the IK solver before anything moves."""

from __future__ import annotations

import numpy as np

from ..config import resolve
from ..ik.solver import Solver
from . import paths
from .mission import (
    Excite,
    FollowWand,
    Mission,
    MissionError,
    MoveTo,
    Pressures,
    SetStiffness,
    StepResponse,
    Trace,
    WaypointTour,
)


def step_points(mission: Mission, home_m: np.ndarray) -> list[tuple[int, str, np.ndarray]]:
    """(step number, field, points (k, 3)) of every position the mission will command."""
    out: list[tuple[int, str, np.ndarray]] = []
    for i, s in enumerate(mission.steps, start=1):
        if isinstance(s, MoveTo | StepResponse):
            fld = "p_m" if s.p_m is not None else "offset_m"
            out.append((i, fld, s.target.resolve(home_m)[None, :]))
        elif isinstance(s, Trace):
            c = s.center.resolve(home_m)
            if s.shape == "circle":
                pts = paths.circle(c, s.radius_m, n=72)
            elif s.shape == "star":
                pts = paths.star(c, s.r_outer_m, s.r_inner_m, tip_dz_m=s.tip_dz_m,
                                 inner_dz_m=s.inner_dz_m, samples_per_edge=8)
            else:
                pts = paths.polyline_csv(resolve(mission.file, s.csv))
                if s.center_offset_m is not None:
                    pts = pts + (c - pts[0])
            out.append((i, "shape" if s.shape != "polyline" else "csv", pts))
        elif isinstance(s, FollowWand):
            out.append((i, "center_offset_m", (home_m + np.array(s.center_offset_m))[None, :]))
        elif isinstance(s, WaypointTour):
            if s.waypoints_m:
                out.append((i, "waypoints_m", np.array(s.waypoints_m, dtype=float)))
            else:
                out.append((i, "waypoint_offsets_m", home_m + np.array(s.waypoint_offsets_m)))
    return out


def check_reachable(mission: Mission, solver: Solver, home_m: np.ndarray,
                    tolerance_m: float = 1e-3) -> None:
    """Raise :class:`MissionError` naming the first step and field with a point out of reach."""
    for step, fld, pts in step_points(mission, np.asarray(home_m, dtype=float)):
        q = None
        for k, p in enumerate(pts):
            r = solver.solve(p, q)
            if r.err_m > tolerance_m:
                where = f" (point {k + 1} of {len(pts)})" if len(pts) > 1 else ""
                raise MissionError(mission.file, step, fld,
                                   f"target {np.round(p, 4).tolist()} m{where} is out of reach: "
                                   f"the nearest reachable point is {r.err_m * 1e3:.1f} mm away")
            q = r.q


def check_window(mission: Mission, arm) -> None:
    """Raise :class:`MissionError` naming the first step whose pressures leave the arm's window:
    a ``pressures`` setpoint outside an actuator's [p_min, p_max], a ``set_stiffness``
    co-contraction outside its joint's pair window. The controller and the bridge would clamp
    them; a file asking for them is wrong, so it is refused before anything moves."""
    lo_a, hi_a = np.asarray(arm.p_min_kpa), np.asarray(arm.p_max_kpa)
    pairs = arm.pairs
    lo_j = np.maximum(lo_a[pairs[:, 0]], lo_a[pairs[:, 1]])
    hi_j = np.minimum(hi_a[pairs[:, 0]], hi_a[pairs[:, 1]])
    for i, s in enumerate(mission.steps, start=1):
        if isinstance(s, Excite):
            lo, hi = float(np.max(lo_a)), float(np.min(hi_a))
            a, b = s.p_center_kpa - s.amplitude_kpa, s.p_center_kpa + s.amplitude_kpa
            if a < lo - 1e-9 or b > hi + 1e-9:
                raise MissionError(mission.file, i, "amplitude_kpa",
                                   f"p_center_kpa +- amplitude_kpa spans [{a:g}, {b:g}] kPa, outside the "
                                   f"window every actuator shares, [{lo:g}, {hi:g}] kPa")
            continue
        if isinstance(s, Pressures):
            v, lo, hi, fld, what = s.p_kpa, lo_a, hi_a, "p_kpa", "actuator"
        elif isinstance(s, SetStiffness):
            v, lo, hi, fld, what = s.p_antg_kpa, lo_j, hi_j, "p_antg_kpa", "joint"
        else:
            continue
        p = np.broadcast_to(np.asarray(v, dtype=float), lo.shape)
        bad = np.flatnonzero((p < lo - 1e-9) | (p > hi + 1e-9))
        if bad.size:
            k = int(bad[0])
            raise MissionError(mission.file, i, fld, f"{p[k]:g} kPa for {what} {k} is outside its window "
                               f"[{lo[k]:g}, {hi[k]:g}] kPa (the arm file's p_min_kpa / p_max_kpa)")

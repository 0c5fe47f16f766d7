"""The mission runner as a pure state machine: clock and tool measurements in, targets out.

``tick(t_s)`` returns what to command now (a tool target, a stiffness, a gripper angle);
``observe(t_meas_s, p_tool_m)`` feeds measurements, from which each step computes its metrics
(the paper's definitions: error = distance between the target and the measured tool at the
same timestamp; 5 % settling time; steady-state RMS error). Pauses freeze the mission clock.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import resolve
from . import paths
from .mission import (
    Approach,
    Excite,
    FollowWand,
    GaitStep,
    Gripper,
    Joints,
    Mission,
    MoveTo,
    Press,
    Pressures,
    SetCompliance,
    SetStiffness,
    Step,
    StepResponse,
    Trace,
    Turn,
    Wait,
    WaitFor,
    WaypointTour,
)


@dataclass
class Outputs:
    tool_target_m: np.ndarray | None = None
    stiffness_kpa: np.ndarray | None = None
    gripper_deg: float | None = None
    # a step driving the controller directly (cmd/drive): "joints" with drive_q_rad, or
    # "pressures" with drive_p_kpa; None: the IK's references as usual
    drive: str | None = None
    drive_q_rad: np.ndarray | None = None
    drive_p_kpa: np.ndarray | None = None


@dataclass
class StepRecord:
    """Measurements of one running step."""

    t: list[float] = field(default_factory=list)
    err_m: list[float] = field(default_factory=list)
    p_m: list[np.ndarray] = field(default_factory=list)
    target_m: list[np.ndarray] = field(default_factory=list)


class _Exec:
    """One step's behaviour. Times are mission time [s] (pauses excluded)."""

    kind = ""

    def __init__(self, step: Step, runner: MissionRunner) -> None:
        self.step = step
        self.r = runner
        self.t0 = 0.0
        self.rec = StepRecord()
        self.done = False
        self.failed = ""

    def begin(self, t: float) -> Outputs:
        self.t0 = t
        return Outputs()

    def target_at(self, t: float) -> np.ndarray | None:
        return self.r.last_target

    def observe(self, t: float, p: np.ndarray) -> None:
        tgt = self.target_at(t)
        if tgt is None:
            return
        self.rec.t.append(t - self.t0)
        self.rec.err_m.append(float(np.linalg.norm(p - tgt)))
        self.rec.p_m.append(p.copy())
        self.rec.target_m.append(tgt.copy())

    def tick(self, t: float) -> None:
        pass

    def wrap_up(self, t: float) -> None:
        """Wind-down: end as soon as this step can end cleanly. Bounded steps (move_to,
        step_response, gripper) run to their end; unbounded ones override this."""

    def nominal_s(self) -> float:
        return 0.0

    def metrics(self) -> dict[str, Any]:
        return {}


class _MoveTo(_Exec):
    kind = "move_to"
    step: MoveTo

    def begin(self, t: float) -> Outputs:
        super().begin(t)
        self.goal = self.step.target.resolve(self.r.home_m)
        self.inside_since: float | None = None
        self.r.last_target = self.goal
        return Outputs(tool_target_m=self.goal)

    def target_at(self, t: float) -> np.ndarray:
        return self.goal

    def observe(self, t: float, p: np.ndarray) -> None:
        super().observe(t, p)
        if self.rec.err_m[-1] * 1e3 <= self.step.tolerance_mm:
            if self.inside_since is None:
                self.inside_since = t
        else:
            self.inside_since = None

    def tick(self, t: float) -> None:
        if self.inside_since is not None and t - self.inside_since >= self.step.settle_s:
            self.done = True
        elif t - self.t0 >= self.step.timeout_s:
            self.done = True
            if self.step.on_timeout == "fail":
                self.failed = (f"move_to did not come within {self.step.tolerance_mm} mm in "
                               f"{self.step.timeout_s} s")

    def nominal_s(self) -> float:
        return 3.0 + self.step.settle_s

    def metrics(self) -> dict[str, Any]:
        e = np.array(self.rec.err_m)
        return {"final_mm": float(e[-1] * 1e3) if e.size else None,
                "reached": self.inside_since is not None}


class _StepResponse(_Exec):
    kind = "step_response"
    step: StepResponse

    def begin(self, t: float) -> Outputs:
        super().begin(t)
        self.goal = self.step.target.resolve(self.r.home_m)
        self.start_p = self.r.last_p if self.r.last_p is not None else self.r.home_m
        self.r.last_target = self.goal
        return Outputs(tool_target_m=self.goal)

    def target_at(self, t: float) -> np.ndarray:
        return self.goal

    def tick(self, t: float) -> None:
        if t - self.t0 >= self.step.duration_s:
            self.done = True

    def nominal_s(self) -> float:
        return self.step.duration_s

    def metrics(self) -> dict[str, Any]:
        return step_metrics(np.array(self.rec.t), np.array(self.rec.err_m),
                            float(np.linalg.norm(self.goal - self.start_p)),
                            self.step.settle_band, self.step.steady_window_s)


def step_metrics(t: np.ndarray, err_m: np.ndarray, distance_m: float, band: float,
                 window_s: float) -> dict[str, Any]:
    """5 % settling time (last time the error was outside band x step distance) and the RMS
    error over the final ``window_s`` [mm]."""
    if t.size == 0:
        return {"settle_s": None, "steady_mm": None, "distance_mm": distance_m * 1e3}
    outside = np.flatnonzero(err_m > band * max(distance_m, 1e-9))
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] == t.size - 1:
        settle = None          # never settled
    else:
        settle = float(t[outside[-1] + 1])
    last = t >= t[-1] - window_s
    return {"settle_s": settle, "steady_mm": float(np.sqrt(np.mean(err_m[last] ** 2)) * 1e3),
            "distance_mm": distance_m * 1e3, "final_mm": float(err_m[-1] * 1e3)}


class _Trace(_Exec):
    kind = "trace"
    step: Trace

    def begin(self, t: float) -> Outputs:
        super().begin(t)
        s = self.step
        c = s.center.resolve(self.r.home_m)
        if s.shape == "circle":
            self.path = paths.circle(c, s.radius_m)
        elif s.shape == "star":
            self.path = paths.star(c, s.r_outer_m, s.r_inner_m, tip_dz_m=s.tip_dz_m,
                                   inner_dz_m=s.inner_dz_m)
        else:
            pts = paths.polyline_csv(resolve(self.r.mission.file, s.csv))
            self.path = pts + (c - pts[0] if s.center_offset_m is not None else 0.0)
        self.speed = s.speed_mm_s / 1e3
        self.period = paths.length_m(self.path) / self.speed
        self.phase = "approach"
        self.t_trace = 0.0
        self.inside_since: float | None = None
        self.r.last_target = self.path[0]
        return Outputs(tool_target_m=self.path[0])

    def target_at(self, t: float) -> np.ndarray:
        if self.phase == "approach":
            return self.path[0]
        dt = t - self.t_trace
        loops = self.step.loops
        if dt >= loops * self.period:
            return self.path[-1]
        return paths.at_time(self.path, self.speed, dt % self.period)

    def observe(self, t: float, p: np.ndarray) -> None:
        if self.phase == "approach":
            err = float(np.linalg.norm(p - self.path[0]))
            if err * 1e3 <= self.step.approach_tolerance_mm:
                self.inside_since = self.inside_since if self.inside_since is not None else t
            else:
                self.inside_since = None
            return
        super().observe(t, p)

    def tick(self, t: float) -> None:
        if self.phase == "approach":
            ready = self.inside_since is not None and t - self.inside_since >= 0.5
            if ready or t - self.t0 >= self.step.approach_timeout_s:
                self.phase = "trace"
                self.t_trace = t
                self.approached = ready
        elif t - self.t_trace >= self.step.loops * self.period:
            self.done = True
        self.r.last_target = self.target_at(t)

    def wrap_up(self, t: float) -> None:
        self.done = True                  # leave the path where the tool is: the stow move follows

    def nominal_s(self) -> float:
        path_len = 1.0
        if hasattr(self, "period"):
            return 2.0 + self.step.loops * self.period
        return 2.0 + self.step.loops * path_len / (self.step.speed_mm_s / 1e3)

    def metrics(self) -> dict[str, Any]:
        e = np.array(self.rec.err_m)
        return {"shape": self.step.shape, "speed_mm_s": self.step.speed_mm_s,
                "length_mm": paths.length_m(self.path) * 1e3, "loops": self.step.loops,
                "approached": getattr(self, "approached", False),
                "mean_mm": float(e.mean() * 1e3) if e.size else None,
                "max_mm": float(e.max() * 1e3) if e.size else None,
                "rms_mm": float(np.sqrt(np.mean(e ** 2)) * 1e3) if e.size else None}


class _Tour(_Exec):
    kind = "waypoint_tour"
    step: WaypointTour

    def begin(self, t: float) -> Outputs:
        super().begin(t)
        s = self.step
        if s.waypoints_m:
            self.points = np.array(s.waypoints_m, dtype=float)
        else:
            self.points = self.r.home_m + np.array(s.waypoint_offsets_m, dtype=float)
        self.index = 0
        self.reached = 0
        self.visited = 0
        self.best = math.inf
        self.r.last_target = self.points[0]
        return Outputs(tool_target_m=self.points[0])

    def target_at(self, t: float) -> np.ndarray:
        return self.points[self.index % len(self.points)]

    def observe(self, t: float, p: np.ndarray) -> None:
        super().observe(t, p)
        self.best = min(self.best, self.rec.err_m[-1])

    def tick(self, t: float) -> None:
        k = int((t - self.t0) // self.step.interval_s)
        if k != self.index:
            self.visited += 1
            self.reached += self.best * 1e3 <= self.step.tolerance_mm
            self.best = math.inf
            self.index = k
        if self.index >= min(self.step.loops * len(self.points), self.last_index):
            self.done = True
        self.r.last_target = self.target_at(t)

    last_index = math.inf                 # wind-down: the tour ends when this waypoint is due

    def wrap_up(self, t: float) -> None:
        self.last_index = self.index + 1  # finish the waypoint in progress

    def nominal_s(self) -> float:
        return self.step.interval_s * self.step.loops * max(
            1, len(self.step.waypoints_m or self.step.waypoint_offsets_m))

    def metrics(self) -> dict[str, Any]:
        return {"waypoints_visited": self.visited, "waypoints_reached": int(self.reached),
                "tolerance_mm": self.step.tolerance_mm}


class _SetStiffness(_Exec):
    kind = "set_stiffness"
    step: SetStiffness

    def begin(self, t: float) -> Outputs:
        super().begin(t)
        v = self.step.p_antg_kpa
        p = np.full(self.r.n_joints, v) if isinstance(v, float) else np.array(v, dtype=float)
        self.done = True
        self.r.stiffness = p
        return Outputs(stiffness_kpa=p)


class _SetCompliance(_Exec):
    """Plan the co-contraction at the measured posture, send it, let it settle."""

    kind = "set_compliance"
    step: SetCompliance

    def begin(self, t: float) -> Outputs:
        super().begin(t)
        self.plan = None
        self.ms = 0.0
        self.short = ""
        s, r = self.step, self.r
        if r.planner is None:
            self.failed = "set_compliance needs the compliance planner (the mission node's)"
            self.done = True
            return Outputs()
        q = r.posture()
        if q is None:
            self.failed = "set_compliance needs the measured posture (state/joints): none yet"
            self.done = True
            return Outputs()
        frame = r.mission.frame if s.frame == "mission" else s.frame
        try:
            d = (None if s.direction is None
                 else r.direction_to_base(np.asarray(s.direction, dtype=float), frame))
            t0 = _time.perf_counter()
            self.plan = r.planner(q, s.goal(d), s.p_antg0_kpa or None, s.p_antg_min_kpa)
            self.ms = (_time.perf_counter() - t0) * 1e3
        except (ValueError, np.linalg.LinAlgError) as e:
            self.failed = f"set_compliance: {e}"
            self.done = True
            return Outputs()
        pl = self.plan
        if s.compliance_m_n is None and pl.ratio_achieved < 0.97 * s.ratio:
            self.short = f"the plan reaches a ratio of {pl.ratio_achieved:.2f} of the {s.ratio:.2f} asked"
            if s.require:
                self.failed = self.short
                self.done = True
                return Outputs()
        r.stiffness = pl.p_antg_kpa.copy()
        return Outputs(stiffness_kpa=r.stiffness)

    def tick(self, t: float) -> None:
        if t - self.t0 >= self.step.settle_s:
            self.done = True

    def nominal_s(self) -> float:
        return self.step.settle_s

    def metrics(self) -> dict[str, Any]:
        pl = self.plan
        if pl is None:
            return {}
        out = {"plan_ms": round(self.ms, 2), "p_antg_kpa": [round(float(x), 1) for x in pl.p_antg_kpa],
               "feasible": pl.feasible, "iterations": pl.iterations,
               "compliance_mm_n": [[round(float(x) * 1e3, 3) for x in row] for row in pl.Cx_m_n]}
        if self.step.compliance_m_n is None:
            out.update(ratio_asked=self.step.ratio, ratio_achieved=round(pl.ratio_achieved, 3))
            if self.short:
                out["short"] = self.short
        else:
            out["target_err_frac"] = round(pl.target_err_frac, 4)
        return out


class _Stow(_MoveTo):
    """The wind-down's last move: to the profile's stow pose, then the mission ends."""

    kind = "stow"

    def metrics(self) -> dict[str, Any]:
        return {**super().metrics(), "reason": self.r.wind_down_reason}


class _Gripper(_Exec):
    kind = "gripper"
    step: Gripper

    def begin(self, t: float) -> Outputs:
        super().begin(t)
        s = self.step
        a = {"open": self.r.gripper_open_deg, "close": self.r.gripper_close_deg}.get(s.action, s.angle_deg)
        return Outputs(gripper_deg=a)

    def tick(self, t: float) -> None:
        self.done = t - self.t0 >= self.step.wait_s

    def nominal_s(self) -> float:
        return self.step.wait_s


class _Timed(_Exec):
    """A step that lasts ``nominal_s()`` and may be cut short by a wind-down."""

    def wrap_up(self, t: float) -> None:
        self.done = True

    def tick(self, t: float) -> None:
        self.done = t - self.t0 >= self.nominal_s()


class _Wait(_Timed):
    kind = "wait"
    step: Wait

    def nominal_s(self) -> float:
        return self.step.duration_s


class _WaitFor(_Exec):
    kind = "wait_for"
    step: WaitFor

    def begin(self, t: float) -> Outputs:
        out = super().begin(t)
        self.presses0 = self.r.triggers           # only a press from now on counts
        return out

    def wrap_up(self, t: float) -> None:
        self.done = True

    def tick(self, t: float) -> None:
        if self.r.triggers > self.presses0:
            self.done = True
            self.waited_s = t - self.t0
        elif self.step.timeout_s > 0 and t - self.t0 >= self.step.timeout_s:
            self.done = True
            self.waited_s = t - self.t0
            if self.step.on_timeout == "fail":
                self.failed = f"no trigger in {self.step.timeout_s} s"

    def nominal_s(self) -> float:
        return self.step.timeout_s

    def metrics(self) -> dict[str, Any]:
        return {"waited_s": round(getattr(self, "waited_s", 0.0), 3)}


class _Drive(_Timed):
    """A step that drives the controller for ``nominal_s()``; ``drive(t)`` fills Outputs."""

    def drive(self, t: float, out: Outputs) -> None:
        raise NotImplementedError

    def begin(self, t: float) -> Outputs:
        out = super().begin(t)
        self.drive(t, out)
        return out


class _Joints(_Drive):
    kind = "joints"
    step: Joints

    def drive(self, t: float, out: Outputs) -> None:
        out.drive, out.drive_q_rad = "joints", np.array(self.step.q_rad, dtype=float)

    def nominal_s(self) -> float:
        return self.step.duration_s


class _Pressures(_Drive):
    kind = "pressures"
    step: Pressures

    def begin(self, t: float) -> Outputs:
        v = self.step.p_kpa
        n = 2 * self.r.n_joints
        self.p_end = np.full(n, v) if isinstance(v, float) else np.array(v, dtype=float)
        self.p_start = self.r.last_open_loop_kpa if self.r.last_open_loop_kpa is not None else self.p_end
        return super().begin(t)

    def drive(self, t: float, out: Outputs) -> None:
        ramp = self.step.ramp_s
        w = 1.0 if ramp <= 0 else min(max((t - self.t0) / ramp, 0.0), 1.0)
        out.drive, out.drive_p_kpa = "pressures", (1.0 - w) * self.p_start + w * self.p_end
        self.r.last_open_loop_kpa = out.drive_p_kpa

    def nominal_s(self) -> float:
        return self.step.duration_s


def excitation_kpa(step: Excite, tau_s: float, pairs: np.ndarray) -> np.ndarray:
    """The excitation's setpoints [kPa] per actuator, ``tau_s`` into the step; ``pairs`` (n, 2)
    are each joint's (act0, act1) indices."""
    n = len(pairs)
    c, a = step.p_center_kpa, step.amplitude_kpa
    if step.profile == "random":
        u = np.random.default_rng([step.seed, int(tau_s // step.hold_s)]).uniform(-1.0, 1.0, (n, 2))
    else:
        T = step.duration_s
        phase = 2 * math.pi * (step.f0_hz * tau_s + (step.f1_hz - step.f0_hz) * tau_s**2 / (2 * T))
        sn = np.sin(phase + 2 * math.pi * np.arange(n) / n)
        u = np.column_stack([sn, -sn])            # the pair in antiphase
    out = np.empty(2 * n)
    out[np.asarray(pairs)] = c + a * u
    return out


class _Excite(_Drive):
    kind = "excite"
    step: Excite

    def drive(self, t: float, out: Outputs) -> None:
        pairs = self.r.pairs if self.r.pairs is not None else np.arange(2 * self.r.n_joints).reshape(-1, 2)
        p = excitation_kpa(self.step, t - self.t0, pairs)
        out.drive, out.drive_p_kpa = "pressures", p
        self.r.last_open_loop_kpa = p

    def nominal_s(self) -> float:
        return self.step.duration_s


class _Gait(_Drive):
    kind = "gait"
    step: GaitStep

    def _spec(self) -> tuple[str, float, bool, int]:
        s = self.step
        return s.gait, s.period_s, s.mirror, s.cycles

    def begin(self, t: float) -> Outputs:
        name, period, mirror, _ = self._spec()
        if self.r.gaits is None:
            raise ValueError(f"{self.kind} step: this mission runner was given no gaits (the mission's rig)")
        self.gait = self.r.gaits(name, period, mirror)
        return super().begin(t)

    def drive(self, t: float, out: Outputs) -> None:
        out.drive, out.drive_p_kpa = "pressures", self.gait.setpoints_kpa(max(t - self.t0, 0.0))
        self.r.last_open_loop_kpa = out.drive_p_kpa

    def nominal_s(self) -> float:
        _, period, _, cycles = self._spec()
        return period * cycles

    def metrics(self) -> dict[str, Any]:
        name, period, mirror, cycles = self._spec()
        return {"gait": name, "period_s": period, "cycles": cycles, "mirror": mirror}


class _Turn(_Gait):
    kind = "turn"
    step: Turn

    def _spec(self) -> tuple[str, float, bool, int]:
        s = self.step
        return s.gait, s.period_s, s.direction == "right", s.cycles

    def begin(self, t: float) -> Outputs:
        self.heading0 = self.r.heading_rad
        self.turned_deg: float | None = None
        if self.step.angle_deg > 0 and self.heading0 is None:
            self.failed = "turning by an angle needs the body's heading (state/base from the imu node)"
            self.done = True
        return super().begin(t)

    def tick(self, t: float) -> None:
        if self.done:
            return
        h = self.r.heading_rad
        if self.heading0 is not None and h is not None:
            self.turned_deg = math.degrees(math.remainder(h - self.heading0, 2 * math.pi))
        want = self.step.angle_deg
        if want > 0:
            if h is None:
                self.failed = "the body's heading was lost while turning"
                self.done = True
                return
            sign = 1.0 if self.step.direction == "left" else -1.0
            if sign * (self.turned_deg or 0.0) >= want:
                self.done = True
                return
        super().tick(t)
        if self.done and want > 0:
            self.failed = f"turned {self.turned_deg:.1f} deg of {want:.1f} in {self.step.cycles} cycles"

    def metrics(self) -> dict[str, Any]:
        out = super().metrics()
        if self.turned_deg is not None:
            out["turned_deg"] = round(self.turned_deg, 2)
        return out


class _FollowWand(_Exec):
    """The tool after the hand-held wand: each tick, the latest wand point (plus the offset),
    kept in the step's ball and moved towards at most at the step's speed."""

    kind = "follow_wand"
    step: FollowWand

    def begin(self, t: float) -> Outputs:
        super().begin(t)
        s, r = self.step, self.r
        self.centre = r.home_m + np.array(s.center_offset_m, dtype=float)
        self.offset = np.array(s.offset_m, dtype=float)
        self.goal = (r.last_p if r.last_p is not None else r.home_m).copy()
        self.t_tick = t
        self.t_seen: float | None = None          # the wand's last tracked sample
        self.t_caught: float | None = None        # the target first on the wand (approach over)
        self.want: np.ndarray | None = None
        self.wand_t: list[float] = []
        self.wand_p: list[np.ndarray] = []
        self.ticks = self.clamped = self.limited = 0
        self.ended = ""
        r.last_target = self.goal.copy()
        return Outputs(tool_target_m=self.goal.copy())

    def on_wand(self, t: float, p_m: np.ndarray, tracked: bool) -> None:
        if not tracked or self.done:
            return
        self.t_seen = t
        self.want = np.asarray(p_m, dtype=float) + self.offset
        self.wand_t.append(t - self.t0)
        self.wand_p.append(self.want.copy())

    def target_at(self, t: float) -> np.ndarray:
        return self.goal

    def tick(self, t: float) -> None:
        if self.done:
            return
        s, r = self.step, self.r
        dt, self.t_tick = max(0.0, t - self.t_tick), t
        if self.t_seen is None:
            if t - self.t0 >= s.acquire_s:
                self.failed = (f"no wand (state/wand, rigid body {r.wand_id or '?'}) within "
                               f"{s.acquire_s:g} s: is Motive streaming it, and the base body?")
                self.done, self.ended = True, "never seen"
            return
        if t - self.t_seen > s.lost_s:
            # stop where the tool is, not at the last wand point (it may be far and moving)
            self.goal = (r.last_p if r.last_p is not None else self.goal).copy()
            r.last_target = self.goal.copy()
            self.done, self.ended, self.lost_at = True, "lost", t - self.t0
            if s.on_lost == "fail":
                self.failed = f"the wand was lost (no tracked sample for {s.lost_s:g} s)"
            return
        if s.duration_s and t - self.t0 >= s.duration_s:
            self.done, self.ended = True, "duration"
            return
        want = self.want.copy()
        d = want - self.centre
        n, rad = float(np.linalg.norm(d)), s.radius_mm / 1e3
        if n > rad:
            want = self.centre + d * (rad / n)
            self.clamped += 1
        step = want - self.goal
        ls, lmax = float(np.linalg.norm(step)), s.max_speed_mm_s / 1e3 * dt
        if ls > lmax:
            self.goal = self.goal + step * (lmax / ls)
            # the limit bit, not one tick's timer jitter (a tick 1 ms after the last one)
            self.limited += ls - lmax > 1e-3
        else:
            self.goal = want
            if self.t_caught is None:
                self.t_caught = t - self.t0
        self.ticks += 1
        r.last_target = self.goal.copy()

    def wrap_up(self, t: float) -> None:
        self.done, self.ended = True, self.ended or "wind-down"

    def nominal_s(self) -> float:
        return self.step.duration_s

    def metrics(self) -> dict[str, Any]:
        out: dict[str, Any] = {"ended": self.ended, "wand_samples": len(self.wand_t),
                               "clamped_frac": round(self.clamped / max(1, self.ticks), 4),
                               "speed_limited_frac": round(self.limited / max(1, self.ticks), 4)}
        if hasattr(self, "lost_at"):
            out["lost_at_s"] = round(self.lost_at, 3)
        if len(self.wand_t) > 1:
            span = self.wand_t[-1] - self.wand_t[0]
            out["wand_rate_hz"] = round((len(self.wand_t) - 1) / span, 1) if span > 0 else None
        out.update(follow_metrics(np.array(self.rec.t), np.array(self.rec.p_m).reshape(-1, 3),
                                  np.array(self.wand_t), np.array(self.wand_p).reshape(-1, 3),
                                  self.t_caught))
        return out


def follow_metrics(t_tool: np.ndarray, p_tool: np.ndarray, t_wand: np.ndarray, p_wand: np.ndarray,
                   t_from: float | None, max_lag_s: float = 0.5, settle_s: float = 2.0) -> dict[str, Any]:
    """How well the tool followed the wand (the wand's points with the offset): the error
    between the tool and the wand at the same time (from ``settle_s`` after ``t_from``, the
    target's first time on the wand: the tool's own approach is over by then),
    and the lag: the delay of the wand's path that best matches the tool's, with the error left
    at that delay (what a pure delay does not explain). Times [s], points [m] -> [mm], [ms]."""
    if t_from is None or t_wand.size < 2:
        return {}
    keep = (t_tool >= t_from + max(settle_s, max_lag_s)) & (t_tool <= t_wand[-1])
    tt, pt = t_tool[keep], p_tool[keep]
    if tt.size < 10:
        return {}

    def wand_at(t: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(t, t_wand, p_wand[:, k]) for k in range(3)], -1)

    e = np.linalg.norm(pt - wand_at(tt), axis=-1)
    lags = np.arange(0.0, max_lag_s + 1e-9, 0.005)
    rms = np.array([np.sqrt(np.mean(np.sum((pt - wand_at(tt - lag)) ** 2, -1))) for lag in lags])
    k = int(np.argmin(rms))
    return {"mean_mm": float(e.mean() * 1e3), "p90_mm": float(np.percentile(e, 90) * 1e3),
            "max_mm": float(e.max() * 1e3), "rms_mm": float(np.sqrt(np.mean(e ** 2)) * 1e3),
            "lag_ms": float(lags[k] * 1e3), "rms_at_lag_mm": float(rms[k] * 1e3),
            "compared_s": float(tt[-1] - tt[0])}


class _Approach(_Drive):
    """A gait cycle at a time towards a point on the floor: between cycles, where the head is
    (``runner.head_pose()``) picks the next (nodes/inchworm/navigate.py)."""

    kind = "approach"
    step: Approach

    def begin(self, t: float) -> Outputs:
        from ..inchworm.navigate import ApproachParams

        s = self.step
        self.nav = ApproachParams(along_tol_m=s.along_tol_mm / 1e3, lateral_tol_m=s.lateral_tol_mm / 1e3,
                                  bearing_tol_rad=math.radians(s.bearing_tol_deg),
                                  crawl_within_m=s.crawl_within_mm / 1e3, max_cycles=s.max_cycles,
                                  no_turn_within_m=s.no_turn_within_mm / 1e3)
        self.moves: list[str] = []
        self.err = (math.nan, math.nan)
        if self.r.gaits is None:
            raise ValueError("approach step: this mission runner was given no gaits (the mission's rig)")
        self.t_cycle = t
        self.gait = None
        self.look = (self.r.gaits(s.look_gait, 1.0, False) if s.look_gait and s.look_s > 0 else None)
        self.t_look = t if self.look is not None else None      # holding the look pose since
        if self.t_look is None:
            self._choose(t)
        out = Outputs()
        if not self.done:
            self.drive(t, out)
        self.t0 = t
        return out

    def _choose(self, t: float) -> None:
        from ..inchworm.navigate import approach_move, head_error

        pose = self.r.head_pose()
        if pose is None:
            self.failed = ("approach needs the head's pose on the floor: state/base with a position "
                           "(the estimator's publish_base, in the lab's motion capture)")
            self.done = True
            return
        head_xy, heading = pose
        goal = np.array(self.step.goal_xy_m, dtype=float)
        self.err = head_error(head_xy, heading, goal)
        mv = approach_move(head_xy, heading, goal, self.nav)
        self.moves.append(mv)
        if mv in ("arrived", "missed", "overshot"):
            self.done = True
            if mv != "arrived":
                self.failed = (f"approach {mv}: the head {self.err[0] * 1e3:.0f} mm short of the goal and "
                               f"{self.err[1] * 1e3:.0f} mm to its side")
            return
        if len(self.moves) > self.step.max_cycles:
            self.done = True
            self.failed = f"approach: not there in {self.step.max_cycles} cycles"
            return
        s = self.step
        name, mirror = {"forward": (s.forward_gait, False), "crawl": (s.crawl_gait, False),
                        "left": (s.turn_gait, False), "right": (s.turn_gait, True)}[mv]
        self.gait = self.r.gaits(name, s.period_s, mirror)
        self.t_cycle = t

    def tick(self, t: float) -> None:
        if self.done:
            return
        if self.t_look is not None:
            if t - self.t_look >= self.step.look_s:
                self.t_look = None
                self._choose(t)
        elif t - self.t_cycle >= self.step.period_s:
            if self.look is not None:
                self.t_look = t
            else:
                self._choose(t)

    def drive(self, t: float, out: Outputs) -> None:
        if self.t_look is not None:
            out.drive, out.drive_p_kpa = "pressures", self.look.setpoints_kpa(0.0)
            self.r.last_open_loop_kpa = out.drive_p_kpa
        elif self.gait is not None:
            out.drive, out.drive_p_kpa = "pressures", self.gait.setpoints_kpa(max(t - self.t_cycle, 0.0))
            self.r.last_open_loop_kpa = out.drive_p_kpa

    def nominal_s(self) -> float:
        return (self.step.period_s + self.step.look_s) * self.step.max_cycles

    moves: tuple[str, ...] | list[str] = ()         # until begin (a step that failed before)
    err = (math.nan, math.nan)

    def metrics(self) -> dict[str, Any]:
        return {"moves": list(self.moves), "cycles": max(0, len(self.moves) - 1),
                "along_mm": round(self.err[0] * 1e3, 1), "lateral_mm": round(self.err[1] * 1e3, 1)}


class _Press(_Drive):
    """The press gait with the first segment steered under the lever (nodes/inchworm/press.py),
    on the head's pose (``runner.head_pose()``) every tick."""

    kind = "press"
    step: Press

    def begin(self, t: float) -> Outputs:
        from ..inchworm.press import PressParams, SteeredPress

        s = self.step
        if self.r.gaits is None:
            raise ValueError("press step: this mission runner was given no gaits (the mission's rig)")
        gait = self.r.gaits(s.gait, s.period_s, False)
        gains = PressParams(k_p_per_m=s.k_p_per_m, k_i_per_m_s=s.k_i_per_m_s, yaw_u_max=s.yaw_u_max,
                            aim_s=s.aim_s)
        self.press = SteeredPress(gait.arm, gait, gains)
        self.t_last = t
        self.lat_start = self.lat = math.nan
        self.no_pose = 0
        pose = self.r.head_pose()
        if pose is None:
            self.failed = ("press needs the head's pose on the floor: state/base with a position "
                           "(the estimator's publish_base, in the lab's motion capture)")
            self.done = True
            self.t0 = t
            return Outputs()
        self.heading = pose[1]          # across the heading at the start: the rise keeps it
        return super().begin(t)

    def drive(self, t: float, out: Outputs) -> None:
        from ..inchworm.press import lateral_error_m

        pose = self.r.head_pose()
        e = math.nan
        if pose is None:
            self.no_pose += 1
        else:
            e = lateral_error_m(pose[0], self.heading, np.array(self.step.lever_xy_m, dtype=float))
            self.lat = e
            if not math.isfinite(self.lat_start):
                self.lat_start = e
        out.drive, out.drive_p_kpa = "pressures", self.press.update(t - self.t0, e, max(t - self.t_last, 0.0))
        self.t_last = t
        self.r.last_open_loop_kpa = out.drive_p_kpa

    def tick(self, t: float) -> None:
        if not self.failed:             # a press that failed at its start stays failed
            super().tick(t)

    def nominal_s(self) -> float:
        return self.step.aim_s + self.step.duration_s

    lat_start = lat = math.nan

    def metrics(self) -> dict[str, Any]:
        p = getattr(self, "press", None)
        return {"lateral_start_mm": round(self.lat_start * 1e3, 1),
                "lateral_end_mm": round(self.lat * 1e3, 1), "yaw_u": None if p is None else round(p.yaw_u, 3),
                "ticks_without_pose": getattr(self, "no_pose", 0)}


EXECUTORS: dict[type, type[_Exec]] = {
    MoveTo: _MoveTo, StepResponse: _StepResponse, Trace: _Trace, WaypointTour: _Tour,
    SetStiffness: _SetStiffness, SetCompliance: _SetCompliance, Gripper: _Gripper, Wait: _Wait,
    WaitFor: _WaitFor,
    Joints: _Joints, Pressures: _Pressures, GaitStep: _Gait, Turn: _Turn, Excite: _Excite,
    FollowWand: _FollowWand, Approach: _Approach, Press: _Press,
}


class MissionRunner:
    """Runs one mission. Wall or simulated seconds in; pauses excluded from mission time."""

    def __init__(self, mission: Mission, *, n_joints: int, gripper_open_deg: float = 70.0,
                 gripper_close_deg: float = 125.0, gaits: Any = None, planner: Any = None,
                 pairs: Any = None) -> None:
        """``gaits(name, period_s, mirror)``: a gait generator (``nodes.inchworm.gait.Gait``) for
        the gait and turn steps."""
        self.mission = mission
        self.gaits = gaits
        self.last_open_loop_kpa: np.ndarray | None = None
        self.heading_rad: float | None = None    # the body's heading on the floor (None: unknown)
        # set_compliance: the measured posture [rad] (the node's, from state/joints), the
        # planner ``(q, goal, p_antg0_kpa or None, p_antg_min_kpa) -> StiffnessPlan`` and a direction's
        # turn from a frame ("base" / "world") into the base frame as it is now
        self.q_rad: np.ndarray | None = None
        self.posture: Any = lambda: self.q_rad  # the node's: the latest valid state/joints
        self.planner: Any = planner
        self.direction_to_base: Any = lambda d, frame: d
        self.pairs: Any = pairs              # (n_joints, 2) actuator indices (excite steps)
        self.n_joints = n_joints
        self.gripper_open_deg = gripper_open_deg
        self.gripper_close_deg = gripper_close_deg
        self.state = "idle"
        self.message = ""
        self.index = -1
        self.home_m = np.zeros(3)
        self.last_target: np.ndarray | None = None
        self.last_p: np.ndarray | None = None
        self.stiffness: np.ndarray | None = None
        self.results: list[dict[str, Any]] = []
        self._exec: _Exec | None = None
        self._paused_at: float | None = None
        self._offset = 0.0          # accumulated pause time
        self._t_start = 0.0
        self._pass = 0
        self.wind_down_reason = ""
        self._stow: MoveTo | None = None
        self.stowed = False
        self.on_step_done: Any = None      # called with each finished step's public record
        self.triggers = 0                  # operator trigger presses seen (wait_for steps)
        self.wand_id = 0                   # the arm's wand body (messages only)
        # approach steps: the head on the floor now, ((x, y) [m], heading [rad]) in the world frame
        # of state/base, or None (the node's, from the base's pose and the tool)
        self.head_pose: Any = lambda: None

    # --- time ------------------------------------------------------------------------------
    def mission_time(self, t_s: float) -> float:
        if self._paused_at is not None:
            return self._paused_at - self._t_start - self._offset
        return t_s - self._t_start - self._offset

    # --- control ---------------------------------------------------------------------------
    def start(self, t_s: float, home_m: np.ndarray) -> Outputs:
        self.home_m = np.asarray(home_m, dtype=float).copy()
        self.last_p = self.home_m.copy()
        self.last_target = self.home_m.copy()
        self._t_start = t_s
        self.state = "running"
        self.message = f"started {self.mission.name}"
        return self._next(0.0)

    def pause(self, t_s: float) -> None:
        if self.state == "running":
            self._paused_at = t_s
            self.state = "paused"
            self.message = "paused"

    def resume(self, t_s: float) -> None:
        if self.state == "paused" and self._paused_at is not None:
            self._offset += t_s - self._paused_at
            self._paused_at = None
            self.state = "running"
            self.message = "resumed"

    def trigger(self) -> bool:
        """The operator's trigger (the rig's button, ``umarm mission next``); True if a
        ``wait_for`` step was waiting for it."""
        self.triggers += 1
        return isinstance(self._exec, _WaitFor) and not self.finished

    @property
    def waiting_for(self) -> str:
        """The prompt of the ``wait_for`` step running now ("" if none)."""
        ex = self._exec
        return (ex.step.prompt or "the trigger") if isinstance(ex, _WaitFor) and not self.finished else ""

    def abort(self, reason: str) -> None:
        if self.state in ("running", "paused", "idle"):
            self._finish_step()
            self.state = "aborted"
            self.message = f"aborted: {reason}"

    def wind_down(self, t_s: float, reason: str, stow: MoveTo) -> bool:
        """End the mission gracefully: the current step finishes (a tour its current waypoint, a
        trace or a wait at once), then ``stow`` runs and the mission ends ``aborted`` with
        ``reason``. A paused mission resumes for it. False if there is nothing to wind down."""
        if self.finished or self.wind_down_reason:
            return False
        if self.state == "paused":
            self.resume(t_s)
        self.wind_down_reason = reason
        self._stow = stow
        self.message = f"winding down: {reason}"
        if self._exec is not None:
            self._exec.wrap_up(self.mission_time(t_s))
        return True

    @property
    def finished(self) -> bool:
        return self.state in ("done", "aborted", "failed")

    # --- data ------------------------------------------------------------------------------
    def observe(self, t_meas_s: float, p_tool_m: np.ndarray) -> None:
        self.last_p = np.asarray(p_tool_m, dtype=float)
        if self.state == "running" and self._exec is not None:
            self._exec.observe(self.mission_time(t_meas_s), self.last_p)

    def on_wand(self, t_meas_s: float, p_m: np.ndarray, tracked: bool) -> None:
        """A wand sample (``state/wand``, base frame), its measurement time on the runner's clock."""
        if self.state == "running" and isinstance(self._exec, _FollowWand):
            self._exec.on_wand(self.mission_time(t_meas_s), p_m, tracked)

    def tick(self, t_s: float) -> Outputs:
        """What to command now. Keeps commanding the current target (lost messages heal)."""
        if self.state != "running" or self._exec is None:
            return Outputs(tool_target_m=self.last_target if self.state == "paused" else None)
        mt = self.mission_time(t_s)
        self._exec.tick(mt)
        out = Outputs(tool_target_m=self.last_target)
        if isinstance(self._exec, _Drive) and not self._exec.done:
            self._exec.drive(mt, out)
        while self._exec is not None and self._exec.done:
            if self._exec.failed:
                self._finish_step()
                self.state = "failed"
                self.message = f"step {self.index + 1} failed: {self._exec.failed}"
                return Outputs()
            nxt = self._next(mt)
            out.tool_target_m = nxt.tool_target_m if nxt.tool_target_m is not None else self.last_target
            out.stiffness_kpa = nxt.stiffness_kpa if nxt.stiffness_kpa is not None else out.stiffness_kpa
            out.gripper_deg = nxt.gripper_deg if nxt.gripper_deg is not None else out.gripper_deg
            out.drive, out.drive_q_rad, out.drive_p_kpa = nxt.drive, nxt.drive_q_rad, nxt.drive_p_kpa
        return out

    def _finish_step(self) -> None:
        if self._exec is not None and self.index >= 0 and (
                not self.results or self.results[-1].get("_index") != (self._pass, self.index)):
            ex = self._exec
            rec = {"_index": (self._pass, self.index), "step": self.index + 1, "pass": self._pass + 1,
                   "kind": ex.kind, "t_start_s": ex.t0, **ex.metrics()}
            self.results.append(rec)
            self.steps_done += 1
            if len(self.results) > self.max_results:      # a looping mission: the file keeps all
                del self.results[:len(self.results) - self.max_results]
            if self.on_step_done is not None:
                self.on_step_done({k: v for k, v in rec.items() if not k.startswith("_")})

    steps_done = 0
    max_results = 1000            # in memory; every step also goes to the results stream as it ends

    def _next(self, mt: float) -> Outputs:
        self._finish_step()
        if self.wind_down_reason:
            return self._next_winding(mt)
        self.index += 1
        if self.index >= len(self.mission.steps):
            if self.mission.loop and self.state == "running":
                self.index = 0
                self._pass += 1
            else:
                self._exec = None
                self.state = "done"
                self.message = f"{self.mission.name} done"
                return Outputs()
        step = self.mission.steps[self.index]
        self._exec = EXECUTORS[type(step)](step, self)
        if not isinstance(self._exec, _Pressures | _Gait | _Approach):
            self.last_open_loop_kpa = None          # a ramp starts from the step just before only
        self.message = f"step {self.index + 1}/{len(self.mission.steps)}: {self._exec.kind}"
        return self._exec.begin(mt)

    def _next_winding(self, mt: float) -> Outputs:
        if self._stow is not None:
            self.index += 1
            self._exec = _Stow(self._stow, self)
            self._stow = None
            self.message = f"stowing: {self.wind_down_reason}"
            return self._exec.begin(mt)
        self.stowed = isinstance(self._exec, _Stow)
        self._exec = None
        self.state = "aborted"
        self.message = f"wound down ({self.wind_down_reason}): stowed"
        return Outputs()

    # --- reporting -------------------------------------------------------------------------
    def status(self, t_s: float) -> dict[str, Any]:
        n = len(self.mission.steps)
        elapsed = self.mission_time(t_s) if self.state not in ("idle",) else 0.0
        remaining = 0.0
        if self._exec is not None and not self.finished:
            remaining = max(0.0, self._exec.t0 + self._exec.nominal_s() - elapsed)
            for s in self.mission.steps[self.index + 1:]:
                remaining += EXECUTORS[type(s)](s, self).nominal_s()
        return {"mission": self.mission.name, "state": self.state,
                "step": max(0, min(self.index + 1, n)), "n_steps": n,
                "step_kind": self._exec.kind if self._exec is not None else "",
                "elapsed_s": float(max(0.0, elapsed)), "eta_s": float(remaining),
                "message": self.message}

    def public_results(self) -> list[dict[str, Any]]:
        return [{k: v for k, v in r.items() if not k.startswith("_")} for r in self.results]

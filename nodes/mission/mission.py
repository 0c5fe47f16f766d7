"""Missions as files: ``deploy/missions/*.toml``, validated before anything moves.

    name = "demo"
    [[step]]
    kind = "set_stiffness"
    p_antg_kpa = 110.0
    [[step]]
    kind = "move_to"
    offset_m = [0.0, 0.0, 0.02]

Positions are in the arm's base frame [m]: ``p_m`` is absolute, ``offset_m`` is relative to
*home*, the tool position when the mission starts. A bad file raises :class:`MissionError`
naming the file, the step (1-based, as people count) and the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ..config import deploy_dir, load_toml, non_negative, parse, positive, resolve
from ..errors import ConfigError

Vec3 = tuple[float, float, float]


class MissionError(ConfigError):
    """A mission file is wrong. ``step`` is 1-based (None: the file as a whole)."""

    def __init__(self, file: str | Path, step: int | None, field_: str | None, reason: str) -> None:
        key = (f"step[{step}]" + (f".{field_}" if field_ else "")) if step else field_
        super().__init__(file, key, reason)
        self.step = step
        self.field = field_


@dataclass(frozen=True)
class Target:
    """Where a step goes: absolute ``p_m`` or ``offset_m`` from home."""

    p_m: Vec3 | None = None
    offset_m: Vec3 | None = None

    def resolve(self, home_m: np.ndarray) -> np.ndarray:
        if self.p_m is not None:
            return np.array(self.p_m, dtype=float)
        return np.asarray(home_m, dtype=float) + np.array(self.offset_m or (0.0, 0.0, 0.0))


@dataclass(frozen=True)
class MoveTo:
    kind: Literal["move_to"]
    p_m: Vec3 | None = None
    offset_m: Vec3 | None = None
    tolerance_mm: float = field(default=1.0, metadata={"check": positive})
    settle_s: float = field(default=0.5, metadata={"check": non_negative})
    timeout_s: float = field(default=20.0, metadata={"check": positive})
    on_timeout: Literal["fail", "continue"] = "continue"
    # "mission": the mission's frame; "base" / "world" for this step (and the hold after it):
    # a tray on the rig is in the base frame, a point in front of the wearer in the world's
    frame: Literal["mission", "base", "world"] = "mission"

    @property
    def target(self) -> Target:
        return Target(self.p_m, self.offset_m)


@dataclass(frozen=True)
class StepResponse:
    """The paper's step experiment: command a target and record the response."""

    kind: Literal["step_response"]
    p_m: Vec3 | None = None
    offset_m: Vec3 | None = None
    duration_s: float = field(default=10.0, metadata={"check": positive})
    settle_band: float = field(default=0.05, metadata={"check": positive})   # 5 % settling
    steady_window_s: float = field(default=1.0, metadata={"check": positive})

    @property
    def target(self) -> Target:
        return Target(self.p_m, self.offset_m)


@dataclass(frozen=True)
class Trace:
    kind: Literal["trace"]
    shape: Literal["circle", "star", "polyline"]
    speed_mm_s: float = field(metadata={"check": positive})
    center_m: Vec3 | None = None
    center_offset_m: Vec3 | None = None
    radius_m: float = field(default=0.25, metadata={"check": positive})        # circle
    r_outer_m: float = field(default=0.3, metadata={"check": positive})        # star
    r_inner_m: float = field(default=0.1, metadata={"check": positive})
    tip_dz_m: float = 0.0
    inner_dz_m: float = 0.0
    csv: str = ""                                                              # polyline
    loops: int = field(default=1, metadata={"check": lambda v: None if v >= 1 else "must be >= 1"})
    approach_tolerance_mm: float = field(default=5.0, metadata={"check": positive})
    approach_timeout_s: float = field(default=20.0, metadata={"check": positive})

    @property
    def center(self) -> Target:
        return Target(self.center_m, self.center_offset_m)


@dataclass(frozen=True)
class WaypointTour:
    """The paper's endurance protocol: waypoints a fixed interval apart, looping."""

    kind: Literal["waypoint_tour"]
    waypoints_m: tuple[Vec3, ...] = ()
    waypoint_offsets_m: tuple[Vec3, ...] = ()
    interval_s: float = field(default=2.0, metadata={"check": positive})
    loops: int = field(default=1, metadata={"check": lambda v: None if v >= 1 else "must be >= 1"})
    tolerance_mm: float = field(default=5.0, metadata={"check": positive})


@dataclass(frozen=True)
class SetStiffness:
    kind: Literal["set_stiffness"]
    p_antg_kpa: float | tuple[float, ...]


@dataclass(frozen=True)
class SetCompliance:
    """Directional compliance at the current posture: the stiffness planner
    (nodes/arm/stiffness_plan.py) picks each joint's ``p_antg`` so the tool is ``ratio`` times
    softer along ``soft`` than across it, or that much stiffer along ``stiff``, or as close to
    the matrix ``compliance_m_n`` [m/N] as the window allows; sent as ``cmd/stiffness``.
    ``frame``: the direction's frame ("mission": the mission's). ``p_antg0_kpa``: where the
    search starts and is weakly held (0: the stiffness in force, or the arm file's), so a high
    value asks for the ratio at a stiff overall level. ``require``: fail the step when the plan
    falls more than 3 % short of the ratio (else it runs with what it got, said in the log)."""

    kind: Literal["set_compliance"]
    soft: Vec3 | None = None
    stiff: Vec3 | None = None
    ratio: float = field(default=3.0, metadata={"check": lambda v: None if v >= 1.0 else "must be >= 1"})
    compliance_m_n: tuple[Vec3, Vec3, Vec3] | None = None
    frame: str = field(default="mission", metadata={
        "check": lambda v: None if v in ("mission", "base", "world")
            else "expected 'mission', 'base' or 'world'"})
    p_antg0_kpa: float = field(default=0.0, metadata={"check": non_negative})
    # No joint softer than this [kPa]: the closed loop at gain 1 rings or goes unstable on a
    # joint near the window's bottom (docs/control.md: 14 kPa is unstable at gain 1). 0: the
    # window's bottom (open-loop profiles, the paper's penetration test).
    p_antg_min_kpa: float = field(default=40.0, metadata={"check": non_negative})
    settle_s: float = field(default=0.5, metadata={"check": non_negative})
    require: bool = False

    def goal(self, direction_base=None):
        """The planner's goal, the direction (if any) given in the base frame."""
        from ..arm.stiffness_plan import ComplianceGoal

        if self.compliance_m_n is not None:
            return ComplianceGoal("target", target_m_n=self.compliance_m_n)
        mode, d = ("soft", self.soft) if self.soft is not None else ("stiff", self.stiff)
        return ComplianceGoal(mode, tuple(d if direction_base is None else direction_base), self.ratio)

    @property
    def direction(self) -> Vec3 | None:
        return self.soft if self.soft is not None else self.stiff


@dataclass(frozen=True)
class Gripper:
    kind: Literal["gripper"]
    action: Literal["open", "close", "angle"] = "open"
    angle_deg: float = 0.0
    wait_s: float = field(default=0.5, metadata={"check": non_negative})


@dataclass(frozen=True)
class Wait:
    kind: Literal["wait"]
    duration_s: float = field(metadata={"check": non_negative})


@dataclass(frozen=True)
class WaitFor:
    """Hold until the operator's trigger: the rig's button (the mission node's ``trigger``
    source) or ``umarm mission next``; a press before the step began does not count."""

    kind: Literal["wait_for"]
    event: Literal["trigger"] = "trigger"
    prompt: str = ""                      # said in the log and the status while waiting
    # Give up after this long [s] (0: wait for ever); then the step fails, or just ends.
    timeout_s: float = field(default=0.0, metadata={"check": non_negative})
    on_timeout: Literal["fail", "continue"] = "fail"


@dataclass(frozen=True)
class Joints:
    """Joint references [rad] straight to the controller for ``duration_s`` (the IK's wait);
    the controller's per-segment setpoint speed limit is the ramp."""

    kind: Literal["joints"]
    q_rad: tuple[float, ...]
    duration_s: float = field(default=2.0, metadata={"check": positive})


@dataclass(frozen=True)
class Pressures:
    """Open-loop setpoints [kPa]: one for every actuator, or one per actuator; held for
    ``duration_s``, ramped linearly from the previous open-loop step's over ``ramp_s`` (from
    the first value when there is none). The controller and the bridge clamp them."""

    kind: Literal["pressures"]
    p_kpa: float | tuple[float, ...]
    duration_s: float = field(default=1.0, metadata={"check": positive})
    ramp_s: float = field(default=0.0, metadata={"check": non_negative})


@dataclass(frozen=True)
class Excite:
    """Open-loop excitation in pressure space for model learning (the lab's Koopman / RL data),
    every actuator's setpoint around ``p_center_kpa`` within ``amplitude_kpa``:

    - ``random``: a new uniform value per actuator every ``hold_s`` (seeded: the same file and
      seed give the same profile);
    - ``chirp``: per joint a sine sweeping ``f0_hz`` to ``f1_hz`` over the step (linear in
      frequency), its two actuators in antiphase (the joint moves, the co-contraction stays),
      the joints' phases spread over the circle.

    Sent through ``cmd/drive`` like ``pressures``: the controller and the bridge clamp them; a
    file whose centre +- amplitude leaves the window is refused by ``mission check``."""

    kind: Literal["excite"]
    profile: Literal["random", "chirp"] = "random"
    duration_s: float = field(default=30.0, metadata={"check": positive})
    p_center_kpa: float = field(default=110.0, metadata={"check": positive})
    amplitude_kpa: float = field(default=40.0, metadata={"check": non_negative})
    hold_s: float = field(default=0.5, metadata={"check": positive})
    f0_hz: float = field(default=0.05, metadata={"check": positive})
    f1_hz: float = field(default=1.0, metadata={"check": positive})
    seed: int = 0


@dataclass(frozen=True)
class GaitStep:
    """``cycles`` cycles of one of the rig's gaits (the mission's ``rig`` file), open loop."""

    kind: Literal["gait"]
    gait: str
    period_s: float = field(default=1.7, metadata={"check": positive})
    cycles: int = field(default=1, metadata={"check": lambda v: None if v >= 1 else "must be >= 1"})
    mirror: bool = False


@dataclass(frozen=True)
class Turn:
    """The rig's turning gait (``gait``, default "turn"), left as written or right mirrored.
    With ``angle_deg`` the step ends once the body's heading (the base IMU's, ``state/base``)
    has turned that far, ``cycles`` being then the most it may take (it fails without a
    fresh heading, or when the cycles run out first)."""

    kind: Literal["turn"]
    direction: Literal["left", "right"]
    cycles: int = field(default=1, metadata={"check": lambda v: None if v >= 1 else "must be >= 1"})
    period_s: float = field(default=1.7, metadata={"check": positive})
    gait: str = "turn"
    angle_deg: float = field(default=0.0, metadata={"check": non_negative})


@dataclass(frozen=True)
class FollowWand:
    """The tool follows the hand-held wand (``state/wand``: the arm's ``mocap.wand_id``) plus
    ``offset_m``, at the mocap rate. The target stays inside a ball of ``radius_mm`` about home
    plus ``center_offset_m`` (the IK then tracks the nearest reachable point, as always), and
    moves at most ``max_speed_mm_s`` (the IK and the controller keep the joints within the arm
    description's speed limits). The step ends after ``duration_s`` (0: until the wand is
    lost or the mission winds down) or when the wand has been lost for ``lost_s``: the target
    then stops where the tool is. ``on_lost = "fail"`` fails the mission instead of going on.
    No wand within ``acquire_s`` of the start fails the step."""

    kind: Literal["follow_wand"]
    duration_s: float = field(default=30.0, metadata={"check": non_negative})
    offset_m: Vec3 = (0.0, 0.0, 0.0)
    center_offset_m: Vec3 = (0.0, 0.0, 0.0)
    radius_mm: float = field(default=200.0, metadata={"check": positive})
    max_speed_mm_s: float = field(default=200.0, metadata={"check": positive})
    lost_s: float = field(default=0.1, metadata={"check": positive})
    acquire_s: float = field(default=5.0, metadata={"check": positive})
    on_lost: Literal["stop", "fail"] = "stop"


@dataclass(frozen=True)
class Approach:
    """Crawl the head to ``goal_xy_m`` on the floor (the world frame of ``state/base``: Motive's,
    Z up), a gait cycle at a time, choosing each cycle from where the head is
    (nodes/inchworm/navigate.py): the turning gait while the bearing is off, the long stride,
    then the crawl. Ends when the head is within ``along_tol_mm`` / ``lateral_tol_mm`` of the
    goal; fails when it passes it, misses it sideways, or ``max_cycles`` run out. Needs the
    body's pose on the floor (``state/base`` with a position: the estimator's ``publish_base``)."""

    kind: Literal["approach"]
    goal_xy_m: tuple[float, float]
    period_s: float = field(default=1.7, metadata={"check": positive})
    max_cycles: int = field(default=30, metadata={"check": lambda v: None if v >= 1 else "must be >= 1"})
    along_tol_mm: float = field(default=12.0, metadata={"check": positive})
    lateral_tol_mm: float = field(default=30.0, metadata={"check": positive})
    bearing_tol_deg: float = field(default=4.0, metadata={"check": positive})
    crawl_within_mm: float = field(default=200.0, metadata={"check": non_negative})
    no_turn_within_mm: float = field(default=0.0, metadata={"check": non_negative})
    forward_gait: str = "forward"
    crawl_gait: str = "crawl"
    turn_gait: str = "turn"
    # before each look, hold the first keyframe of ``look_gait`` (a press gait: the rear
    # co-contracted) for ``look_s``: a stiffened body straightens, and the head moves up to
    # 45 mm forward with it (docs/inchworm.md), so the look sees where a press would start
    look_gait: str = ""
    look_s: float = field(default=0.0, metadata={"check": non_negative})


@dataclass(frozen=True)
class Press:
    """Press the switch whose lever is at ``lever_xy_m`` on the floor (``state/base``'s world)
    with the rig's press ``gait`` (its co-contraction and the first segment's rise), the first
    segment steered under the lever from where the head is, across the heading it had at the
    start (nodes/inchworm/press.py): ``aim_s`` of steering before the gait's clock starts, then
    ``duration_s`` of the gait (held at its last keyframe). With no fresh head pose the yaw
    holds; with none at the start the step fails. Gains: yaw output per metre of lateral error
    (``k_p_per_m``) and per metre-second (``k_i_per_m_s``), at most ``yaw_u_max``."""

    kind: Literal["press"]
    lever_xy_m: tuple[float, float]
    gait: str = "press-stiffened"
    period_s: float = field(default=5.0, metadata={"check": positive})
    duration_s: float = field(default=3.5, metadata={"check": positive})
    aim_s: float = field(default=1.0, metadata={"check": non_negative})
    k_p_per_m: float = field(default=2.0, metadata={"check": non_negative})
    k_i_per_m_s: float = field(default=8.0, metadata={"check": non_negative})
    yaw_u_max: float = field(default=1.0, metadata={"check": lambda v: None if 0.0 < v <= 1.0
                                                    else "must be in (0, 1]"})


Step = (MoveTo | StepResponse | Trace | WaypointTour | SetStiffness | SetCompliance | Gripper | Wait
        | WaitFor | Joints | Pressures | GaitStep | Turn | Excite | FollowWand | Approach | Press)
STEP_KINDS: dict[str, type] = {
    "move_to": MoveTo, "step_response": StepResponse, "trace": Trace,
    "waypoint_tour": WaypointTour, "set_stiffness": SetStiffness, "gripper": Gripper, "wait": Wait,
    "wait_for": WaitFor, "joints": Joints, "pressures": Pressures, "gait": GaitStep, "turn": Turn,
    "set_compliance": SetCompliance, "excite": Excite, "follow_wand": FollowWand, "approach": Approach,
    "press": Press,
}


@dataclass(frozen=True)
class Mission:
    name: str
    file: Path
    steps: tuple[Step, ...]
    description: str = ""
    rate_hz: float = 120.0
    loop: bool = False      # run the steps again and again until aborted
    # "base": targets in the arm's base frame; "world": the base frame as it was at the start,
    # held there while the base turns (the base's orientation from state/base; rotation only:
    # the IMU gives no position, so the wearer's translation is not compensated)
    frame: str = "base"
    # frame = "world": the point the wearer's body turns about, in the base frame [m] (standing
    # sway: the ankles, ~1.2 m below a shoulder rig; bending: the hips). The base then moves
    # with its rotation, as an inverted pendulum does: a model of the wearer, not a measurement.
    world_pivot_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rig: Path | None = None     # the inchworm rig whose gaits the gait / turn steps run

    @property
    def uses_world(self) -> bool:
        return self.frame == "world" or any(getattr(s, "frame", "mission") == "world" for s in self.steps)

    def frame_of(self, index: int) -> str:
        """The frame of step ``index``'s targets ("base" or "world")."""
        s = self.steps[index] if 0 <= index < len(self.steps) else None
        f = getattr(s, "frame", "mission")
        return self.frame if f == "mission" else f


@dataclass(frozen=True)
class _MissionFile:
    name: str
    step: tuple[dict, ...]
    description: str = ""
    rate_hz: float = field(default=120.0, metadata={"check": positive})
    loop: bool = False
    frame: str = field(default="base", metadata={"check": lambda v: None if v in ("base", "world")
                                                  else "expected 'base' or 'world'"})
    world_pivot_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rig: str = ""               # a rig file (deploy/arms/inchworm.toml), relative to this file


def mission_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p.resolve()
    return deploy_dir() / "missions" / f"{name_or_path}.toml"


def load_mission(name_or_path: str | Path, n_joints: int | None = None) -> Mission:
    """Parse and check a mission file (shape checks; reachability is :func:`check_reachable`)."""
    path = mission_path(name_or_path)
    raw = load_toml(path)
    try:
        top = parse(_MissionFile, raw, file=path)
    except ConfigError as e:
        raise MissionError(path, None, e.key, e.reason) from e
    if not top.step:
        raise MissionError(path, None, "step", "a mission needs at least one [[step]]")
    steps: list[Step] = []
    for i, table in enumerate(top.step, start=1):
        kind = table.get("kind")
        if kind not in STEP_KINDS:
            raise MissionError(path, i, "kind", f"{kind!r} is not one of {sorted(STEP_KINDS)}")
        try:
            step = parse(STEP_KINDS[kind], table, file=path, key=f"step[{i}]")
        except ConfigError as e:
            fld = e.key.split(".", 1)[1] if e.key and "." in e.key else None
            raise MissionError(path, i, fld, e.reason) from e
        _check_step(path, i, step, n_joints)
        steps.append(step)
    rig = _check_gaits(path, top.rig, steps)
    return Mission(name=top.name, file=path, steps=tuple(steps), description=top.description,
                   rate_hz=top.rate_hz, loop=top.loop, frame=top.frame,
                   world_pivot_m=top.world_pivot_m, rig=rig)


def _check_gaits(path: Path, rig: str, steps: list) -> Path | None:
    """The rig file exists and has every gait the steps name."""
    gaited = [(i, s) for i, s in enumerate(steps, start=1)
              if isinstance(s, GaitStep | Turn | Approach | Press)]
    if not rig:
        if gaited:
            raise MissionError(path, gaited[0][0], "gait", "gait, turn, approach and press steps need the "
                               "mission's rig = \"../arms/inchworm.toml\" (the file with the gaits)")
        return None
    from ..arm.inchworm import load_inchworm

    rig_path = resolve(path, rig)
    try:
        names = set(load_inchworm(rig_path).spec.gait)
    except (ConfigError, OSError) as e:
        raise MissionError(path, None, "rig", str(e)) from e
    for i, s in gaited:
        fields = (("forward_gait", "crawl_gait", "turn_gait") + (("look_gait",) if s.look_gait else ())
                  if isinstance(s, Approach) else ("gait",))
        for fld in fields:
            if getattr(s, fld) not in names:
                raise MissionError(path, i, fld, f"{rig_path.name} has no gait {getattr(s, fld)!r} "
                                   f"(it has {sorted(names)})")
    return rig_path


def _check_pressures(path: Path, i: int, fld: str, v: float | tuple[float, ...], n: int | None,
                     per: str) -> None:
    """One pressure for all, or one per ``per`` (``n`` of them), each finite and >= 0."""
    vals = [v] if isinstance(v, float) else list(v)
    if n is not None and not isinstance(v, float) and len(vals) != n:
        raise MissionError(path, i, fld, f"give one value or {n} (one per {per}), got {len(vals)}")
    if any(not math.isfinite(x) or x < 0 for x in vals):
        raise MissionError(path, i, fld, "pressures must be finite and >= 0")


def _check_step(path: Path, i: int, step: Step, n_joints: int | None) -> None:
    if isinstance(step, SetCompliance):
        given = [k for k in ("soft", "stiff", "compliance_m_n") if getattr(step, k) is not None]
        if len(given) != 1:
            raise MissionError(path, i, "soft", "give exactly one of soft (a direction), stiff (a "
                               f"direction) and compliance_m_n (a 3x3 matrix), got {given or 'none'}")
        try:
            step.goal()
        except ValueError as e:
            raise MissionError(path, i, given[0], str(e)) from e
    elif isinstance(step, MoveTo | StepResponse):
        if (step.p_m is None) == (step.offset_m is None):
            raise MissionError(path, i, "p_m", "give exactly one of p_m and offset_m")
    elif isinstance(step, Trace):
        if (step.center_m is None) == (step.center_offset_m is None):
            raise MissionError(path, i, "center_m", "give exactly one of center_m and center_offset_m")
        if step.shape == "polyline":
            if not step.csv:
                raise MissionError(path, i, "csv", "a polyline trace needs a csv file")
            csv_path = resolve(path, step.csv)
            if not csv_path.exists():
                raise MissionError(path, i, "csv", f"{csv_path} not found")
            from .paths import polyline_csv

            try:
                polyline_csv(csv_path)
            except ValueError as e:
                raise MissionError(path, i, "csv", str(e)) from e
        if step.shape == "star" and step.r_inner_m >= step.r_outer_m:
            raise MissionError(path, i, "r_inner_m", "must be smaller than r_outer_m")
    elif isinstance(step, WaypointTour):
        if bool(step.waypoints_m) == bool(step.waypoint_offsets_m):
            raise MissionError(path, i, "waypoints_m",
                               "give exactly one of waypoints_m and waypoint_offsets_m (non-empty)")
    elif isinstance(step, SetStiffness):
        _check_pressures(path, i, "p_antg_kpa", step.p_antg_kpa, n_joints, "joint")
    elif isinstance(step, Gripper):
        if step.action == "angle" and not 0 <= step.angle_deg <= 180:
            raise MissionError(path, i, "angle_deg", "must be within 0-180")
    elif isinstance(step, Joints):
        if n_joints is not None and len(step.q_rad) != n_joints:
            raise MissionError(path, i, "q_rad",
                               f"give {n_joints} values (one per joint), got {len(step.q_rad)}")
        if any(not math.isfinite(x) for x in step.q_rad):
            raise MissionError(path, i, "q_rad", "angles must be finite")
    elif isinstance(step, Pressures):
        _check_pressures(path, i, "p_kpa", step.p_kpa, None if n_joints is None else 2 * n_joints, "actuator")

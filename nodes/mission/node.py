"""The mission node: runs mission files, streams targets, reports progress, writes results.

``umarm mission start FILE`` (or ``autostart``) loads and checks the mission — file, steps and
fields, then every target through the IK solver from the current tool position (home) — and
refuses it before anything moves if anything is wrong. While running: ``cmd/ee`` at the
mission's rate, ``cmd/stiffness`` and ``cmd/gripper`` when a step says so, ``mission/status``
at ``status_hz`` and a progress line in the log. An E-stop aborts the mission. Results go to
``results_dir`` as the mission goes (``nodes/mission/results.py``: each finished step on disk at
once, the summary written atomically at the end, and on a shutdown mid-mission marked aborted).

Air and battery (``state/tank``, ``state/battery`` from the power node): their time left goes
into the status (and waypoints left, in the running tour's interval). ``low``: a warning in the
log and the status. ``critical``: the mission winds down: the current step finishes (a tour its
current waypoint), the tool moves to the profile's stow pose (``stow``), the mission ends
aborted, and an E-stop engage runs the bridge's stop sequence, before the air or the charge is
gone (``umarm bench endurance`` measures the margin).
"""

from __future__ import annotations

import hashlib
import math
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas import (
    BaseState,
    BatteryState,
    BusStatus,
    DriveCommand,
    EStop,
    GripperCommand,
    JointState,
    LinkStatus,
    MissionCommand,
    MissionStatus,
    StiffnessCommand,
    TankState,
    ToolCommand,
    ToolState,
    WandState,
)

from ..arm.rotations import matrix_from_quat_wxyz
from ..config import deploy_dir, non_negative, parse, positive, resolve
from ..errors import ConfigError
from ..ik.solver import Solver
from ..runtime import Node, NodeContext, main_for
from .check import check_reachable, check_window
from .mission import Mission, MoveTo, load_mission
from .results import ResultsWriter, interrupted_run
from .runner import MissionRunner
from .trigger import TriggerParams, open_trigger


@dataclass(frozen=True)
class MissionNodeParams:
    """``[nodes.mission.params]``."""

    mission: str = ""                    # file or name in deploy/missions/, started by autostart
    autostart: bool = False
    # Wait this long for a valid tool measurement before an autostart gives up [s].
    start_timeout_s: float = field(default=20.0, metadata={"check": positive})
    # Let the controller settle this long after the first measurement before autostart [s].
    start_delay_s: float = field(default=1.0, metadata={"check": non_negative})
    status_hz: float = field(default=5.0, metadata={"check": positive})
    progress_period_s: float = field(default=2.0, metadata={"check": positive})
    results_dir: str = "results"          # relative to the working directory of `umarm up`
    reach_tolerance_mm: float = field(default=1.0, metadata={"check": positive})
    exit_when_done: bool = False          # stop the node when the mission ends (bench, CI)
    # Wind-down on a critical air or battery level: the stow pose (absolute, base frame [m], or
    # an offset from the mission's home; neither: home itself, the hanging pose the arm starts
    # from, safe to vent from), how close and how long to wait for it, then the E-stop.
    wind_down: bool = True
    stow_p_m: tuple[float, ...] | None = None
    stow_offset_m: tuple[float, ...] | None = None
    stow_tolerance_mm: float = field(default=5.0, metadata={"check": positive})
    stow_settle_s: float = field(default=0.3, metadata={"check": non_negative})
    stow_timeout_s: float = field(default=8.0, metadata={"check": positive})
    estop_after_stow: bool = True
    # cmd/stiffness and cmd/gripper are one-shot and go out on droppable publishers: while a
    # mission runs they are repeated this often [s], so one lost under congestion (or sent
    # before the controller came up) costs at most this long. Both are idempotent.
    oneshot_repeat_s: float = field(default=1.0, metadata={"check": positive})
    # An autostart after the node died mid-mission (the launcher restarted it) takes the home of
    # the interrupted run -- same mission file, same robot, its results stream never ended -- so
    # the mission's targets stay where they were in the world instead of moving with wherever
    # the arm was when it died (a 0.25 m step offset from a displaced home can be out of reach).
    autostart_resume_home: bool = True
    # A mission with frame = "world": the held target is re-sent, turned by the base's rotation
    # since the start, this often [Hz]; state/base older than world_stale_s stops the mission
    # turning targets (they stay where they last were) and says so.
    trigger: dict = field(default_factory=dict)           # TriggerParams: the rig's button
    world_hz: float = field(default=30.0, metadata={"check": positive})
    world_stale_s: float = field(default=0.2, metadata={"check": positive})


def find_mission(name: str, base_file: Path) -> Path:
    """A mission given by name (deploy/missions/<name>.toml) or path (absolute, or relative to
    the working directory or the profile)."""
    if not name:
        raise ConfigError(base_file, "mission", "no mission given")
    p = Path(name)
    if p.suffix != ".toml" and "/" not in name:
        return deploy_dir() / "missions" / f"{name}.toml"
    if p.is_absolute() or p.exists():
        return p.resolve()
    return resolve(base_file, name)


def summarize(res: dict) -> str:
    """One line of a finished step's metrics, for the log and the status message."""
    keys = [("settle_s", "settle {:.2f} s"), ("steady_mm", "steady {:.2f} mm"),
            ("final_mm", "final {:.2f} mm"), ("mean_mm", "mean {:.2f} mm"), ("max_mm", "max {:.2f} mm"),
            ("lag_ms", "lag {:.0f} ms"), ("waypoints_reached", "reached {}")]
    parts = [fmt.format(res[k]) for k, fmt in keys if res.get(k) is not None]
    if res.get("kind") == "step_response" and res.get("settle_s", 0) is None:
        parts.insert(0, "did not settle")
    return f"step {res['step']} {res['kind']} done" + (": " + ", ".join(parts) if parts else "")


def _git_commit() -> str:
    try:
        # The checkout this code runs from, if it is one (an installed wheel has no commit).
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                              text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _sha(path: Path) -> str:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    except OSError:
        return ""


def spine_heading_rad(r_wb: np.ndarray) -> float:
    """The heading of the spine (the base frame's -z: the way the inchworm crawls) in the
    IMU's world, about its vertical [rad]."""
    v = -r_wb[:, 2]
    return math.atan2(float(v[1]), float(v[0]))


class MissionNode:
    """The mission runner on a Zenoh session: its state as attributes, one method per input."""

    def __init__(self, ctx: NodeContext) -> None:
        self.ctx = ctx
        self.p = p = ctx.parse_params(MissionNodeParams)
        self.arm = ctx.arm
        self.solver = Solver(self.arm)
        self.node = node = Node(ctx)
        self.log = node.log
        self.pub_ee = node.publisher(ToolCommand)
        self.pub_stiff = node.publisher(StiffnessCommand, express=False)
        self.pub_drive = node.publisher(DriveCommand)
        self.pub_grip = node.publisher(GripperCommand, express=False)
        self.pub_status = node.publisher(MissionStatus, express=False)
        self.runner: MissionRunner | None = None
        self.tool: np.ndarray | None = None        # latest valid tool position [m]
        self.t_first: float | None = None          # wall time of the first valid tool sample [s]
        self.last_step = -1
        self.last_progress = 0.0
        self.estop = False
        self.timer: int | None = None
        self.written = False
        self.message = ""                          # the last event, kept in the idle status
        self.gave_up = False
        self.ack_id, self.ack_ok = 0, True          # the last mission/cmd handled, and how
        self.links: dict[str, bool] = {}            # other hosts: link up?
        self.t_start = self.now()
        self.results: ResultsWriter | None = None
        self.tank: TankState | None = None
        self.battery: BatteryState | None = None
        self.levels = {"air": "unknown", "battery": "unknown"}
        self.estop_rid = 0                          # our own engage after a stow, until acked
        self.pub_estop = node.publisher(EStop, express=False)
        node.subscribe(TankState, self.on_tank)
        node.subscribe(BatteryState, self.on_battery)
        node.subscribe(BusStatus, self.on_bus)
        node.on_close(self.on_shutdown)
        self.last_stiffness: np.ndarray | None = None
        self.last_gripper: float | None = None
        node.every(p.oneshot_repeat_s, self.repeat_oneshots)
        node.subscribe(ToolState, self.on_tool)
        self.r_wb: np.ndarray | None = None       # the base's orientation now (state/base)
        self.p_wb: np.ndarray | None = None       # ... and its position, when mocap gives one
        self.r_wb0: np.ndarray | None = None      # ... when a world-frame mission started
        self.r_bw_now = np.eye(3)
        self.t_base = -1.0
        self.target: np.ndarray | None = None     # the runner's last target (its step's frame)
        self.target_frame = "base"
        self.world_warned = False
        node.subscribe(BaseState, self.on_base)
        if self.arm.wand_id:
            node.subscribe(WandState, self.on_wand)
        # the posture a set_compliance step plans at: read then, so a 120 Hz stream neither
        # wakes this loop nor runs a handler per sample
        self.joints = node.subscribe(JointState, wake=False)
        self.compliance = None                    # the compliance model, made on first use
        node.every(1.0 / p.world_hz, self.world_tick)
        self.trigger = self._open_trigger(ctx)
        self.trigger_seen = 0
        if self.trigger is not None:
            node.every(0.02, self.poll_trigger)
            node.on_close(self.trigger.close)
        node.subscribe(MissionCommand, self.on_command, latest=False)
        node.subscribe(EStop, self.on_estop, latest=False)
        if len(ctx.profile.spec.hosts) > 1:
            node.subscribe(LinkStatus, self.on_link, key=ctx.key(LinkStatus, host=ctx.host))
        node.every(1.0 / p.status_hz, self.publish_status)
        if p.autostart:
            if not p.mission:
                raise ConfigError(ctx.profile.file, f"nodes.{ctx.name}.params.mission",
                                  "autostart needs a mission")
            # refuse a bad file at once, before waiting for the arm
            m0 = load_mission(find_mission(p.mission, ctx.profile.file), n_joints=self.arm.n_joints)
            self.autostart_frame = "world" if m0.uses_world else "base"
            node.after(0.1, self.autostart)

    @staticmethod
    def now() -> float:
        # Mission time runs on the monotonic clock: an NTP step of the wall clock must not jump
        # a trace's target along its path, end a wait early or freeze the mission.
        return time.monotonic()

    @classmethod
    def mono_of_wall_ns(cls, t_wall_ns: int) -> float:
        """A measurement's wall-clock stamp [ns] as mission-clock time [s]: now minus its age, so
        a step compares it with the target it had then (the stamps are wall time, across hosts)."""
        return cls.now() - (time.time_ns() - t_wall_ns) * 1e-9

    # --- starting and running ----------------------------------------------------------------
    def start(self, path: str, *, resume_home: bool = False) -> bool:
        """Load, check and start a mission; False (said in the log and the status) if refused.
        ``resume_home``: home from an interrupted run of the same mission, if there is one."""
        r = self.runner
        if r is not None and not r.finished:
            return self.refuse(f"mission {r.mission.name} is running; abort it first")
        if self.estop:
            return self.refuse(f"refusing to start {path}: E-stop latched (umarm estop --reset)")
        if self.tool is None:
            return self.refuse(f"refusing to start {path}: no valid tool measurement (state/ee) yet")
        down = [h for h, up in self.links.items() if not up]
        if down:
            return self.refuse(f"refusing to start {path}: the link to {', '.join(down)} is down")
        tool = self.tool
        try:
            m: Mission = load_mission(find_mission(path, self.ctx.profile.file), n_joints=self.arm.n_joints)
            if resume_home:
                prev = interrupted_run(Path(self.p.results_dir).expanduser(), m.name, _sha(m.file),
                                       self.ctx.robot)
                if prev is not None:
                    tool = np.asarray(prev["header"]["config"]["home_m"], dtype=float)
                    self.log.warning("mission %s: an earlier run died mid-mission (%s, %d steps on disk): "
                                     "keeping its home %s m", m.name, prev["path"].name,
                                     len(prev["steps"]), np.round(tool, 4).tolist())
            check_window(m, self.arm)
            check_reachable(m, self.solver, tool, self.p.reach_tolerance_mm / 1e3)
        except ConfigError as e:
            return self.refuse(f"refused, nothing moved: {e}")
        if m.uses_world:
            if not self.base_fresh():
                return self.refuse(f"refusing to start {m.name}: it has world-frame targets and there is "
                                   "no fresh state/base (is the imu node running and aligned?)")
            # the world frame: the base as it is now (its yaw is the IMU filter's own)
            self.r_wb0, self.r_bw_now, self.world_warned = self.r_wb.copy(), self.r_wb.T.copy(), False
        else:
            self.r_wb0 = None
        self.target = None
        bus = self.arm.spec.bus
        gaits = None
        if m.rig is not None:
            from ..arm.inchworm import load_inchworm
            from ..inchworm.gait import Gait

            rig = load_inchworm(m.rig, self.arm)

            def gaits(name: str, period_s: float, mirror: bool) -> Gait:
                return Gait(self.arm, rig.gait(name), period_s, mirror=mirror)
        runner = MissionRunner(m, n_joints=self.arm.n_joints, gripper_open_deg=bus.gripper_open_deg,
                               gripper_close_deg=bus.gripper_close_deg, gaits=gaits,
                               planner=self.plan_compliance, pairs=self.arm.pairs)
        runner.direction_to_base = self.direction_to_base
        runner.wand_id = self.arm.wand_id
        runner.head_pose = self.head_pose
        runner.posture = self.posture
        self.runner, self.last_step, self.written, self.message = runner, -1, False, ""
        self.last_stiffness, self.last_gripper = None, None
        try:
            self.results = ResultsWriter(Path(self.p.results_dir).expanduser(), m.name,
                                         {"mission": m.name, **self.config(runner, tool)})
        except OSError as e:
            self.runner = None
            return self.refuse(f"refusing to start {m.name}: cannot write results to "
                               f"{self.p.results_dir} ({e})")
        runner.on_step_done = self.on_step_done
        self.emit(runner.start(self.now(), tool))
        self.log.info("mission %s started: %d steps, about %.0f s (home %s m)", m.name, len(m.steps),
                      runner.status(self.now())["eta_s"], np.round(tool, 4).tolist())
        if self.timer is None:
            self.timer = self.node.every(1.0 / m.rate_hz, self.tick)
        return True

    def refuse(self, why: str) -> bool:
        self.log.error("mission %s", why)
        self.message = why
        return False

    def emit(self, out) -> None:
        t = time.time_ns()
        if out.stiffness_kpa is not None:
            self.last_stiffness = np.asarray(out.stiffness_kpa, dtype=float)
            self.pub_stiff.put(StiffnessCommand(p_antg_kpa=self.last_stiffness, t_meas_ns=t))
        if out.gripper_deg is not None:
            self.last_gripper = float(out.gripper_deg)
            self.pub_grip.put(GripperCommand(angle_deg=self.last_gripper, t_meas_ns=t))
        if out.drive is not None:
            n = self.arm.n_joints
            self.pub_drive.put(DriveCommand(
                mode=out.drive, t_meas_ns=t,
                q_rad=out.drive_q_rad if out.drive_q_rad is not None else np.zeros(n),
                p_kpa=out.drive_p_kpa if out.drive_p_kpa is not None else np.zeros(self.arm.n_actuators)))
        if out.tool_target_m is not None:
            r = self.runner
            self.target = np.asarray(out.tool_target_m, dtype=float)
            self.target_frame = r.mission.frame_of(r.index) if r is not None else "base"
            self.pub_ee.put(ToolCommand(p_m=self.to_base(self.target), t_meas_ns=t))

    # --- the operator's trigger ----------------------------------------------------------------
    def _open_trigger(self, ctx: NodeContext):
        key, file = f"nodes.{ctx.name}.params.trigger", ctx.profile.file
        tp = parse(TriggerParams, self.p.trigger, file=file, key=key)
        if tp.source == "gpio" and (not tp.chip or tp.line < 0):
            raise ConfigError(file, f"{key}.chip", "a GPIO trigger needs chip (\"/dev/gpiochip0\") and line")
        if tp.source == "socket" and not tp.socket:
            raise ConfigError(file, f"{key}.socket", "the simulator's button socket")
        try:
            return open_trigger(tp)
        except ImportError as e:
            raise ConfigError(file, f"{key}.source", f"the GPIO trigger needs libgpiod's binding ({e}): "
                              "pip install 'umarm[onboard]'") from e
        except OSError as e:
            raise ConfigError(file, f"{key}.chip", f"cannot request line {tp.line} of {tp.chip}: {e}") from e

    def poll_trigger(self) -> None:
        n = self.trigger.presses
        while self.trigger_seen < n:
            self.trigger_seen += 1
            self.press("the rig's button")

    def press(self, source: str) -> bool:
        r = self.runner
        if r is not None and r.state == "running" and r.trigger():
            self.log.info("trigger (%s): %s done", source, r.waiting_for or "the wait")
            return True
        self.log.info("trigger (%s): nothing is waiting for it", source)
        return False

    # --- set_compliance ----------------------------------------------------------------------
    def posture(self) -> np.ndarray | None:
        """The latest measured posture [rad] with every joint valid, or None."""
        m = self.joints.last
        if m is None or not np.all(m.valid) or not np.all(np.isfinite(m.q_rad)):
            return None
        return np.asarray(m.q_rad, dtype=float)

    def plan_compliance(self, q_rad: np.ndarray, goal, p_antg0_kpa: float | None,
                        p_antg_min_kpa: float = 0.0):
        """The stiffness planner at ``q_rad`` (gravity from the base's measured orientation
        when there is one), started from ``p_antg0_kpa``, or the stiffness in force."""
        from ..arm.compliance import ComplianceModel
        from ..arm.stiffness_plan import plan_stiffness

        if self.compliance is None:
            self.compliance = ComplianceModel(self.arm)
        self.compliance.set_base_rotation(self.r_wb if self.base_fresh() else None)
        r = self.runner
        if p_antg0_kpa is not None:
            a0 = np.full(self.arm.n_joints, float(p_antg0_kpa))
        elif r is not None and r.stiffness is not None:
            a0 = np.asarray(r.stiffness, dtype=float)
        else:
            a0 = np.asarray(self.arm.p_antg_kpa, dtype=float)
        plan = plan_stiffness(self.compliance, q_rad, goal, p_antg0_kpa=a0, p_antg_min_kpa=p_antg_min_kpa)
        what = (f"ratio {plan.ratio_achieved:.2f} ({goal.mode} x{goal.ratio:g} asked)"
                if goal.mode != "target" else f"target error {plan.target_err_frac:.1%}")
        self.log.info("set_compliance: %s, p_antg %s kPa, %d iterations%s", what,
                      np.round(plan.p_antg_kpa).astype(int).tolist(), plan.iterations,
                      "" if plan.feasible else f" (pressures {plan.window_violation_kpa:.1f} kPa outside "
                      "the window: the bridge clamps them)")
        return plan

    def direction_to_base(self, d: np.ndarray, frame: str) -> np.ndarray:
        """A direction in ``frame`` ("base", or "world": the base as it was at the start) in the
        base frame as it is now (rotation only)."""
        if frame != "world" or self.r_wb0 is None:
            return d
        r_bw = self.r_wb.T if self.base_fresh() else self.r_bw_now
        return r_bw @ (self.r_wb0 @ d)

    # --- the world frame ---------------------------------------------------------------------
    def on_base(self, m: BaseState) -> None:
        if m.health == "ok" and m.q_world_base_wxyz is not None:
            self.r_wb = matrix_from_quat_wxyz(m.q_world_base_wxyz)
            self.p_wb = None if m.p_world_m is None else np.array(m.p_world_m)
            self.t_base = time.monotonic()

    def head_pose(self) -> tuple[np.ndarray, float] | None:
        """The head (the tool point) on the floor, (x, y) [m] in state/base's world, and the
        heading from the base to it [rad]; None without a fresh base position or a tool."""
        if self.p_wb is None or not self.base_fresh() or self.tool is None:
            return None
        v = self.r_wb @ self.tool
        return (self.p_wb + v)[:2], math.atan2(float(v[1]), float(v[0]))

    def base_fresh(self) -> bool:
        return self.r_wb is not None and time.monotonic() - self.t_base <= self.p.world_stale_s

    def to_base(self, p_m: np.ndarray) -> np.ndarray:
        """A mission target (mission frame) as the base-frame target to command now."""
        r = self.runner
        if r is None or self.target_frame != "world" or self.r_wb0 is None:
            return p_m
        if self.base_fresh():
            self.r_bw_now = self.r_wb.T
        elif self.world_warned is False:
            self.world_warned = True
            self.log.warning("world frame: state/base is stale: targets stay turned as they last were")
        # the world point the target was at the start, seen from the base as it is now: the base
        # turned (and, about the wearer's pivot, moved) since
        c = np.asarray(r.mission.world_pivot_m, dtype=float)
        return c + self.r_bw_now @ (self.r_wb0 @ (p_m - c))

    def world_tick(self) -> None:
        r = self.runner
        if r is None or r.finished or self.target_frame != "world" or self.target is None:
            return
        if r.state == "running":
            self.pub_ee.put(ToolCommand(p_m=self.to_base(self.target), t_meas_ns=time.time_ns()))

    def repeat_oneshots(self) -> None:
        r = self.runner
        if r is None or r.state != "running":
            return
        t = time.time_ns()
        if self.last_stiffness is not None:
            self.pub_stiff.put(StiffnessCommand(p_antg_kpa=self.last_stiffness, t_meas_ns=t))
        if self.last_gripper is not None:
            self.pub_grip.put(GripperCommand(angle_deg=self.last_gripper, t_meas_ns=t))

    def tick(self) -> None:
        r = self.runner
        if r is None:
            return
        if not r.finished:
            n_results = len(r.results)
            r.heading_rad = spine_heading_rad(self.r_wb) if self.base_fresh() else None
            self.emit(r.tick(self.now()))
            if len(r.results) > n_results:
                summary = summarize(r.public_results()[-1])
                self.log.info("%s", summary)
                self.publish_status(message=summary)
            if r.index != self.last_step and r.index < len(r.mission.steps) and not r.finished:
                self.last_step = r.index
                st = r.status(self.now())
                self.log.info("step %d/%d: %s (elapsed %.1f s, ETA %.1f s)", st["step"], st["n_steps"],
                              st["step_kind"], st["elapsed_s"], st["eta_s"])
            if self.now() - self.last_progress >= self.p.progress_period_s:
                self.last_progress = self.now()
                st = r.status(self.now())
                self.log.info("progress: step %d/%d %s, %.1f s elapsed, ETA %.1f s", st["step"],
                              st["n_steps"], st["step_kind"], st["elapsed_s"], st["eta_s"])
        if r.finished and not self.written:
            self.written = True
            self.write_results(r)
            if r.wind_down_reason:
                self.engage_after_stow()
            if self.p.exit_when_done:
                self.node.after(0.5, self.node.stop)

    def config(self, r: MissionRunner, home_m) -> dict:
        ctx, arm = self.ctx, self.arm
        return {"config": {
            "mission_file": str(r.mission.file), "mission_sha256": _sha(r.mission.file),
            "mission_text": r.mission.file.read_text() if r.mission.file.exists() else "",
            "profile_file": str(ctx.profile.file), "profile_sha256": _sha(ctx.profile.file),
            "arm_file": str(arm.file), "arm_sha256": _sha(arm.file), "git_commit": _git_commit(),
            "home_m": np.asarray(home_m, dtype=float).tolist(), "robot": ctx.robot}}

    def on_step_done(self, record: dict) -> None:
        if self.results is None:
            return
        try:
            self.results.step(record)
        except OSError as e:                     # a full disk must not stop the arm's mission
            self.log.error("results stream %s: %s (%d step(s) waiting, written in order once there "
                           "is room; the summary at the end still tries)", self.results.stream_path, e,
                           self.results.pending)

    def write_results(self, r: MissionRunner) -> None:
        doc = {"mission": r.mission.name, "state": r.state, "message": r.message,
               "wound_down": r.wind_down_reason or None, "stowed": r.stowed,
               "steps_total": r.steps_done, "steps": r.public_results(),
               **self.config(r, r.home_m)}
        if self.results is None:
            return
        try:
            path = self.results.finish(doc)
        except OSError as e:
            self.log.error("mission %s %s: %s; results NOT written (%s); the steps finished are in %s",
                           r.mission.name, r.state, r.message, e, self.results.stream_path)
        else:
            self.log.info("mission %s %s: %s; results in %s", r.mission.name, r.state, r.message, path)
        self.publish_status()

    def on_shutdown(self) -> None:
        """The node is stopping (SIGTERM, Ctrl-C) with a mission on: it ends aborted, on disk."""
        r = self.runner
        if r is None or self.written:
            return
        if not r.finished:
            r.abort("shutdown: the mission node was stopped")
        self.written = True
        self.write_results(r)

    def publish_status(self, message: str | None = None) -> None:
        # with no mission running, the last event (a refusal) stays in the status
        if message:
            self.message = message
        r = self.runner
        if r is None:
            self.pub_status.put(MissionStatus(mission="", state="idle", step=0, n_steps=0, step_kind="",
                                              elapsed_s=0.0, eta_s=0.0, message=self.message,
                                              ack_id=self.ack_id, ack_ok=self.ack_ok,
                                              **self.supply_fields(), t_meas_ns=time.time_ns()))
            return
        st = r.status(self.now())
        if message or not self.ack_ok:
            st["message"] = message or self.message
        elif r.waiting_for:
            st["message"] = f"waiting for {r.waiting_for}: the rig's button or `umarm mission next`"
        self.pub_status.put(MissionStatus(**st, ack_id=self.ack_id, ack_ok=self.ack_ok,
                                          **self.supply_fields(), t_meas_ns=time.time_ns()))

    # --- inputs ----------------------------------------------------------------------------
    def on_tool(self, m: ToolState) -> None:
        if not m.valid:
            return
        self.tool = np.array(m.p_m)
        if self.t_first is None:
            self.t_first = self.now()
        if self.runner is not None:
            self.runner.observe(self.mono_of_wall_ns(m.t_meas_ns), m.p_m)

    def on_wand(self, m: WandState) -> None:
        if self.runner is not None:
            self.runner.on_wand(self.mono_of_wall_ns(m.t_meas_ns), m.p_m, m.tracked)

    def on_command(self, m: MissionCommand) -> None:
        if m.request_id and m.request_id == self.ack_id:
            self.publish_status()               # a repeat of a request already handled
            return
        r = self.runner
        ok = True
        if m.action == "start":
            ok = self.start(m.mission or self.p.mission)
        elif r is None or r.finished:
            ok = self.refuse(f"no running mission to {m.action}")
        elif m.action == "pause":
            r.pause(self.now())
            self.message = "paused by the operator"
            self.log.info("mission paused by the operator")
        elif m.action == "resume":
            down = [h for h, up in self.links.items() if not up]
            if down:
                ok = self.refuse(f"not resuming: the link to {', '.join(down)} is still down")
            else:
                r.resume(self.now())
                self.message = "resumed by the operator"
                self.log.info("mission resumed by the operator")
        elif m.action == "abort":
            r.abort("operator")
            self.log.warning("mission aborted by the operator")
        elif m.action == "next":
            if not r.waiting_for or r.state != "running":
                ok = self.refuse("nothing is waiting for the trigger (no wait_for step running)")
            else:
                ok = self.press("umarm mission next")
        if m.request_id:
            self.ack_id, self.ack_ok = m.request_id, ok
        self.publish_status()

    def on_link(self, m: LinkStatus) -> None:
        """A lost link to another host pauses the running mission (the arm holds under the
        controller, onboard or not); its return resumes nothing by itself."""
        for i, host in enumerate(m.peers):
            up = bool(m.alive[i])
            before = self.links.get(host)
            self.links[host] = up
            if before is None or before == up:
                continue
            r = self.runner
            if not up:
                self.log.warning("link to %s LOST", host)
                if r is not None and not r.finished and r.state == "running":
                    r.pause(self.now())
                    self.message = f"paused: the link to {host} was lost"
                    self.log.warning("mission %s paused: the link to %s was lost", r.mission.name, host)
                    self.publish_status()
            else:
                self.log.info("link to %s back%s", host, "; the mission stays paused until "
                              "`umarm mission resume`" if r is not None and r.state == "paused" else "")

    # --- air and battery -------------------------------------------------------------------
    def supply_fields(self) -> dict:
        out: dict = {}
        t, b = self.tank, self.battery
        if t is not None and t.remaining_s is not None:
            out["air_remaining_s"] = t.remaining_s
            out["air_remaining_sigma_s"] = t.remaining_sigma_s
            interval = self.waypoint_interval_s()
            if interval:
                out["waypoints_left"] = t.remaining_s / interval
                if t.remaining_sigma_s is not None:
                    out["waypoints_left_sigma"] = t.remaining_sigma_s / interval
        if b is not None and b.remaining_s is not None:
            out["battery_remaining_s"] = b.remaining_s
        known = [v for v in self.levels.values() if v != "unknown"]
        order = ("ok", "low", "critical")
        out["supply_level"] = max(known, key=order.index) if known else "unknown"
        return out

    def waypoint_interval_s(self) -> float | None:
        """The running mission's waypoint interval [s] (its tour's), if it has one."""
        r = self.runner
        if r is None:
            return None
        for st in r.mission.steps:
            if getattr(st, "kind", "") == "waypoint_tour":
                return float(st.interval_s)
        return None

    def on_tank(self, m: TankState) -> None:
        self.tank = m
        self.on_level("air", m.level, f"air {m.level}: "
                      + (f"{m.remaining_s:.0f} s left" if m.remaining_s is not None else
                         f"{(m.usable_kg or 0) * 1e3:.0f} g usable"))

    def on_battery(self, m: BatteryState) -> None:
        self.battery = m
        self.on_level("battery", m.level, f"battery {m.level}: "
                      + (f"{m.remaining_s:.0f} s left" if m.remaining_s is not None else
                         f"{(m.soc or 0) * 100:.0f} % charge"))

    def on_level(self, what: str, level: str, text: str) -> None:
        before = self.levels[what]
        self.levels[what] = level
        if level == before or level in ("ok", "unknown"):
            return
        r = self.runner
        running = r is not None and not r.finished
        if level == "low":
            self.log.warning("%s%s", text.upper()[:len(what) + 4] + text[len(what) + 4:],
                             "; the mission goes on" if running else "")
            self.publish_status(message=f"WARNING {text}")
            return
        if not running or not self.p.wind_down:
            self.log.error("%s%s", text, "" if running else " (no mission running)")
            self.publish_status(message=f"CRITICAL {text}")
            return
        stow = MoveTo(kind="move_to", p_m=self.p.stow_p_m,
                      offset_m=self.p.stow_offset_m if self.p.stow_p_m is None else None,
                      tolerance_mm=self.p.stow_tolerance_mm, settle_s=self.p.stow_settle_s,
                      timeout_s=self.p.stow_timeout_s)
        if r.wind_down(self.now(), f"{what} critical", stow):
            self.log.error("%s: winding the mission down (finish the step, stow, stop)", text)
            self.publish_status(message=f"CRITICAL {text}: winding down")

    def engage_after_stow(self) -> None:
        """The stop sequence after a wind-down: engage, repeated until a bridge says it acted."""
        if not self.p.estop_after_stow:
            return
        import secrets
        self.estop_rid = secrets.randbits(31) or 1
        self.estop_tries = 0
        self._send_estop()

    def _send_estop(self) -> None:
        if not self.estop_rid:
            return
        r = self.runner
        reason = f"mission {r.mission.name if r else ''}: {r.wind_down_reason if r else ''}, stowed"
        self.pub_estop.put(EStop(action="engage", reason=reason, request_id=self.estop_rid,
                                 t_meas_ns=time.time_ns()))
        self.estop_tries += 1
        if self.estop_tries == 1:
            self.log.warning("E-stop engaged after the stow (%s): the bridge runs its stop sequence", reason)
        if self.estop_tries < 40:
            self.node.after(0.25, self._send_estop)
        else:
            self.log.error("no bridge acknowledged the E-stop after the stow in 10 s: the arm may still "
                           "be pressurised; use `umarm estop` or the physical E-stop")

    def on_bus(self, m: BusStatus) -> None:
        if self.estop_rid and m.estop_ack_id == self.estop_rid and m.estop:
            self.log.info("the bridge acknowledged the E-stop after the stow (mode %s)", m.mode)
            self.estop_rid = 0

    def on_estop(self, m: EStop) -> None:
        self.estop = m.action == "engage"
        r = self.runner
        if m.action == "engage" and r is not None and not r.finished:
            r.abort(f"E-stop ({m.reason})")
            self.log.warning("mission aborted: E-stop (%s)", m.reason)

    def autostart(self) -> None:
        p = self.p
        if self.runner is not None or self.gave_up:
            return
        if self.t_first is not None and self.now() - self.t_first >= p.start_delay_s and not (
                self.autostart_frame == "world" and not self.base_fresh()):
            self.start(p.mission, resume_home=p.autostart_resume_home)
            if self.runner is None and p.exit_when_done:
                self.node.stop()
            return
        if self.now() - self.t_start > p.start_timeout_s:
            world = self.autostart_frame == "world"
            self.log.error("autostart of %s gave up: no valid tool measurement%s in %.0f s", p.mission,
                           " and state/base (a world-frame mission)" if world else "", p.start_timeout_s)
            self.gave_up = True
            if p.exit_when_done:
                self.node.stop()
            return
        self.node.after(0.1, self.autostart)

    def run(self) -> int:
        self.node.run()
        r = self.runner
        return 0 if (not r or r.state == "done") else 3


def check(ctx: NodeContext) -> list[str]:
    """``umarm up --check``: the parameters, and the default mission file loads."""
    p = ctx.parse_params(MissionNodeParams)
    if p.mission:
        load_mission(find_mission(p.mission, ctx.profile.file), n_joints=ctx.arm.n_joints)
    elif p.autostart:
        raise ConfigError(ctx.profile.file, f"nodes.{ctx.name}.params.mission", "autostart needs a mission")
    return []


def run(ctx: NodeContext) -> int:
    return MissionNode(ctx).run()


main = main_for(run)

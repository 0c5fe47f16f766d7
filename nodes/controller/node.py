"""The controller node: ``state/joints`` -> ``cmd/pressures``, event-driven at the state rate.

Inputs: ``state/joints`` (latest only), ``cmd/joints`` (references), ``cmd/stiffness``
(p_antg per joint), ``safety/estop`` (every sample), ``cmd/drive`` (a mission step driving
directly: while one is fresh its joint references replace ``cmd/joints``, or its open-loop
setpoints are passed on -- clamped to [p_min, p_max] -- in place of the PID's, which restarts
from the measured posture afterwards). Output: ``cmd/pressures`` on each usable
state sample, and ``control/status`` at ``status_hz``. A timer marks the state stale after
``stale_s``: the controller then holds (publishes nothing, integrators frozen), and the
bridge's watchdog takes the arm to its safe state if that lasts.

The gravity feedforward is computed *after* the command is published (``FF_AFTER_S`` after
it, at most every ``feedforward_period_s``), from the same measurement, and used on the next
sample (one frame, 8 ms, of delay, which the posture it is computed at leads by:
``JointController.q_ff_rad``).
"""

from __future__ import annotations

import time

import numpy as np

from schemas import (
    BaseState,
    BusStatus,
    ControllerStatus,
    DriveCommand,
    EStop,
    JointCommand,
    JointState,
    PressureCommand,
    StiffnessCommand,
)

from ..arm.rotations import matrix_from_quat_wxyz
from ..live_params import LiveParams
from ..runtime import Node, NodeContext, main_for
from .engine import ControllerParams, JointController
from .feedforward import GravityFeedforward

# What `umarm param set` may change while the loop runs: the gains (the paper's x1 / x0.5 / x0.1
# sweep without a restart), the feedforward switch, filters and stale times. The mapping, the
# payload (baked into the feedforward model), the deadband, the gain backoff (`adapt`) and the
# mount need a restart.
# The feedforward waits this long after the command it follows [s]: in a composed process
# (nodes/compose.py) its ~0.1-0.2 ms of Python would otherwise hold the interpreter lock while the
# bridge, beside it, writes that command. A frame is 8.3 ms; the term is used on the next one.
FF_AFTER_S = 0.002

LIVE_PARAMS = ("k_p", "k_i", "k_d", "scale", "gain", "feedforward", "feedforward_period_s", "stale_s",
               "bus_stale_s", "max_dt_s", "q_cutoff_hz", "dq_cutoff_hz", "base_stale_s", "schedule_exponent",
               "schedule_min")


def joint_stiffness_at_rest(arm, p: ControllerParams):
    """The gain schedule's model: each joint's stiffness [N m/rad] at rest (q = 0) for a
    co-contraction per joint, from the McKibben model and gravity with the profile's payload
    and mount (nodes/arm/compliance.py)."""
    from ..arm.compliance import ComplianceModel, joint_stiffness_nm_rad

    post = ComplianceModel(arm, payload_kg=p.payload_kg, mount_rpy_rad=p.mount_rpy_rad).posture(
        np.zeros(arm.n_joints))
    pairs = arm.pairs

    def k_jj(p_antg_kpa: np.ndarray) -> np.ndarray:
        p_kpa = np.zeros(arm.n_actuators)
        p_kpa[pairs[:, 0]] = p_antg_kpa
        p_kpa[pairs[:, 1]] = p_antg_kpa
        return np.diag(joint_stiffness_nm_rad(post, p_kpa))
    return k_jj


class ControllerNode:
    """The controller engine on a Zenoh session: its state as attributes, one method per input."""

    def __init__(self, ctx: NodeContext) -> None:
        self.p = p = ctx.parse_params(ControllerParams)
        arm = ctx.arm
        self.ff_model = GravityFeedforward(arm, payload_kg=p.payload_kg, mount_rpy_rad=p.mount_rpy_rad)
        self.u_ff = np.zeros(arm.n_joints)        # the feedforward of the previous sample
        self.q_ff = np.zeros(arm.n_joints)        # the posture it is computed for next
        self.ff_timer: int | None = None
        self.t_ff = -np.inf                        # when it was last computed (monotonic s)
        self.ctl = JointController(arm, p, feedforward=lambda q, p_antg: self.u_ff,
                                   stiffness=joint_stiffness_at_rest(arm, p))
        self.estopped = False
        self.bus_mode = ""
        # The bridge cannot apply our commands (vented, E-stop, or its status lost -- the link to
        # its host cut): publish nothing and keep no integrator running; start again from the
        # measured posture once it can.
        self.bridge_blocked = "no bus/status from the bridge yet" if p.wait_for_bridge else ""
        self.node = node = Node(ctx)
        self.log = node.log
        self.pub = node.publisher(PressureCommand)
        self.status_pub = node.publisher(ControllerStatus, express=False)
        self.state_sub = node.subscribe(JointState, self.on_state)
        node.subscribe(JointCommand, self.on_command)
        self.drive_sub = node.subscribe(DriveCommand, self.on_drive)
        self.driving = ""                  # what drives the arm from cmd/drive ("": cmd/joints)
        self.t_base = -1.0
        if p.base_orientation == "measured":
            node.subscribe(BaseState, self.on_base)
            node.every(p.base_stale_s, self.check_base)
        node.subscribe(StiffnessCommand, self.on_stiffness, latest=False)
        node.subscribe(EStop, self.on_estop, latest=False)
        self.bus_sub = node.subscribe(BusStatus, self.on_bus)
        node.every(p.stale_s / 2, self.check_stale)
        node.every(1.0 / p.status_hz, self.publish_status)
        self.log.info("controller: gain %.2f, mapping %s, feedforward %s", p.gain, p.mapping,
                      "on" if self.ctl.feedforward_on else "off")
        LiveParams(node, ControllerParams, p, self.apply_params, live=LIVE_PARAMS, check=self.check_params)

    # --- live parameters (umarm param set controller KEY VALUE) ---------------------------------
    def check_params(self, new: ControllerParams) -> str | None:
        try:
            JointController(self.ctl.arm, new)          # the per-joint lists' sizes, as at start
        except ValueError as e:
            return str(e)
        return None

    def apply_params(self, new: ControllerParams) -> None:
        self.ctl.set_params(new)
        self.p = new

    def on_state(self, m: JointState) -> None:
        if self.estopped or self.bridge_blocked:
            return
        ctl = self.ctl
        if (time.time_ns() - m.t_meas_ns) / 1e9 > self.p.stale_s:
            # arrived, but measured too long ago (a stalled estimator or network): not a state
            # to act on
            ctl.mark_stale()
            return
        drive = self._drive()
        if drive is not None and drive.mode == "pressures":
            arm = self.ctl.arm
            p_kpa = np.clip(drive.p_kpa, arm.p_min_kpa, arm.p_max_kpa)
            self.pub.put(PressureCommand(p_kpa=p_kpa, t_meas_ns=m.t_meas_ns))
            return
        backoffs = ctl.adapt.backoffs
        out = ctl.step(m.q_rad, m.dq_rad_s, m.valid, m.t_meas_ns / 1e9)
        if out is not None:
            self.pub.put(PressureCommand(p_kpa=out, t_meas_ns=m.t_meas_ns))
        ctl.finish_step()                                     # the backoff, after the command
        if out is None:
            return
        if ctl.adapt.backoffs != backoffs:
            self.node.after(0.0, self.log_backoff)            # off the command's path
        if ctl.feedforward_on:
            self.q_ff = ctl.q_ff_rad
            if self.ff_timer is None:
                wait = self.t_ff + self.p.feedforward_period_s - time.monotonic()
                self.ff_timer = self.node.after(max(FF_AFTER_S, wait), self.update_ff)

    def log_backoff(self) -> None:
        a = self.ctl.adapt
        low = np.flatnonzero(a.factor < 1.0)
        self.log.warning("gain backoff %d: the arm swung at hold; joints %s now at %s of their gain "
                         "(a payload or a softer arm than the gains were tuned for; reset on stop)",
                         a.backoffs, low.tolist(), np.round(a.factor[low], 2).tolist())

    def update_ff(self) -> None:
        self.ff_timer = None
        self.t_ff = time.monotonic()
        self.u_ff = self.ff_model(self.q_ff, self.ctl.p_antg_kpa)

    def on_base(self, m: BaseState) -> None:
        if m.health != "ok" or m.q_world_base_wxyz is None:
            return
        if self.t_base < 0:
            self.log.info("feedforward: on the measured base orientation")
        self.ff_model.set_base_rotation(matrix_from_quat_wxyz(m.q_world_base_wxyz))
        self.t_base = time.monotonic()

    def check_base(self) -> None:
        if self.t_base >= 0 and time.monotonic() - self.t_base > self.p.base_stale_s:
            self.log.warning("feedforward: state/base lost for %.2f s: back on the fixed mount",
                             time.monotonic() - self.t_base)
            self.ff_model.set_base_rotation(None)
            self.t_base = -1.0

    def on_command(self, m: JointCommand) -> None:
        if self._drive() is None:           # a mission step drives: the IK's references wait
            self.ctl.set_joint_command(m.q_rad)

    def _drive(self) -> DriveCommand | None:
        """The mission's drive command if one is fresh; logs the changes of who drives."""
        d = self.drive_sub.last
        fresh = d is not None and self.drive_sub.age_s() <= DriveCommand.MAX_AGE_S
        mode = d.mode if fresh else ""
        if mode != self.driving:
            self.log.info("driven by the mission: %s" if mode else "driven by cmd/joints again%s",
                          mode or "")
            if mode != "joints":
                # the open loop takes over (the PID idle), or it ends: the PID starts again from
                # the measured posture, not from where it left off
                self.ctl.stop()
            self.driving = mode
        return d if fresh else None

    def on_drive(self, m: DriveCommand) -> None:
        if m.mode == "joints":
            self.ctl.set_joint_command(m.q_rad)
        self._drive()

    def on_stiffness(self, m: StiffnessCommand) -> None:
        before = self.ctl.p_antg_kpa.copy()
        self.ctl.set_stiffness(m.p_antg_kpa)
        if not np.array_equal(before, self.ctl.p_antg_kpa):     # the mission repeats it each second
            self.log.info("stiffness p_antg = %s kPa", np.round(self.ctl.p_antg_kpa, 1).tolist())

    def on_estop(self, m: EStop) -> None:
        if m.action == "engage":
            if not self.estopped:
                self.log.warning("E-stop engaged (%s): controller idle", m.reason)
            self.estopped = True
        else:
            if self.estopped:
                self.log.info("E-stop reset: the controller restarts from the measured posture")
            self.estopped = False
        self.ctl.stop()

    def on_bus(self, m: BusStatus) -> None:
        if m.mode == "safe" and self.bus_mode != "safe" and self.ctl.mode != "idle":
            # vented (commands were lost): the integrators and the ramp mean nothing now; with
            # rearm = "command" the next command re-arms it, from the measured posture
            self.log.warning("the bridge went safe: integrators reset")
            self.ctl.stop()
        self.bus_mode = m.mode
        self._set_blocked("the bridge is E-stopped" if m.mode == "estop" else
                          "the bridge is vented, waiting for `umarm estop --reset`"
                          if m.mode == "safe" and m.rearm_needed else "")

    def _set_blocked(self, why: str) -> None:
        if why and not self.bridge_blocked:
            self.log.warning("%s: not commanding (integrators reset; restart from the measured posture)", why)
            self.ctl.stop()
        elif not why and self.bridge_blocked:
            self.log.info("the bridge accepts commands again")
        self.bridge_blocked = why

    def check_stale(self) -> None:
        # bus/status comes at 10 Hz: once seen, its absence means the bridge (or the link to
        # its host) is gone, and commands would go nowhere
        if self.bus_sub.last is not None and self.bus_sub.age_s() > self.p.bus_stale_s:
            self._set_blocked(f"no bus/status for {self.bus_sub.age_s():.1f} s")
        age = self.state_sub.age_s()
        if age > self.p.stale_s:
            if self.ctl.mode == "run":
                self.log.warning("joint state stale (%.0f ms): holding", age * 1e3)
            self.ctl.mark_stale()

    def publish_status(self) -> None:
        ctl = self.ctl
        self.status_pub.put(ControllerStatus(mode=ctl.mode, q_ref_rad=ctl.pid.q_ref, u=ctl.u, gain=ctl.gain,
                                             feedforward=ctl.feedforward_on, t_meas_ns=time.time_ns()))

    def run(self) -> int:
        self.node.run()
        return 0


def check(ctx: NodeContext) -> list[str]:
    """``umarm up --check``: the controller's parameters (errors raise ConfigError)."""
    ctx.parse_params(ControllerParams)
    return []


def run(ctx: NodeContext) -> int:
    return ControllerNode(ctx).run()


main = main_for(run)

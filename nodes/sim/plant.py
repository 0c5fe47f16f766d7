"""The simulated arm: MuJoCo rigid-body dynamics driven by 24 pneumatic McKibben actuators.

One ``Plant`` is the ground truth of the simulator. The MuJoCo model comes from the arm
description (``nodes.arm.mjcf.build_spec``): 12 hinges with damping, dry friction and limits,
link masses, gravity with the base at its mount pose, an optional payload at the tool, and 24
spatial tendons between the actuator anchors. Each tendon carries one actuator whose force is
the McKibben tension of its chamber pressure at its current length.

Why tendon actuators with ``ctrl = tension``: MuJoCo computes the tendon moment arms and maps
the 24 forces to joint torques in C (no 24x12 Jacobian product in Python), and the braid's
friction enters as the actuator's velocity-dependent gain ``1 + c dL/dt``, which the
implicit-in-velocity integrator treats implicitly, so the damping stays stable at 1 ms even on
the light last piece. ``gear = -1`` makes a positive actuator force shorten the tendon, and the
force range ``[0, inf)`` means a tendon never pushes.

One tick (``params.tick_s``, 1 ms) is: for each MuJoCo substep, ``mj_step1`` (positions and
tendon lengths at the current state), chamber volumes and pressures at those lengths, tensions
into ``ctrl``, ``mj_step2`` (forces, integration); then the VEMA controllers and valve flows
(``Pneumatics.tick``), the tank draw (``AirSupply.draw``) and the clock. Tensions are thus
evaluated at the very state they act on (no one-step lag in the actuator stiffness).

The plant implements ``nodes.sim.device.VemaBank`` for the bus emulator and exposes readouts
(world frame for the mocap emulator, base frame for ground truth).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from schemas.messages import SimTruth

from ..arm.actuator import actuator_arrays
from ..arm.description import ArmDescription, MountSpec
from ..arm.inchworm import InchwormRig
from ..arm.mjcf import GripperGeometry, build_spec
from ..arm.rotations import (
    matrix_from_quat_wxyz,
    quat_mul_xyzw,
    quat_wxyz_from_rpy,
    wxyz_from_xyzw,
    xyzw_from_wxyz,
)
from ..errors import UmarmError
from .base_motion import BaseMotion
from .clock import SimClock
from .device import StopStep
from .inchworm import NOSLIP_ITERATIONS, SpikeFriction, add_rig
from .params import SimParams
from .pneumatics import MODE_EXHAUST, MODE_STANDBY, Pneumatics
from .tank import AirSupply

MAX_TENSION_N = 1.0e5     # the force range's upper end: far above any tension (~500 N at most)


class PlantUnstableError(UmarmError):
    """MuJoCo's integration blew up (a probe spring or parameters too stiff for the step).

    Attributes: ``t_sim_s`` (simulated time when detected), ``dof`` (MuJoCo's first bad dof).
    """

    def __init__(self, t_sim_s: float, dof: int) -> None:
        self.t_sim_s = t_sim_s
        self.dof = dof
        super().__init__(f"simulation unstable at t = {t_sim_s:.3f} s (dof {dof}); lower the probe "
                         "stiffness or raise params.substeps")


class Plant:
    """MuJoCo arm + VEMA pneumatics + air supply on a simulated clock. Implements ``VemaBank``."""

    def __init__(self, arm: ArmDescription, params: SimParams | None = None,
                 clock: SimClock | None = None, *, mount: MountSpec | None = None,
                 base_motion: BaseMotion | None = None, base_motion_start_s: float = 0.0,
                 gripper: GripperGeometry | None = None, screw_at_m=None, screw_holder: bool = False,
                 rig: InchwormRig | None = None, trailer: bool | None = None,
                 switch: bool | None = None) -> None:
        """``base_motion``: the wearer's motion, replayed on the simulated clock (forward, then
        backward, and so on: a file need not end where it began); the base is then a free body
        welded to it, so the arm feels its accelerations. None: the base is fixed at the mount.
        ``rig``: the inchworm on the floor (nodes/sim/inchworm.py): the base free at the rig's
        floor pose, legs, and the trailer / switch as the rig file says unless ``trailer`` /
        ``switch`` say otherwise."""
        if rig is not None and base_motion is not None:
            raise ValueError("an inchworm's base is free on the floor: no base motion")
        if rig is not None:
            mount = rig.mount
        self.arm = arm
        self.params = p = params or SimParams()
        self.clock = clock or SimClock(rate=math.inf)
        self.base_motion = base_motion
        self.base_motion_start_s = float(base_motion_start_s)   # the first pose held until then
        self.spec = spec = build_spec(arm, mount=mount if mount is not None else True,
                                      payload_kg=p.payload_kg, visual=False,
                                      cross_mass_kg=p.cross_mass_kg, free_base=base_motion is not None,
                                      gripper=gripper, screw_at_m=screw_at_m,
                                      screw_holder=screw_holder)
        self.gripper = gripper
        self.rig = rig
        if rig is not None:
            add_rig(spec, arm, rig, trailer=trailer, switch=switch)
        for jt in spec.joints:
            jt.damping = [p.joint_damping_nm_s, 0.0, 0.0]   # linear term only
            jt.frictionloss = p.joint_friction_nm
            jt.solref_limit = [p.limit_timeconst_s, 1.0]
            # impedance rising 0.95 -> 0.99 within 1 mm of penetration: the stop carries nearly
            # all of the load (MuJoCo's default 0.9 -> 0.95 leaves the light last piece sinking)
            jt.solimp_limit = [0.95, 0.99, 0.001, 0.5, 2.0]
        for a in arm.actuators:
            act = spec.add_actuator(name=f"act{a.index}", trntype=mujoco.mjtTrn.mjTRN_TENDON,
                                    target=f"act{a.index}")
            act.gear = [-1.0, 0, 0, 0, 0, 0]
            act.gaintype = mujoco.mjtGain.mjGAIN_AFFINE
            gain = np.zeros(len(act.gainprm))
            gain[0] = 1.0
            gain[2] = -p.braid_damping_s_m      # actuator velocity = -dL/dt (gear -1)
            act.gainprm = gain
            act.biastype = mujoco.mjtBias.mjBIAS_NONE
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [0.0, MAX_TENSION_N]
        spec.option.timestep = p.physics_dt_s
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        if gripper is None and rig is None:     # contacts only between the fingers and what they hold
            spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
        else:                   # soft friction creeps under a steady load: MuJoCo's no-slip pass
            spec.option.noslip_iterations = NOSLIP_ITERATIONS
        # ground truth must not silently jump back to q = 0: no auto-reset, step() raises instead
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
        self.model = m = spec.compile()
        self.data = d = mujoco.MjData(m)
        self.spikes = SpikeFriction(m, rig) if rig is not None else None
        lever = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "lever")
        self._lever_qadr = int(m.jnt_qposadr[lever]) if lever >= 0 else None

        self.n_joints = arm.n_joints
        self.n_actuators = arm.n_actuators
        # the arm's joints in qpos / qvel: after the base's free joint (7 / 6) when it moves
        free = base_motion is not None or rig is not None
        self._qa = slice(7 if free else 0, (7 if free else 0) + arm.n_joints)
        self._va = slice(6 if free else 0, (6 if free else 0) + arm.n_joints)
        mount_pose = arm.spec.mount if mount is None else mount
        self._mount_p = np.asarray(mount_pose.xyz_m, dtype=float)
        self._mount_q_xyzw = xyzw_from_wxyz(quat_wxyz_from_rpy(mount_pose.rpy_rad))
        self.imu_sensed = free                   # a free base carries MuJoCo's IMU sensors
        if free:
            acc, gyro = m.sensor("imu_acc"), m.sensor("imu_gyro")
            self._acc_adr = slice(int(acc.adr[0]), int(acc.adr[0]) + 3)
            self._gyro_adr = slice(int(gyro.adr[0]), int(gyro.adr[0]) + 3)
        if base_motion is not None:
            self._mocap_pos = d.mocap_pos[0]
            self._mocap_quat = d.mocap_quat[0]
            # the target at every tick of the file, once (an interpolation per tick costs 3x
            # the physics step)
            n_ticks = int(math.floor(base_motion.duration_s / p.tick_s)) + 1
            p_rel, q_rel = base_motion.poses(np.arange(n_ticks) * p.tick_s)
            self._target_p = self._mount_p + p_rel
            self._target_q = wxyz_from_xyzw(quat_mul_xyzw(xyzw_from_wxyz(q_rel), self._mount_q_xyzw))
        self._tool_site = m.site("tool").id
        self._last_body = m.body(arm.links[-1].name).id
        self._base_body = m.body(arm.links[0].name).id
        self.body_names = tuple(lk.name for lk in arm.links)
        self._body_ids = np.array([m.body(n).id for n in self.body_names])
        self._piece_ids = np.array([m.body(arm.links[arm.piece_link(s) + 1].name).id
                                    for s in range(arm.n_segments + 1)])
        # cached views into MjData (stable buffers): no per-tick attribute lookups
        self._ten_length = d.ten_length[:arm.n_actuators]      # a view: the tether comes after
        a0 = m.actuator("act0").id                   # the gripper's servos (if any) come first
        self._ctrl = d.ctrl[a0:a0 + arm.n_actuators]
        self._act = slice(a0, a0 + arm.n_actuators)
        self._grip = [m.actuator(f"grip_{s}").id for s in ("l", "r")] if gripper is not None else []
        self._wrist = ([m.actuator("wrist_a").id, m.actuator("wrist_b").id]
                       if gripper is not None and gripper.wrist else [])
        # the screw, its holder and the gripper's finger, if the model has them (-1: not)
        self._screw_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "screw")
        self._holder_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "holder")
        self._finger_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "finger_l")
        self._xfrc_tool = d.xfrc_applied[self._last_body]
        self._site_xpos_tool = d.site_xpos[self._tool_site]
        self._xipos_last = d.xipos[self._last_body]

        self.mckibben = actuator_arrays(arm)
        self.pneumatics = Pneumatics(self.mckibben, p)
        self.supply = AirSupply(p)
        self._probe_force = np.zeros(3)
        self._probe_const = np.zeros(3)
        self._hold: tuple[np.ndarray, float, float] | None = None
        self._tool_prev = np.zeros(3)
        self._probe_active = False
        self.gripper_deg = float(arm.spec.bus.gripper_open_deg)
        self.ticks = 0
        self.reset()

    # --- set-up -------------------------------------------------------------------------------
    def reset(self, q_rad=None, p_kpa=None, setpoints_kpa=None) -> None:
        """Joint angles [rad] (default 0, at rest), chamber pressures [kPa gauge] (default
        ``params.p_chamber0_kpa``) and setpoints (default: the chamber pressures). The tank and
        the clock are not reset."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)                  # also clears MuJoCo's warning counters
        if self._grip:
            self.set_gripper_deg(self.gripper_deg)     # the servo holds its angle across a reset
            for side, i in zip(("l", "r"), self._grip, strict=True):   # the fingers where it holds them
                d.qpos[m.joint(f"finger_{side}").qposadr[0]] = max(0.0, float(d.ctrl[i]))
        if q_rad is not None:
            d.qpos[self._qa] = np.broadcast_to(np.asarray(q_rad, dtype=float), (self.n_joints,))
        if self.base_motion is not None:           # base and target where the motion is now
            self._drive_base(self.clock.now_s())
            d.qpos[:3] = self._mocap_pos
            d.qpos[3:7] = self._mocap_quat
        mujoco.mj_forward(m, d)
        pn = self.pneumatics
        pn.set_length_from_anchor_distance(self._ten_length)
        p0 = self.params.p_chamber0_kpa if p_kpa is None else p_kpa
        pn.fill_kpa(np.broadcast_to(np.asarray(p0, dtype=float), (self.n_actuators,)))
        sp = p0 if setpoints_kpa is None else setpoints_kpa
        pn.set_all_setpoints_kpa(np.broadcast_to(np.asarray(sp, dtype=float), (self.n_actuators,)))
        pn.valve[:] = 0.0
        pn.tension_n(out=self._ctrl)
        self._tool_prev[:] = self._site_xpos_tool
        self._kin_stale = False

    # --- stepping -----------------------------------------------------------------------------
    def step(self, n: int = 1) -> float:
        """Advance ``n`` ticks of ``params.tick_s``; returns the simulated time [s].

        Raises ``PlantUnstableError`` if the integration blew up during these ticks."""
        m, d = self.model, self.data
        pn, supply, clock = self.pneumatics, self.supply, self.clock
        ten_length, ctrl = self._ten_length, self._ctrl
        dt = self.params.tick_s
        substeps = self.params.substeps
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        moving = self.base_motion is not None
        wrist = bool(self._wrist)
        spikes = self.spikes
        for _ in range(n):
            if moving:
                self._drive_base(clock.now_s() + dt)
            if wrist:
                self._drive_wrist()
            for _ in range(substeps):
                if spikes is not None:
                    spikes.update(m, d)
                step1(m, d)
                pn.set_length_from_anchor_distance(ten_length)
                pn.tension_n(out=ctrl)
                if self._probe_active:
                    self._apply_probe()
                step2(m, d)
            flow = pn.tick(dt, supply.supply_pa_abs)
            supply.draw(flow, dt)
            clock.advance(dt)
        self.ticks += n
        self._kin_stale = True
        bad = d.warning[mujoco.mjtWarning.mjWARN_BADQACC]
        if bad.number:
            raise PlantUnstableError(clock.now_s(), int(bad.lastinfo))
        return clock.now_s()

    def base_motion_time(self, t_s: float) -> float:
        """Where in the motion file the simulated time ``t_s`` is: forward, backward, ..."""
        T = self.base_motion.duration_s
        u = math.fmod(max(t_s - self.base_motion_start_s, 0.0), 2.0 * T)
        return u if u <= T else 2.0 * T - u

    def _target_tick(self, t_s: float) -> int:
        return min(int(round(self.base_motion_time(t_s) / self.params.tick_s)), len(self._target_p) - 1)

    def base_target_world(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The base's world pose the motion asks for at ``t_s`` (to the nearest tick): position
        [m], quaternion wxyz (the motion's displacement and rotation applied in the world at the
        mount)."""
        k = self._target_tick(t_s)
        return self._target_p[k].copy(), self._target_q[k].copy()

    def _drive_base(self, t_s: float) -> None:
        k = self._target_tick(t_s)
        self._mocap_pos[:] = self._target_p[k]
        self._mocap_quat[:] = self._target_q[k]

    def run_for(self, duration_s: float) -> float:
        """Advance by ``duration_s`` [s] (rounded to whole ticks); returns the simulated time."""
        return self.step(max(0, int(round(duration_s / self.params.tick_s))))

    # --- force probe --------------------------------------------------------------------------
    def apply_tool_force(self, f_n) -> None:
        """A constant external force [N], world frame, at the tool point (zeros: remove)."""
        self._probe_const[:] = np.asarray(f_n, dtype=float)
        self._update_probe_active()

    def hold_tool(self, anchor_world_m=None, stiffness_n_m: float = 2000.0,
                  damping_n_s_m: float = 5.0) -> None:
        """Hold the tool to ``anchor_world_m`` with a spring-damper, like a position-controlled
        arm pressing on it (the paper's Kinova). ``None`` releases it. The force it applies is
        ``probe_force_n()``; the arm's own output force is its negative.

        The spring is explicit: the light last piece (its centre of mass on its U-joint) gives
        the tool an effective mass of only ~8 g, so at a 1 ms step keep ``k dt² / 8 g`` and
        ``c dt / 8 g`` below ~1 (the defaults: 0.25 and 0.6), or raise ``params.substeps``.
        2 kN/m lets the tool give ~25 mm under 50 N, the paper's Kinova displaced it 50 mm."""
        if anchor_world_m is None:
            self._hold = None
        else:
            self._hold = (np.array(anchor_world_m, dtype=float), float(stiffness_n_m),
                          float(damping_n_s_m))
            self.kinematics()
            self._tool_prev[:] = self._site_xpos_tool
        self._update_probe_active()

    def _update_probe_active(self) -> None:
        self._probe_active = self._hold is not None or bool(np.any(self._probe_const))
        if not self._probe_active:
            self._xfrc_tool[:] = 0.0
            self._probe_force[:] = 0.0

    def _apply_probe(self) -> None:
        f = self._probe_force
        f[:] = self._probe_const
        x = self._site_xpos_tool
        if self._hold is not None:
            anchor, k, c = self._hold
            v = (x - self._tool_prev) / self.model.opt.timestep
            f += k * (anchor - x) - c * v
            self._tool_prev[:] = x
        r = x - self._xipos_last
        xf = self._xfrc_tool
        xf[:3] = f
        xf[3] = r[1] * f[2] - r[2] * f[1]
        xf[4] = r[2] * f[0] - r[0] * f[2]
        xf[5] = r[0] * f[1] - r[1] * f[0]

    def probe_force_n(self) -> np.ndarray:
        """Force [N] the probe applied to the tool in the last step, world frame."""
        return self._probe_force.copy()

    # --- VemaBank -----------------------------------------------------------------------------
    def _check_index(self, index: int) -> int:
        if not 0 <= index < self.n_actuators:
            raise ValueError(f"actuator index {index} outside 0..{self.n_actuators - 1}")
        return int(index)

    def set_setpoint_kpa(self, index: int, p_kpa: float) -> None:
        """The VEMA's embedded controller regulates to ``p_kpa`` [kPa gauge] from the next tick."""
        if not math.isfinite(p_kpa):
            raise ValueError(f"setpoint of actuator {index} must be finite, got {p_kpa}")
        self.pneumatics.set_setpoint_kpa(self._check_index(index), p_kpa)

    def set_setpoints_kpa(self, p_kpa) -> None:
        """All setpoints at once [kPa gauge] (tests and benches; the bus sets them one by one)."""
        p = np.asarray(p_kpa, dtype=float)
        if p.shape != (self.n_actuators,) or not np.all(np.isfinite(p)):
            raise ValueError(f"expected {self.n_actuators} finite setpoints, got shape {p.shape}")
        self.pneumatics.set_all_setpoints_kpa(p)

    def stop_step(self, step: StopStep) -> None:
        pn = self.pneumatics
        if step == "bb0":
            pn.set_all_setpoints_kpa(np.zeros(self.n_actuators))
        elif step == "ex0":
            pn.set_mode(MODE_EXHAUST)
        elif step == "ss0":
            pn.set_mode(MODE_STANDBY)
        else:
            raise ValueError(f"unknown stop step {step!r}; expected 'bb0', 'ex0' or 'ss0'")

    def set_gripper_deg(self, angle_deg: float) -> None:
        self.gripper_deg = float(angle_deg)
        if self._grip:
            g, bus = self.gripper, self.arm.spec.bus
            frac = (bus.gripper_close_deg - self.gripper_deg) / (bus.gripper_close_deg - bus.gripper_open_deg)
            # the servo's position: past closed it keeps squeezing (the target inside the object)
            target = g.gap_open_m / 2 * frac - (g.squeeze_m if frac <= 0.0 else 0.0)
            for i in self._grip:
                self.data.ctrl[i] = target

    # --- the screw (a gripper and its holder) ---------------------------------------------------
    def holder_pose_world(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Where the screw holder's floor is (position [m], quaternion wxyz), or None."""
        b = self._holder_body
        if b < 0:
            return None
        self.kinematics()
        return self.data.xpos[b].copy(), self.data.xquat[b].copy()

    def feed_screw(self) -> None:
        """A new screw stands in the holder (the last one was driven away or dropped)."""
        hp = self.holder_pose_world()
        if hp is None:
            raise ValueError("no screw holder in this plant")
        g = self.gripper
        pos, quat = hp
        r = matrix_from_quat_wxyz(quat)
        adr = self.model.joint("screw").qposadr[0]
        vadr = self.model.joint("screw").dofadr[0]
        self.data.qpos[adr:adr + 3] = pos + r @ [0.0, 0.0, g.screw_half_len_m + g.screw_radius_m + 1e-4]
        self.data.qpos[adr + 3:adr + 7] = quat
        self.data.qvel[vadr:vadr + 6] = 0.0
        self._kin_stale = True

    def screw_free(self) -> bool:
        """The screw is neither in its holder nor between the fingers (dropped, or handed over)."""
        hp, sp = self.holder_pose_world(), self.screw_position_m()
        if hp is None or sp is None:
            return False
        return (np.linalg.norm(sp - hp[0]) > 0.05 and
                np.linalg.norm(sp - self.tool_pose_world()[0]) > 0.05)

    def push_screw(self, force_n: float) -> None:
        """The screwdriver pushing on the screw along the gripper's -z (the screw's axis, out of
        the fingers) with ``force_n`` [N]; 0 stops."""
        self.kinematics()
        # along the gripper's axis (the wrist keeps it upright; the plate above may tilt)
        z = self.data.xmat[self._finger_body].reshape(3, 3)[:, 2]
        self.data.xfrc_applied[self._screw_body, :3] = -float(force_n) * z

    def _drive_wrist(self) -> None:
        """The wrist's motors keep the gripper upright in the base frame, from the arm's
        configuration (as the lab's end-effector computes its motor angles): with the last
        plate's up ``v`` (base z seen from the plate), a = atan2(v_x, v_z), b = -asin(v_y)."""
        d = self.data
        r_l = d.xmat[self._last_body].reshape(3, 3)
        r_b = d.xmat[self._base_body].reshape(3, 3)
        v = r_l.T @ r_b[:, 2]
        d.ctrl[self._wrist[0]] = math.atan2(v[0], v[2])
        d.ctrl[self._wrist[1]] = -math.asin(max(-1.0, min(1.0, v[1])))

    def screw_position_m(self) -> np.ndarray | None:
        """The screw's world position (None without one)."""
        if self._screw_body < 0:
            return None
        self.kinematics()
        return self.data.xpos[self._screw_body].copy()

    def tank_pressure_kpa(self) -> float:
        return self.supply.tank_kpa

    def chamber_pressure_kpa(self, index: int) -> float:
        i, pn = self._check_index(index), self.pneumatics
        return (float(pn.mass_kg[i]) * pn.rt / float(pn.volume_m3[i]) - pn.p_atm_pa) / 1000.0

    def now_s(self) -> float:
        return self.clock.now_s()

    # --- readouts -----------------------------------------------------------------------------
    def kinematics(self) -> None:
        """Bring body and site poses up to the current joint angles (after stepping)."""
        if self._kin_stale:
            mujoco.mj_kinematics(self.model, self.data)
            self._kin_stale = False

    def q_rad(self) -> np.ndarray:
        return self.data.qpos[self._qa].copy()

    def dq_rad_s(self) -> np.ndarray:
        return self.data.qvel[self._va].copy()

    def base_pose_world(self) -> tuple[np.ndarray, np.ndarray]:
        """Base position [m] and orientation (w, x, y, z) in the world."""
        self.kinematics()
        d, b = self.data, self._base_body
        return d.xpos[b].copy(), d.xquat[b].copy()

    def imu_truth(self) -> tuple[np.ndarray, np.ndarray]:
        """What an ideal IMU on the base measures now, in the base frame: specific force
        [m/s²] (acceleration less gravity: +g up at rest) and angular rate [rad/s]. On a moving
        (or free) base MuJoCo's sensors on the base's site (the last step's); on a fixed one,
        gravity."""
        if self.imu_sensed:
            return self.data.sensordata[self._acc_adr].copy(), self.data.sensordata[self._gyro_adr].copy()
        _, q = self.base_pose_world()
        r = matrix_from_quat_wxyz(q)
        return r.T @ np.array([0.0, 0.0, self.arm.spec.gravity_m_s2]), np.zeros(3)

    def tool_pose_world(self) -> tuple[np.ndarray, np.ndarray]:
        """Tool position [m] and orientation (w, x, y, z), world frame."""
        self.kinematics()
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, self.data.site_xmat[self._tool_site])
        return self.data.site_xpos[self._tool_site].copy(), q

    def tool_position_m(self) -> np.ndarray:
        """Tool position [m] in the arm's base frame."""
        self.kinematics()
        d, b = self.data, self._base_body
        return d.xmat[b].reshape(3, 3).T @ (d.site_xpos[self._tool_site] - d.xpos[b])

    def body_poses_world(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n_links+1, 3) [m] and quaternions (n_links+1, 4) (w, x, y, z) of the bodies
        named ``body_names`` (``arm.links`` order: base first), world frame."""
        self.kinematics()
        return self.data.xpos[self._body_ids].copy(), self.data.xquat[self._body_ids].copy()

    def piece_poses_world(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n_segments+1, 3) [m] and quaternions (w, x, y, z) of the rigid pieces
        (piece 0 = base), world frame: what the mocap bodies ride on."""
        self.kinematics()
        return self.data.xpos[self._piece_ids].copy(), self.data.xquat[self._piece_ids].copy()

    def chamber_pressures_kpa(self) -> np.ndarray:
        """Chamber pressures [kPa gauge] now (after the last tick's flow)."""
        return self.pneumatics.pressures_kpa()

    def setpoints_kpa(self) -> np.ndarray:
        return self.pneumatics.setpoint_pa / 1000.0

    def valves(self) -> np.ndarray:
        """Valve state per actuator: +1 inlet open, -1 outlet open, 0 closed."""
        return self.pneumatics.valve.copy()

    def tensions_n(self) -> np.ndarray:
        """Actuator tensions [N] of the last step, braid friction included."""
        return self.data.actuator_force[self._act].copy()

    def active_lengths_m(self) -> np.ndarray:
        return self.pneumatics.length_m.copy()

    def supply_pressure_kpa(self) -> float:
        return self.supply.supply_kpa

    def air_used_g(self) -> float:
        return self.supply.air_used_kg * 1000.0

    def truth(self) -> SimTruth:
        """Ground truth as the wire message (header left to the codec)."""
        return SimTruth(
            t_sim_s=self.now_s(), q_rad=self.q_rad(), dq_rad_s=self.dq_rad_s(),
            p_tool_m=self.tool_position_m(), p_chamber_kpa=self.chamber_pressures_kpa(),
            p_set_kpa=self.setpoints_kpa(), p_tank_kpa=self.tank_pressure_kpa(),
            p_supply_kpa=self.supply_pressure_kpa(), air_used_g=self.air_used_g(),
            **self._world_truth())

    def _world_truth(self) -> dict:
        out = {}
        screw = self.screw_position_m()
        if screw is not None:
            out["p_screw_world_m"] = screw
        if self._lever_qadr is not None:
            out["switch_rad"] = float(self.data.qpos[self._lever_qadr])
        if self.base_motion is None and self.rig is None:
            return out
        p_b, q_b = self.base_pose_world()
        return {**out, "p_base_world_m": p_b, "q_base_world_wxyz": q_b,
                "p_tool_world_m": self.tool_pose_world()[0]}

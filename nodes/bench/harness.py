"""The closed loop in one process on simulated time: for tuning and quick experiments.

Every part is the real engine, only the processes and Zenoh are gone: the MuJoCo plant with
its pneumatics, the bus emulator's wire model (:class:`BusCore`, 86.8 us a byte) fed by the
bridge's scheduler and clamps, the Motive emulator's frame builder (noise, latency) and the
estimator's reconstruction, the controller engine with its feedforward, the IK stream step.
Transport delays of the process chain are modelled by ``chain_latency_s``. Deterministic for a
seed, and many times faster than real time, so a parameter sweep takes seconds; the figures we
publish still come from the full process chain (``umarm bench control``).
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..arm.description import ArmDescription
from ..arm.rotations import pose_matrices_wxyz
from ..bridge.link import capacity_bytes_per_s
from ..bridge.safety import wire_clamp_kpa
from ..bridge.scheduler import Scheduler, SchedulerParams
from ..controller.engine import ControllerParams, JointController
from ..controller.feedforward import GravityFeedforward
from ..controller.node import joint_stiffness_at_rest
from ..estimator.joints import JointEstimator
from ..estimator.source import frame_body_arrays
from ..ik.solver import IkParams, Solver
from ..sim.bus_emulator import BusCore, EmulatorParams
from ..sim.clock import SimClock
from ..sim.motive import MotiveEmulator, MotiveParams
from ..sim.params import SimParams
from ..sim.plant import Plant


@dataclass(frozen=True)
class HarnessParams:
    """The in-process harness: mocap rate [Hz], latencies [s], the bus's baud, noise [m, rad]."""

    frame_hz: float = 120.0
    # Motive: mid-exposure to packet (its system latency) [s]
    mocap_latency_s: float = 0.005
    # packet -> estimator -> controller -> bridge write, through Zenoh [s]
    chain_latency_s: float = 0.002
    bridge_hz: float = 250.0
    baud: int = 115200
    seed: int = 0
    noise_position_m: float = 0.0002
    noise_orientation_rad: float = 0.001


@dataclass
class Record:
    t: list[float] = field(default_factory=list)
    p_true: list[np.ndarray] = field(default_factory=list)
    p_meas: list[np.ndarray] = field(default_factory=list)
    target: list[np.ndarray] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)


class Harness:
    def __init__(self, arm: ArmDescription, *, ctl: ControllerParams | None = None,
                 sim: SimParams | None = None, hp: HarnessParams | None = None,
                 sched: SchedulerParams | None = None, ik: IkParams | None = None,
                 p_antg_kpa: float | np.ndarray | None = None) -> None:
        self.arm = arm
        self.hp = hp = hp or HarnessParams()
        self.clock = SimClock(rate=math.inf)
        self.plant = Plant(arm, sim or SimParams(), self.clock)
        self.core = BusCore(self.plant, [int(a) for a in arm.addresses], EmulatorParams(baud=hp.baud),
                            gripper_address=arm.spec.bus.gripper_address,
                            broadcast_address=arm.spec.bus.broadcast_address)
        self.scheduler = Scheduler(arm.addresses, capacity_bytes_per_s(hp.baud), sched or SchedulerParams())
        self._poses = None
        mp = MotiveParams(noise_position_m=hp.noise_position_m,
                          noise_orientation_rad=hp.noise_orientation_rad, seed=hp.seed)
        self.motive = MotiveEmulator(arm, lambda: self._poses, mp)
        self.estimator = JointEstimator(arm)
        self.ids = self.estimator.body_ids
        self.ff = GravityFeedforward(arm)
        self._ff_u = np.zeros(arm.n_joints)
        self._t_ff = -math.inf                     # when the feedforward was last computed [s]
        ctl = ctl or ControllerParams()
        self.ctl = JointController(arm, ctl, feedforward=lambda q, pa: self._ff_u,
                                   stiffness=joint_stiffness_at_rest(arm, ctl))
        if p_antg_kpa is not None:
            self.ctl.set_stiffness(np.broadcast_to(p_antg_kpa, (arm.n_joints,)).astype(float))
        self.solver = Solver(arm, ik)
        self.q_ik: np.ndarray | None = None
        self.target: np.ndarray | None = None
        self.p_meas = np.asarray(arm.tool_point_m, dtype=float).copy()
        self.q_meas: np.ndarray | None = None      # the estimator's last fully valid q [rad]
        self._events: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._frame = 0
        self.lo, self.hi = np.asarray(arm.p_min_kpa), np.asarray(arm.p_max_kpa)
        # called with each Motive frame's (B, 3) positions, (B, 4) quaternions, (B,) tracking bits
        self.on_frame: Callable[[np.ndarray, np.ndarray, np.ndarray], None] | None = None

    def _at(self, t: float, fn: Callable[[], None]) -> None:
        heapq.heappush(self._events, (t, next(self._seq), fn))

    # --- the chain ---------------------------------------------------------------------------
    def _mocap_frame(self, t: float) -> None:
        pos, quat = self.plant.piece_poses_world()

        self._poses = pose_matrices_wxyz(pos, quat)
        self._frame += 1
        frame = self.motive.build_frame(self._frame, int(t * 1e9))
        p, q, tracked = frame_body_arrays(frame, self.ids)
        if self.on_frame is not None:
            self.on_frame(p, q, tracked)
        t_est = t + self.hp.mocap_latency_s
        self._at(t_est, lambda: self._estimate(t, p, q, tracked))

    def _estimate(self, t_exp: float, p, q, tracked) -> None:
        e = self.estimator.update(p, q, tracked, frame=self._frame, t_meas_mono_ns=int(t_exp * 1e9),
                                  t_meas_wall_ns=int(t_exp * 1e9))
        self.p_meas = np.asarray(e.tool_p_m, dtype=float)
        if np.all(e.valid):
            self.q_meas = np.asarray(e.q_rad, dtype=float)
        # IK node: stream toward the target from its last references
        if self.target is not None:
            if self.q_ik is None:
                self.q_ik = np.clip(e.q_rad, self.arm.q_min_rad, self.arm.q_max_rad)
            self.q_ik = self.solver.stream_step(self.target, self.q_ik, 1.0 / self.hp.frame_hz).q
            self.ctl.set_joint_command(self.q_ik)
        out = self.ctl.on_state(e.q_rad, e.dq_rad_s, e.valid, t_exp)
        if out is not None:
            # at the node's cadence (nodes/controller/node.py): once per feedforward_period_s, at
            # the posture of the state it follows, held until the next; half a frame of slack
            # so a 25 ms period at 120 Hz is every third frame, as the node's timer makes it
            due = self._t_ff + self.ctl.p.feedforward_period_s - 0.5 / self.hp.frame_hz
            if self.ctl.feedforward_on and t_exp >= due:
                self._t_ff = t_exp
                self._ff_u = self.ff(self.ctl.q_ff_rad, self.ctl.p_antg_kpa)
            p_kpa = wire_clamp_kpa(out, self.lo, self.hi)
            self._at(self.clock.now_s() + self.hp.chain_latency_s, lambda: self._bridge(p_kpa))

    def _bridge(self, p_kpa: np.ndarray | None) -> None:
        now = self.clock.now_s()
        if p_kpa is not None:
            self.scheduler.set_targets(p_kpa, now)
        plan = self.scheduler.plan(now, None)
        if plan.data:
            self.core.push(plan.data, now)

    # --- running -----------------------------------------------------------------------------
    def hold_pressures(self, p_kpa: np.ndarray) -> None:
        """From now on the controller answers every frame with these setpoints [kPa] (the bus
        keeps refreshing them): no control action, as with the setpoints frozen or open loop."""
        held = np.array(p_kpa, dtype=float)
        self.ctl.on_state = lambda *a, **k: held

    def hold_until_within(self, target_m: np.ndarray, within_m: float, max_s: float,
                          chunk_s: float = 0.1) -> float:
        """Command ``target_m`` until the true tool is within ``within_m`` of it (at most
        ``max_s``), as ``umarm bench control`` holds home before each step; the time taken [s]."""
        target = np.asarray(target_m, dtype=float)
        t = 0.0
        while t < max_s:
            self.run(chunk_s, target=lambda _t: target)
            t += chunk_s
            if np.linalg.norm(self.plant.tool_position_m() - target) < within_m:
                break
        return t

    def run(self, duration_s: float, target: Callable[[float], np.ndarray | None] | None = None,
            record_every: int = 4, rec: Record | None = None) -> Record:
        rec = rec or Record()
        dt = self.plant.params.tick_s
        t0 = self.clock.now_s()
        next_frame = t0
        next_bridge = t0
        n = int(round(duration_s / dt))
        for i in range(n):
            t = self.clock.now_s()
            if target is not None:
                tg = target(t)
                if tg is not None:
                    self.target = np.asarray(tg, dtype=float)
            if t >= next_frame - 1e-12:
                self._mocap_frame(t)
                next_frame += 1.0 / self.hp.frame_hz
            if t >= next_bridge - 1e-12:
                self._bridge(None)
                next_bridge += 1.0 / self.hp.bridge_hz
            while self._events and self._events[0][0] <= t + 1e-12:
                _, _, fn = heapq.heappop(self._events)
                fn()
            self.core.advance(t)
            self.plant.step(1)
            if i % record_every == 0:
                rec.t.append(t)
                rec.p_true.append(self.plant.tool_position_m())
                rec.p_meas.append(self.p_meas.copy())
                rec.target.append(self.target.copy() if self.target is not None
                                  else np.full(3, np.nan))
                rec.q.append(self.plant.q_rad())
        return rec

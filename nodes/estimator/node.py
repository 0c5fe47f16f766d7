"""The estimator node: NatNet frames or Hall sensor readings -> ``state/joints``, ``state/ee``
(and, from mocap, ``mocap/frame``).

``source = "mocap"`` (the lab) or ``"hall"`` (the joint encoders, ``hall.py``: the field). Both
can run side by side as two estimator nodes, one of them with ``topic_suffix`` (for example
``"hall"``: ``state/joints/hall`` and ``state/ee/hall``), so the encoders are watched against
mocap as ground truth while the controller uses either.

The NatNet client's reader thread reconstructs the joint angles the moment a frame arrives
(:class:`MocapSource`) and publishes from that same thread (:class:`EstimatorOutputs`): it is
our own thread, not a Zenoh callback, and the only one that touches these three publishers, so
arrival-to-publication is the decode, the reconstruction and the encoding only
(``umarm bench estimator``). The node's loop keeps the health message, the source status log and
the lost-server report.

Health: NatNet packets count as the node's input samples, so ``received`` includes the frames
decoded and ``invalid`` the packets that failed to decode (a garbage datagram on the data port
shows up there, never as a crash) or came from a foreign source (another Motive, any host but
the server: dropped undecoded, see ``client.py``). When Motive goes quiet the node publishes nothing (the
controller sees ``state/joints`` go stale and holds), keeps asking the server to connect, and
resumes with the first frame that arrives.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from schemas import BaseState, JointState, MocapFrame, ToolState, WandState

from ..arm.rotations import quat_wxyz_from_matrix
from ..config import parse, positive, resolve
from ..errors import ConfigError
from ..runtime import Node, NodeContext, main_for
from .as5048 import SpiError
from .calibration import load_calibration
from .client import NatNetClientParams, NatNetConnectError
from .encoder_calibration import load_encoder_calibration
from .hall import HallParams, HallSource, HubReadout, Readout, SpiReadout, SpiReadoutParams
from .hall_hub import EncoderParamError, HubOpenError, HubReaderParams
from .joints import Geometry, VelocityFilterParams, base_pose, body_in_base
from .source import MocapSource, SourceSample
from .spi_link import SpiLinkError


def _suffix_ok(v: str) -> str | None:
    return None if not v or v.replace("_", "").isalnum() else "letters, digits and _ only"


@dataclass(frozen=True)
class EstimatorParams:
    """``[nodes.estimator.params]``."""

    source: Literal["mocap", "hall"] = "mocap"
    hall: dict = field(default_factory=dict)      # HallParams (source = "hall")
    # "" publishes state/joints and state/ee; "hall" publishes state/joints/hall, state/ee/hall
    # (an estimator beside the one the controller uses).
    topic_suffix: str = field(default="", metadata={"check": _suffix_ok})
    natnet: dict = field(default_factory=dict)    # NatNetClientParams
    velocity: dict = field(default_factory=dict)  # VelocityFilterParams
    # Zero-pose calibration file (umarm calibrate mocap writes it), relative to the profile;
    # "" = the nominal body placement of the arm description (bodies aligned with their pieces,
    # as the simulator's emulated Motive places them).
    calibration: str = ""
    # Publish mocap/frame every k-th frame (0: never). Viewers and calibration use it.
    frame_every: int = field(default=1, metadata={"check": lambda v: None if v >= 0 else "must be >= 0"})
    status_period_s: float = field(default=10.0, metadata={"check": positive})
    # Publish state/base (source "mocap") from the base body: the base's orientation and position
    # in Motive's world, set to Z up (the inchworm on the lab's floor, where no IMU runs; never
    # beside the imu node, which owns the key).
    publish_base: bool = False


def client_params(ctx_file: Any, node: str, p: EstimatorParams) -> NatNetClientParams:
    """The node's ``natnet`` table as :class:`NatNetClientParams`; errors name the profile key."""
    return parse(NatNetClientParams, p.natnet, file=ctx_file, key=f"nodes.{node}.params.natnet")


def calibration_path(ctx_file: Any, p: EstimatorParams):
    """The calibration file the profile names (absolute), or None for the nominal placement."""
    return resolve(ctx_file, p.calibration) if p.calibration else None


def mocap_calibration(ctx_file: Any, node: str, p: EstimatorParams, arm: Any):
    """The zero-pose calibration the profile names, loaded and checked (None: the nominal
    placement); a named file that is missing is a :class:`ConfigError` naming the key."""
    path = calibration_path(ctx_file, p)
    if path is None:
        return None
    if not path.exists():
        raise ConfigError(ctx_file, f"nodes.{node}.params.calibration",
                          f"calibration file {path} does not exist: hold the arm at q = 0 and "
                          f"run `umarm calibrate mocap --profile {ctx_file}`")
    return load_calibration(path, arm)


def hall_params(ctx_file: Any, node: str, p: EstimatorParams) -> HallParams:
    return parse(HallParams, p.hall, file=ctx_file, key=f"nodes.{node}.params.hall")


def hall_calibration_path(ctx_file: Any, node: str, h: HallParams):
    if not h.calibration:
        raise ConfigError(ctx_file, f"nodes.{node}.params.hall.calibration",
                          "the hall source needs its calibration file: hold the arm at q = 0 and run "
                          "`umarm calibrate encoders --profile PROFILE` (it writes the file this key names)")
    return resolve(ctx_file, h.calibration)


def load_hall_calibration(ctx_file: Any, node: str, h: HallParams, arm: Any):
    path = hall_calibration_path(ctx_file, node, h)
    if not path.exists():
        raise ConfigError(ctx_file, f"nodes.{node}.params.hall.calibration",
                          f"calibration file {path} does not exist: run `umarm calibrate encoders "
                          f"--profile {ctx_file}`")
    return load_encoder_calibration(path, arm)


def make_readout(ctx_file: Any, node: str, h: HallParams, n: int, on_state=None) -> Readout:
    """The readout the ``hall`` table names (not started)."""
    key = f"nodes.{node}.params.hall"
    if h.readout == "hub":
        # a hub unplugged at start is waited for (state down, in the health and the log), as
        # one unplugged later is: no restart loop
        return HubReadout(parse(HubReaderParams, {"n_sensors": n, "wait_for_device": True, **h.hub},
                                file=ctx_file, key=f"{key}.hub"), on_state)
    return SpiReadout(parse(SpiReadoutParams, h.spi, file=ctx_file, key=f"{key}.spi"), n, on_state)


def make_hall_source(ctx: NodeContext, p: EstimatorParams, on_state=None, **kw) -> HallSource:
    file, key = ctx.profile.file, f"nodes.{ctx.name}.params"
    h = hall_params(file, ctx.name, p)
    cal = load_hall_calibration(file, ctx.name, h, ctx.arm)
    vel = parse(VelocityFilterParams, p.velocity, file=file, key=f"{key}.velocity")
    return HallSource(ctx.arm, make_readout(file, ctx.name, h, ctx.arm.n_joints, on_state), cal, vel,
                      publish_every=h.publish_every, velocity_window=h.velocity_window, **kw)


def make_source(ctx: NodeContext, p: EstimatorParams, **kw) -> MocapSource:
    key = f"nodes.{ctx.name}.params"
    client = client_params(ctx.profile.file, ctx.name, p)
    vel = parse(VelocityFilterParams, p.velocity, file=ctx.profile.file, key=f"{key}.velocity")
    return MocapSource(ctx.arm, client, mocap_calibration(ctx.profile.file, ctx.name, p, ctx.arm), vel, **kw)


def mocap_frame_message(sample: SourceSample) -> MocapFrame:
    rf = sample.raw
    f = rf.frame
    bodies = f.rigid_bodies
    return MocapFrame(
        frame=int(f.frame_number), t_motive_s=float(f.timestamp_s),
        latency_ms=rf.latency_ns / 1e6,
        body_ids=np.array([b.id for b in bodies], dtype=np.int64),
        p_m=np.array([c for b in bodies for c in b.position], dtype=float),
        quat_xyzw=np.array([c for b in bodies for c in b.orientation], dtype=float),
        tracked=np.array([bool(b.params & 1) for b in bodies], dtype=bool),
        err_m=np.array([b.mean_error_m for b in bodies], dtype=float),
        t_meas_ns=rf.t_meas_wall_ns)


class EstimatorOutputs:
    """The node's three publishers and what one sample puts on them. :meth:`publish` runs in
    the source's thread, the only caller (publishers count ``seq`` without a lock)."""

    def __init__(self, node: Node, frame_every: int, source: str = "mocap", suffix: str = "",
                 wand_id: int = 0, publish_base: bool = False) -> None:
        def key(cls: type) -> str | None:
            return f"{node.ctx.key(cls)}/{suffix}" if suffix else None

        self.joints = node.publisher(JointState, key=key(JointState))
        self.ee = node.publisher(ToolState, key=key(ToolState))
        self.frame = node.publisher(MocapFrame, express=False) if source == "mocap" else None
        self.frame_every = frame_every
        self.source = source
        self.published = 0
        # the hand-held wand, in the base frame, at every frame that carries it
        self.wand_id = wand_id if source == "mocap" and not suffix else 0
        self.wand = node.publisher(WandState) if self.wand_id else None
        self.base = node.publisher(BaseState) if publish_base and source == "mocap" else None
        self.geometry: Geometry | None = None      # the source's (set once it exists)

    def publish(self, s: SourceSample) -> None:
        e = s.estimate
        self.joints.put(JointState(q_rad=e.q_rad, dq_rad_s=e.dq_rad_s, valid=e.valid, source=self.source,
                                   frame=e.frame, t_meas_ns=e.t_meas_wall_ns))
        self.ee.put(ToolState(p_m=e.tool_p_m, quat_wxyz=e.tool_quat_wxyz, valid=bool(e.tool_valid),
                              frame=e.frame, t_meas_ns=e.t_meas_wall_ns))
        self.published += 1
        if self.frame is not None and self.frame_every and self.published % self.frame_every == 0:
            self.frame.put(mocap_frame_message(s))
        if self.geometry is None:
            return
        rbs = s.raw.frame.rigid_bodies
        # most frames of most profiles carry no wand (the arm file names one): no per-frame dict
        wand = self.wand is not None and any(b.id == self.wand_id for b in rbs)
        if wand or self.base is not None:
            bodies = {b.id: (b.position, b.orientation, bool(b.params & 1)) for b in rbs}
            if wand:
                self.publish_wand(s, bodies)
            if self.base is not None:
                self.publish_base(s, bodies)

    def publish_base(self, s: SourceSample, bodies: dict) -> None:
        pose = base_pose(self.geometry, bodies)
        t = s.estimate.t_meas_wall_ns
        if pose is None:
            self.base.put(BaseState(health="absent", source="mocap", t_meas_ns=t))
            return
        self.base.put(BaseState(q_world_base_wxyz=quat_wxyz_from_matrix(pose[0]), p_world_m=pose[1],
                                health="ok", source="mocap", t_meas_ns=t))

    def publish_wand(self, s: SourceSample, bodies: dict) -> None:
        """The wand of a frame that carries it (a frame without it publishes nothing)."""
        pose = body_in_base(self.geometry, bodies, self.wand_id)
        if pose is None:
            self.wand.put(WandState(p_m=np.zeros(3), quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), tracked=False,
                                    frame=s.estimate.frame, t_meas_ns=s.estimate.t_meas_wall_ns))
            return
        self.wand.put(WandState(p_m=pose[0], quat_wxyz=quat_wxyz_from_matrix(pose[1]), tracked=True,
                                frame=s.estimate.frame, t_meas_ns=s.estimate.t_meas_wall_ns))


class EstimatorNode(Node):
    """A :class:`Node` whose health also counts the NatNet packets or the encoder frames (see the
    module docstring)."""

    source: MocapSource | HallSource | None = None

    def stats(self) -> dict[str, float | int]:
        st = super().stats()
        if isinstance(self.source, MocapSource):
            c = self.source.client_stats()
            # packets from a foreign NatNet source (another Motive, any host) are invalid input
            st["received"] += c.frames + c.decode_errors + c.foreign_packets
            st["invalid"] += c.decode_errors + c.foreign_packets
        elif self.source is not None:
            received, invalid = self.source.input_stats()
            st["received"] += received
            st["invalid"] += invalid
        return st


def check(ctx: NodeContext) -> list[str]:
    """``umarm up --check``: the parameters, the NatNet client's, the velocity filter's and the
    calibration file (it must exist and belong to this arm). Errors raise ConfigError."""
    p = ctx.parse_params(EstimatorParams)
    key = f"nodes.{ctx.name}.params"
    parse(VelocityFilterParams, p.velocity, file=ctx.profile.file, key=f"{key}.velocity")
    if p.source == "hall":
        h = hall_params(ctx.profile.file, ctx.name, p)
        make_readout(ctx.profile.file, ctx.name, h, ctx.arm.n_joints)
        path = hall_calibration_path(ctx.profile.file, ctx.name, h)
        if not path.exists():
            return [f"{key}.hall.calibration: {path} does not exist (run `umarm calibrate encoders`)"]
        load_encoder_calibration(path, ctx.arm)
        return []
    client_params(ctx.profile.file, ctx.name, p)
    path = calibration_path(ctx.profile.file, p)
    if path is not None:
        if not path.exists():
            return [f"{key}.calibration: {path} does not exist (run `umarm calibrate mocap`)"]
        load_calibration(path, ctx.arm)
    return []


def run_hall(ctx: NodeContext, p: EstimatorParams) -> int:
    node = EstimatorNode(ctx)
    out = EstimatorOutputs(node, 0, "hall", p.topic_suffix)
    log = node.log

    def on_state(state: str, why: str) -> None:     # the reader's thread: logging only
        (log.info if state == "up" else log.warning)("encoders %s: %s", state, why)

    try:
        source = make_hall_source(ctx, p, on_state, on_sample=out.publish)
    except BaseException:
        node.close()
        raise
    node.source = source

    def report() -> None:
        st = source.status()
        (log.info if st.state == "ok" else log.warning)("source %s: %s", st.state, st.detail)

    node.every(p.status_period_s, report, first_s=3.0)
    node.on_close(source.stop)
    node.on_close(report)
    try:
        source.start()
    except (HubOpenError, SpiError, SpiLinkError, EncoderParamError) as e:
        log.error("%s", e)
        node.close()
        return 1
    log.info("estimator: Hall encoders, %s readout",
             "hub" if isinstance(source.readout, HubReadout) else "SPI")
    node.run()
    return 0


def run(ctx: NodeContext) -> int:
    p = ctx.parse_params(EstimatorParams)
    if p.source == "hall":
        return run_hall(ctx, p)
    node = EstimatorNode(ctx)
    out = EstimatorOutputs(node, p.frame_every, "mocap", p.topic_suffix, wand_id=ctx.arm.wand_id,
                           publish_base=p.publish_base)
    try:
        # the client logs its own events (connected, lost, decode errors), throttled
        source = make_source(ctx, p, on_sample=out.publish)
    except BaseException:
        node.close()
        raise
    node.source = source
    out.geometry = source.estimator.geometry

    def report() -> None:
        st = source.status()
        (node.log.info if st.state == "ok" else node.log.warning)("source %s: %s", st.state, st.detail)

    node.every(p.status_period_s, report, first_s=3.0)
    node.on_close(source.stop)
    node.on_close(report)
    try:
        source.start()
    except NatNetConnectError as e:
        node.log.error("%s", e)
        node.close()
        return 1
    c = source.client.params
    node.log.info("estimator: NatNet from %s:%d (%s, local %s)", c.server_address, c.command_port,
                  f"multicast {c.multicast_group}:{c.data_port}" if c.multicast else "unicast",
                  c.local_address)
    node.run()
    return 0


main = main_for(run)

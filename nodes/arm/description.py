"""The arm as data: ``deploy/arms/*.toml`` loaded, validated and turned into kinematic arrays.

Everything geometric the other modules need is derived here once: joint axes and centres at
q = 0 (the product-of-exponentials twists), link masses and centres of mass, actuator anchor
points with the link each rides on, the joint-to-actuator-pair mapping, bus addresses and the
mocap bodies. Indices follow hardware-facts.md: joint ``4s+k``, actuator ``8s+k``.

Conventions: the base frame has its origin at segment 1's top U-joint centre, z up; at q = 0
the spine hangs along -z. "Link" ``j`` is the body moved by joint ``j`` (the child of hinge j);
link -1 is the base. Piece ``s`` (0..n) is the rigid piece above segment s's top U-joint:
piece 0 is the base, piece s >= 1 is the child of joint ``4s-1``. Rod ``s`` is the child of
joint ``4s+1``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np

from ..config import deploy_dir, in_range, load_toml, non_negative, parse, positive
from ..errors import ConfigError

SQRT1_2 = 1.0 / math.sqrt(2.0)
# Anchor directions of the local actuator indices (hardware-facts section 1).
UPPER_DIRS = np.array([[-1.0, 0, 0], [0, -1.0, 0], [1.0, 0, 0], [0, 1.0, 0]])
LOWER_DIRS = np.array([[-1.0, -1, 0], [1.0, -1, 0], [1.0, 1, 0], [-1.0, 1, 0]]) * SQRT1_2
TOP_AXES = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
BOTTOM_AXES = ((SQRT1_2, SQRT1_2, 0.0), (-SQRT1_2, SQRT1_2, 0.0))


# --- the file's tables ---------------------------------------------------------------------------

@dataclass(frozen=True)
class McKibbenSpec:
    """Braid parameters of one VEMA (the same for all 8 of a segment)."""

    fibre_length_m: float = field(metadata={"check": positive})   # B
    turns: float = field(metadata={"check": positive})            # N
    length_base_m: float = field(metadata={"check": positive})    # LBase, with fittings
    fitting_m: float = field(metadata={"check": non_negative})    # LActOffset, inactive part

    @property
    def active_length0_m(self) -> float:
        """Active braid length at q = 0."""
        return self.length_base_m - self.fitting_m

    def __post_init__(self) -> None:
        if self.active_length0_m <= self.fibre_length_m / math.sqrt(3.0):
            raise ValueError("length_base_m - fitting_m must exceed fibre_length_m/sqrt(3), "
                             "the fully contracted braid length")
        if self.active_length0_m >= self.fibre_length_m:
            raise ValueError("active length must be shorter than the fibre length")


@dataclass(frozen=True)
class SegmentSpec:
    anchor_radius_top_m: float = field(metadata={"check": positive})
    anchor_radius_bottom_m: float = field(metadata={"check": positive})
    ring_offset_m: float = field(metadata={"check": positive})
    ring_radius_m: float = field(metadata={"check": positive})
    tube_m: float = field(metadata={"check": positive})
    spacer_m: float = field(metadata={"check": non_negative})
    speed_limit_rad_s: float = field(metadata={"check": positive})
    rod_mass_kg: float = field(metadata={"check": non_negative})
    lower_mass_kg: float = field(metadata={"check": non_negative})
    lower_com_m: float
    p_antg_kpa: tuple[float, float, float, float]
    addresses: tuple[int, int, int, int, int, int, int, int]
    mckibben: McKibbenSpec
    q_limit_rad: float | None = field(default=None, metadata={"check": lambda v: None if (
        v is None or 0 < v < math.pi / 2) else f"must be within (0, pi/2), got {v}"})
    q_min_rad: tuple[float, float, float, float] | None = None
    q_max_rad: tuple[float, float, float, float] | None = None
    top_axes: tuple[tuple[float, float, float], tuple[float, float, float]] = TOP_AXES
    bottom_axes: tuple[tuple[float, float, float], tuple[float, float, float]] = BOTTOM_AXES

    @property
    def length_m(self) -> float:
        """Top U-joint centre to bottom U-joint centre."""
        return 2.0 * self.ring_offset_m + self.tube_m


@dataclass(frozen=True)
class MountSpec:
    kind: Literal["ceiling", "wearable", "floor", "custom"] = "ceiling"
    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ToolSpec:
    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mass_kg: float = field(default=0.0, metadata={"check": non_negative})


@dataclass(frozen=True)
class ActuationSpec:
    pairs: tuple[tuple[int, int], tuple[int, int], tuple[int, int], tuple[int, int]] = (
        (3, 1), (0, 2), (7, 5), (4, 6))
    sign: tuple[int, int, int, int] = (1, 1, 1, 1)
    p_min_kpa: float = field(default=6.895, metadata={"check": non_negative})
    p_max_kpa: float = field(default=275.8, metadata={"check": positive})
    k_p_kpa: float = field(default=241.0, metadata={"check": positive})
    # The VEMA firmware's valve deadband [kPa]: it fills or vents only when its pressure is
    # further than this from the setpoint. The controller compensates it; the simulator models it.
    valve_deadband_kpa: float = field(default=2.0, metadata={"check": non_negative})


@dataclass(frozen=True)
class BusSpec:
    gripper_address: int = 3
    broadcast_address: int = 9999
    gripper_open_deg: float = 70.0
    gripper_close_deg: float = 125.0


@dataclass(frozen=True)
class MocapBodySpec:
    id: int
    piece: int
    pivot: str


@dataclass(frozen=True)
class MocapSpec:
    body: tuple[MocapBodySpec, ...] = ()
    # the hand-held wand's streaming id (hardware-facts section 5: 1007); 0: no wand
    wand_id: int = 0


@dataclass(frozen=True)
class EncoderSpec:
    """The joint angle sensors as mounted: ``direction[j]`` is +1 where sensor j's reading grows
    with joint j's angle, -1 where the magnet or chip faces the other way (empty: all +1). A zero
    calibration without mocap takes the directions from here; the mocap sweep measures them
    (``umarm calibrate encoders``) and says when this table is wrong."""

    direction: tuple[int, ...] = ()


@dataclass(frozen=True)
class ArmFile:
    name: str
    segment: tuple[SegmentSpec, ...]
    gravity_m_s2: float = field(default=9.81, metadata={"check": non_negative})
    mount: MountSpec = MountSpec()
    tool: ToolSpec = ToolSpec()
    actuation: ActuationSpec = ActuationSpec()
    bus: BusSpec = BusSpec()
    mocap: MocapSpec = MocapSpec()
    encoders: EncoderSpec = EncoderSpec()


# --- derived objects ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Joint:
    index: int
    name: str
    segment: int
    axis: np.ndarray           # unit rotation axis, base frame, q = 0
    point_m: np.ndarray        # a point on the axis (the U-joint centre), base frame, q = 0
    q_min_rad: float
    q_max_rad: float
    speed_limit_rad_s: float
    act0: int                  # global actuator index inflated by positive controller output
    act1: int
    p_antg_kpa: float


@dataclass(frozen=True)
class Actuator:
    index: int
    segment: int
    local: int                 # 0..7 within the segment
    address: int               # bus address
    joint: int                 # the joint this actuator drives
    side: int                  # 0: act0 of its joint, 1: act1
    link_a: int                # link carrying anchor a (plate side)
    anchor_a_m: np.ndarray     # base frame, q = 0
    link_b: int                # link carrying anchor b (rod side)
    anchor_b_m: np.ndarray
    mckibben: McKibbenSpec
    p_min_kpa: float
    p_max_kpa: float


@dataclass(frozen=True)
class Link:
    """A massive body of the chain, for dynamics and for drawing."""

    name: str
    joint: int                 # moved by this joint (-1: base)
    mass_kg: float
    com_m: np.ndarray          # base frame, q = 0
    kind: Literal["base", "cross", "rod", "piece"]


@dataclass(frozen=True)
class MocapBody:
    id: int
    piece: int
    link: int                  # link index of the piece
    pivot_m: np.ndarray        # base frame, q = 0


@dataclass(frozen=True, eq=False)
class ArmDescription:
    """A validated arm. Build with :func:`load_arm`."""

    file: Path
    spec: ArmFile
    joints: tuple[Joint, ...]
    actuators: tuple[Actuator, ...]
    links: tuple[Link, ...]
    ujoint_centres_m: np.ndarray          # (2n, 3) at q = 0
    tool_point_m: np.ndarray              # tool position at q = 0
    mocap_bodies: tuple[MocapBody, ...]

    # array views, for vectorised code
    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def n_segments(self) -> int:
        return len(self.spec.segment)

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def n_actuators(self) -> int:
        return len(self.actuators)

    @property
    def dims(self) -> dict[str, int]:
        """Array lengths of the wire messages."""
        return {"n_joints": self.n_joints, "n_actuators": self.n_actuators}

    @cached_property
    def omega(self) -> np.ndarray:
        """(n, 3) joint axes at q = 0."""
        return _ro(np.array([j.axis for j in self.joints]))

    @cached_property
    def axis_points_m(self) -> np.ndarray:
        """(n, 3) a point on each joint axis at q = 0."""
        return _ro(np.array([j.point_m for j in self.joints]))

    @cached_property
    def twists(self) -> np.ndarray:
        """(n, 6) spatial twists (v, w) with v = -w x q."""
        w = self.omega
        return _ro(np.hstack([-np.cross(w, self.axis_points_m), w]))

    @cached_property
    def q_min_rad(self) -> np.ndarray:
        return _ro(np.array([j.q_min_rad for j in self.joints]))

    @cached_property
    def q_max_rad(self) -> np.ndarray:
        return _ro(np.array([j.q_max_rad for j in self.joints]))

    @cached_property
    def speed_limit_rad_s(self) -> np.ndarray:
        return _ro(np.array([j.speed_limit_rad_s for j in self.joints]))

    @cached_property
    def p_antg_kpa(self) -> np.ndarray:
        return _ro(np.array([j.p_antg_kpa for j in self.joints]))

    @cached_property
    def pairs(self) -> np.ndarray:
        """(n_joints, 2) global actuator indices (act0, act1) per joint."""
        return _ro(np.array([[j.act0, j.act1] for j in self.joints], dtype=np.int64))

    @cached_property
    def p_min_kpa(self) -> np.ndarray:
        return _ro(np.array([a.p_min_kpa for a in self.actuators]))

    @cached_property
    def p_max_kpa(self) -> np.ndarray:
        return _ro(np.array([a.p_max_kpa for a in self.actuators]))

    @cached_property
    def addresses(self) -> np.ndarray:
        return _ro(np.array([a.address for a in self.actuators], dtype=np.int64))

    @cached_property
    def tool_offset(self) -> np.ndarray:
        """4x4 tool frame at q = 0 (base frame): translation to the tool point, no rotation."""
        g = np.eye(4)
        g[:3, 3] = self.tool_point_m
        return _ro(g)

    @cached_property
    def link_frames0(self) -> np.ndarray:
        """(n, 4, 4) frame of link j at q = 0: at its joint's axis point, base-aligned."""
        g = np.tile(np.eye(4), (self.n_joints, 1, 1))
        g[:, :3, 3] = self.axis_points_m
        return _ro(g)

    @property
    def wand_id(self) -> int:
        """The hand-held wand's rigid body id (0: this arm's layout has none)."""
        return int(self.spec.mocap.wand_id)

    def piece_link(self, piece: int) -> int:
        """Link index of rigid piece ``piece`` (0 = base -> -1)."""
        return -1 if piece == 0 else 4 * piece - 1

    @cached_property
    def encoder_directions(self) -> np.ndarray:
        """(n,) +1 / -1: how each joint's angle sensor is mounted (``[encoders]``)."""
        d = self.spec.encoders.direction or (1,) * self.n_joints
        return _ro(np.array(d, dtype=float))

    @cached_property
    def digest(self) -> str:
        """A fingerprint of the description's content (not its comments or layout) that a joint
        calibration depends on: a calibration file records it, and is refused by an arm whose
        digest differs. The mocap layout (the bodies, the wand) is left out: it does not move
        a joint's zero, and naming the wand must not void every encoder calibration."""
        spec = {k: v for k, v in dataclasses.asdict(self.spec).items() if k != "mocap"}
        blob = json.dumps(spec, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]


def _ro(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def default_arm_path() -> Path:
    return deploy_dir() / "arms" / "umarm.toml"


def load_arm(path: str | Path | None = None) -> ArmDescription:
    """Load and validate an arm description; errors name the file and the key."""
    path = Path(path) if path is not None else default_arm_path()
    spec = parse(ArmFile, load_toml(path), file=path)
    return build_arm(spec, path)


def build_arm(spec: ArmFile, path: Path) -> ArmDescription:
    n = len(spec.segment)
    if not 2 <= n <= 6:
        raise ConfigError(path, "segment", f"an arm has 2 to 6 segments, this file has {n}")
    act = spec.actuation
    flat = sorted(i for p in act.pairs for i in p)
    if flat != list(range(8)):
        raise ConfigError(path, "actuation.pairs",
                          f"must use each local actuator 0-7 exactly once, got {act.pairs}")
    if set(act.sign) - {1, -1}:
        raise ConfigError(path, "actuation.sign", "each sign must be 1 or -1")
    if act.p_min_kpa >= act.p_max_kpa:
        raise ConfigError(path, "actuation.p_min_kpa", "must be below p_max_kpa")
    addrs = [a for s in spec.segment for a in s.addresses]
    reserved = {spec.bus.gripper_address, spec.bus.broadcast_address}
    for i, a in enumerate(addrs):
        key = f"segment[{i // 8}].addresses[{i % 8}]"
        if not 0 <= a <= 9998:
            raise ConfigError(path, key, f"address {a} outside 0-9998")
        if a in reserved:
            raise ConfigError(path, key, f"address {a} is the gripper or broadcast address")
        if addrs.index(a) != i:
            raise ConfigError(path, key, f"address {a} is used twice")

    joints: list[Joint] = []
    actuators: list[Actuator | None] = [None] * (8 * n)
    links: list[Link] = [Link("base", -1, 0.0, np.zeros(3), "base")]
    centres: list[np.ndarray] = []
    depth = 0.0
    for s, seg in enumerate(spec.segment):
        skey = f"segment[{s}]"
        depth += seg.spacer_m if s > 0 else 0.0
        if s == 0 and seg.spacer_m != 0.0:
            raise ConfigError(path, f"{skey}.spacer_m",
                              "the first segment's spacer must be 0 (the base frame is at its "
                              "top U-joint)")
        top = np.array([0.0, 0.0, -depth])
        bottom = np.array([0.0, 0.0, -(depth + seg.length_m)])
        centres += [top, bottom]
        axes = []
        for name, pair in (("top_axes", seg.top_axes), ("bottom_axes", seg.bottom_axes)):
            a = np.array(pair, dtype=float)
            norms = np.linalg.norm(a, axis=1)
            if np.any(norms < 1e-9):
                raise ConfigError(path, f"{skey}.{name}", "axes must be non-zero")
            a /= norms[:, None]
            if abs(a[0] @ a[1]) > 1e-6 or abs(a[0, 2]) > 1e-6 or abs(a[1, 2]) > 1e-6:
                raise ConfigError(path, f"{skey}.{name}",
                                  "the two axes of a U-joint must be perpendicular and "
                                  "horizontal at q = 0")
            axes.append(a)
        lim = _limits(seg, path, skey)
        for k in range(4):
            j = 4 * s + k
            a0, a1 = act.pairs[k]
            if act.sign[k] < 0:
                a0, a1 = a1, a0
            joints.append(Joint(
                index=j,
                name=f"s{s + 1}_{'top' if k < 2 else 'bot'}_{'ab'[k % 2]}",
                segment=s,
                axis=axes[k // 2][k % 2].copy(),
                point_m=(top if k < 2 else bottom).copy(),
                q_min_rad=lim[0][k], q_max_rad=lim[1][k],
                speed_limit_rad_s=seg.speed_limit_rad_s,
                act0=8 * s + a0, act1=8 * s + a1,
                p_antg_kpa=seg.p_antg_kpa[k],
            ))
            if not act.p_min_kpa <= seg.p_antg_kpa[k] <= act.p_max_kpa:
                raise ConfigError(path, f"{skey}.p_antg_kpa[{k}]",
                                  f"{seg.p_antg_kpa[k]} outside [p_min_kpa, p_max_kpa]")
        piece_above = -1 if s == 0 else 4 * s - 1
        rod = 4 * s + 1
        piece_below = 4 * s + 3
        aa, ao = seg.ring_offset_m, seg.ring_radius_m
        for k in range(8):
            g = 8 * s + k
            joint = next(jj for jj in range(4) if k in act.pairs[jj])
            side = act.pairs[joint].index(k)
            if act.sign[joint] < 0:
                side = 1 - side
            if k < 4:   # upper group: top plate -> lower ring of the rod
                d = UPPER_DIRS[k]
                anchor_a = top + d * seg.anchor_radius_top_m
                anchor_b = top + d * ao + np.array([0, 0, -(aa + seg.tube_m)])
                la, lb = piece_above, rod
            else:       # lower group: bottom plate -> upper ring of the rod
                d = LOWER_DIRS[k - 4]
                anchor_a = bottom + d * seg.anchor_radius_bottom_m
                anchor_b = top + d * ao + np.array([0, 0, -aa])
                la, lb = piece_below, rod
            actuators[g] = Actuator(
                index=g, segment=s, local=k, address=seg.addresses[k], joint=4 * s + joint,
                side=side, link_a=la, anchor_a_m=anchor_a, link_b=lb, anchor_b_m=anchor_b,
                mckibben=seg.mckibben, p_min_kpa=act.p_min_kpa, p_max_kpa=act.p_max_kpa)
        links += [
            Link(f"s{s + 1}_top_cross", 4 * s, 0.0, top.copy(), "cross"),
            Link(f"s{s + 1}_rod", rod, seg.rod_mass_kg, (top + bottom) / 2, "rod"),
            Link(f"s{s + 1}_bot_cross", 4 * s + 2, 0.0, bottom.copy(), "cross"),
            Link(f"piece{s + 1}", piece_below, seg.lower_mass_kg,
                 bottom + np.array([0, 0, seg.lower_com_m]), "piece"),
        ]
        depth += seg.length_m
    tool = centres[-1] + np.array(spec.tool.xyz_m)
    centres_a = np.array(centres)
    for a in (*[c.axis for c in joints], *[c.point_m for c in joints]):
        a.setflags(write=False)

    n_j = 4 * n
    if spec.encoders.direction and (len(spec.encoders.direction) != n_j
                                    or set(spec.encoders.direction) - {1, -1}):
        raise ConfigError(path, "encoders.direction",
                          f"needs {n_j} values, each 1 or -1, got {list(spec.encoders.direction)}")

    bodies_spec = spec.mocap.body or _default_bodies(n)
    bodies = []
    seen: set[int] = set()
    for i, b in enumerate(bodies_spec):
        key = f"mocap.body[{i}]"
        if b.id in seen:
            raise ConfigError(path, f"{key}.id", f"rigid body id {b.id} is used twice")
        seen.add(b.id)
        if not 0 <= b.piece <= n:
            raise ConfigError(path, f"{key}.piece", f"piece must be 0..{n}, got {b.piece}")
        if b.pivot == "tool":
            pivot = tool
        elif b.pivot.startswith("u") and b.pivot[1:].isdigit() and int(b.pivot[1:]) < 2 * n:
            pivot = centres_a[int(b.pivot[1:])]
        else:
            raise ConfigError(path, f"{key}.pivot",
                              f"expected 'u0'..'u{2 * n - 1}' or 'tool', got {b.pivot!r}")
        bodies.append(MocapBody(b.id, b.piece, -1 if b.piece == 0 else 4 * b.piece - 1,
                                pivot.copy()))
    if spec.mocap.wand_id < 0 or (spec.mocap.wand_id and spec.mocap.wand_id in seen):
        raise ConfigError(path, "mocap.wand_id", f"the wand needs its own rigid body id (> 0, not one of "
                          f"the arm's {sorted(seen)}), got {spec.mocap.wand_id}")
    return ArmDescription(
        file=path, spec=spec, joints=tuple(joints),
        actuators=tuple(a for a in actuators if a is not None), links=tuple(links),
        ujoint_centres_m=_ro(centres_a), tool_point_m=_ro(tool),
        mocap_bodies=tuple(bodies),
    )


def _limits(seg: SegmentSpec, path: Path, skey: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    if seg.q_min_rad is not None or seg.q_max_rad is not None:
        if seg.q_min_rad is None or seg.q_max_rad is None:
            raise ConfigError(path, f"{skey}.q_min_rad", "give both q_min_rad and q_max_rad")
        lo, hi = seg.q_min_rad, seg.q_max_rad
    elif seg.q_limit_rad is not None:
        lo, hi = (-seg.q_limit_rad,) * 4, (seg.q_limit_rad,) * 4
    else:
        raise ConfigError(path, f"{skey}.q_limit_rad", "missing (or give q_min_rad/q_max_rad)")
    for k in range(4):
        if not -math.pi / 2 < lo[k] < 0 < hi[k] < math.pi / 2:
            raise ConfigError(path, f"{skey}.q_min_rad[{k}]",
                              f"need -pi/2 < q_min < 0 < q_max < pi/2, got [{lo[k]}, {hi[k]}]")
    return lo, hi


def _default_bodies(n: int) -> tuple[MocapBodySpec, ...]:
    """The lab's layout generalised to n segments: one body per U-joint centre, then the rod."""
    out = [MocapBodySpec(1000, 0, "u0")]
    for u in range(1, 2 * n):
        out.append(MocapBodySpec(1000 + u, (u + 1) // 2, f"u{u}"))
    out.append(MocapBodySpec(1000 + 2 * n, n, "tool"))
    return tuple(out)


_ = in_range  # re-exported for node parameter checks

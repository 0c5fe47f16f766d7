"""Messages -> rerun archetypes: what the viewer draws, with no Zenoh and no rerun I/O.

:class:`Scene` takes decoded messages one at a time (``scene.on_message(msg)``) and returns an
:class:`Update`: archetypes to log at the message's ``t_meas_ns`` (``logs``), static ones logged
once (``static``), and scalar samples for time series (``scalars``, which the node batches into
columns). Heavy things -- the forward kinematics of a skeleton, the actuator colours, the tool
points, the per-actuator and per-joint series -- are decimated per stream to ``rate_hz``: of
the samples of one stream, at most one per ``1/rate_hz`` slot of ``t_meas_ns`` (slot =
``t_meas_ns // period_ns``) is drawn, the first of its slot. Light streams (tank, bus,
mission, health, events) are drawn on every sample.

Entity tree (``world/`` is the 3-D view, in metres; everything else is a time series or text):

    world/base                      the arm's mount (Transform3D from the arm description)
    world/base/arm/{ujoints,rods,pieces,actuators,tool}     skeleton from state/joints (FK)
    world/base/truth/{...}                                  skeleton from sim/truth
    world/base/tool/{target,commanded,actual}   points: cmd/ee, FK(cmd/joints), state/ee
    world/base/trace/{target,commanded,actual}              the last ``trace_points`` of each
    world/base/compliance           the compliance ellipsoid at the tool: Cx(state/joints,
                                    cmd/pressures) x compliance_force_n; compliance/{soft,stiff}_mm_n
    pressures/{cmd,sent,chamber}/aNN    kPa: cmd/pressures, bus/status, sim/truth
    supply/{tank_kpa,line_kpa}, supply/truth/{tank_kpa,line_kpa}, air/used_g
    bus/age/{max_ms,p99_ms}, bus/load/utilisation
    control/u/<joint>, control/gain, joints/{q,ref}/<joint> [rad]
    mission/{step,progress,elapsed_s,eta_s}, mission/status (text), mission/log
    health/<node>/{loop_hz,loop_p99_ms}, events (E-stop, mode changes, viz warnings)

The skeleton is drawn from the arm description only: every U-joint centre, actuator anchor
and the tool point rides one link (``Actuator.link_a/link_b``, link -1 = the base); at q = 0
the link frames are base-aligned translations (``arm.link_frames0``), so a point ``p0`` on
link ``l`` is at ``R_l(q) (p0 - o_l) + t_l(q)`` with ``o_l`` the link's origin at q = 0.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

from nodes.arm.compliance import ComplianceModel, task_compliance_m_n
from nodes.arm.description import ArmDescription
from nodes.arm.kinematics import kinematics_of
from nodes.arm.rotations import matrix_from_rpy, quat_xyzw_from_matrix
from nodes.config import at_least, positive
from schemas import (
    BatteryState,
    BusStatus,
    ControllerStatus,
    EStop,
    GripperCommand,
    Health,
    JointCommand,
    JointState,
    Message,
    MissionCommand,
    MissionStatus,
    PressureCommand,
    SimTruth,
    StiffnessCommand,
    TankState,
    ToolCommand,
    ToolState,
)

RgbaParam = tuple[int, int, int, int]


def _supply_md(m: MissionStatus) -> str:
    """The air and battery left, for the mission panel ("" when no power node reports)."""
    parts = []
    if m.air_remaining_s is not None:
        sig = f" ± {m.air_remaining_sigma_s:.0f}" if m.air_remaining_sigma_s is not None else ""
        wp = f" ({m.waypoints_left:.0f} waypoints)" if m.waypoints_left is not None else ""
        parts.append(f"air **{m.air_remaining_s:.0f}{sig} s**{wp}")
    if m.battery_remaining_s is not None:
        parts.append(f"battery **{m.battery_remaining_s / 60:.0f} min**")
    if not parts:
        return ""
    level = f" -- **{m.supply_level.upper()}**" if m.supply_level in ("low", "critical") else ""
    return "left: " + ", ".join(parts) + level + "\n\n"


def _rgba(v: Any) -> str | None:
    ok = isinstance(v, tuple | list) and len(v) == 4 and all(isinstance(c, int) and 0 <= c <= 255 for c in v)
    return None if ok else f"must be 4 integers 0-255 (r, g, b, a), got {v!r}"


@dataclass(frozen=True)
class SceneParams:
    """What is drawn and how often. Rates [Hz], lengths [m], colours RGBA 0-255."""

    # Heavy things (skeleton FK, actuator colours, tool points, per-actuator/per-joint series)
    # at most this often per stream; 30 Hz is smooth to the eye and a quarter of the 120 Hz
    # state rate, so the viewer never falls behind on a laptop.
    rate_hz: float = field(default=30.0, metadata={"check": positive})
    # Tool traces: a point appended (and the strip re-logged) at most this often; the strip
    # keeps the last ``trace_points`` (100 at 10 Hz = the last 10 s). Each re-log carries the
    # whole strip, so this bounds what a trace costs per second in a recording.
    trace_hz: float = field(default=10.0, metadata={"check": positive})
    trace_points: int = field(default=100, metadata={"check": at_least(2)})
    joint_series: bool = True          # per-joint angle series joints/{q,ref}/<joint>
    # The truth skeleton is drawn this far beside the estimated one [m], base frame: 0.5 m to
    # the right in the default view. (0, 0, 0) overlays them, so an estimation error shows as
    # a gap between the two, but each hides the other.
    truth_offset_m: tuple[float, float, float] = (0.3, 0.4, 0.0)
    mount: bool = True                 # place the base at the arm description's mount pose
    # Drawing radii [m]: a rod is a 12 mm tube, the actuators ~10 mm McKibben muscles.
    rod_radius_m: float = field(default=0.005, metadata={"check": positive})
    piece_radius_m: float = field(default=0.004, metadata={"check": positive})
    actuator_radius_m: float = field(default=0.004, metadata={"check": positive})
    ujoint_radius_m: float = field(default=0.009, metadata={"check": positive})
    tool_radius_m: float = field(default=0.012, metadata={"check": positive})
    trace_radius_m: float = field(default=0.002, metadata={"check": positive})
    arm_colour: RgbaParam = field(default=(210, 210, 215, 255), metadata={"check": _rgba})
    truth_colour: RgbaParam = field(default=(80, 200, 255, 110), metadata={"check": _rgba})
    target_colour: RgbaParam = field(default=(60, 220, 90, 255), metadata={"check": _rgba})
    commanded_colour: RgbaParam = field(default=(90, 140, 255, 255), metadata={"check": _rgba})
    actual_colour: RgbaParam = field(default=(255, 140, 40, 255), metadata={"check": _rgba})
    # The compliance ellipsoid at the tool (nodes/arm/compliance.py: Cx from the measured
    # posture and the commanded pressures, regulated chambers): its half-axes are the tool's
    # displacement under a push of ``compliance_force_n`` along each principal direction, so
    # at 1 N a 30 mm/N side shows 30 mm. At most ``compliance_hz`` (the model costs ~1 ms).
    compliance: bool = True
    compliance_hz: float = field(default=10.0, metadata={"check": positive})
    compliance_force_n: float = field(default=1.0, metadata={"check": positive})
    compliance_colour: RgbaParam = field(default=(255, 80, 200, 90), metadata={"check": _rgba})


# Pressure colour map (perceptually ordered, dark blue -> magenta -> yellow: matplotlib's
# "plasma" at 0, 1/4, 1/2, 3/4, 1). A style choice, not data.
_PLASMA = np.array([[13, 8, 135], [126, 3, 168], [204, 71, 120], [248, 149, 64], [240, 249, 33]],
                   dtype=float)


def pressure_colours(p_kpa: np.ndarray, p_min_kpa: np.ndarray, p_max_kpa: np.ndarray) -> np.ndarray:
    """(n,) pressures [kPa] -> (n, 4) uint8 RGBA, p_min dark blue to p_max yellow (clipped)."""
    p = np.asarray(p_kpa, dtype=float)
    x = np.clip((p - p_min_kpa) / np.maximum(np.asarray(p_max_kpa) - p_min_kpa, 1e-9), 0.0, 1.0)
    pos = x * (len(_PLASMA) - 1)
    i = np.minimum(pos.astype(int), len(_PLASMA) - 2)
    w = (pos - i)[..., None]
    rgb = _PLASMA[i] * (1 - w) + _PLASMA[i + 1] * w
    out = np.empty(p.shape + (4,), dtype=np.uint8)
    out[..., :3] = np.round(rgb).astype(np.uint8)
    out[..., 3] = 255
    return out


def packed(rgba: np.ndarray | tuple[int, int, int, int]) -> np.ndarray:
    """RGBA 0-255 (..., 4) -> packed 0xRRGGBBAA uint32 (...,): rerun's cheapest colour form."""
    c = np.asarray(rgba, dtype=np.uint32)
    return (c[..., 0] << 24) | (c[..., 1] << 16) | (c[..., 2] << 8) | c[..., 3]


def mount_transform(arm: ArmDescription) -> rr.Transform3D:
    """The base frame in the world (the arm description's mount: xyz [m], rpy [rad] = Rz Ry Rx)."""
    m = arm.spec.mount
    return rr.Transform3D(translation=m.xyz_m, mat3x3=matrix_from_rpy(m.rpy_rad))


# --- skeleton geometry ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Pose:
    """Posed drawing points, base frame [m]."""

    centres_m: np.ndarray      # (2S, 3) U-joint centres
    tool_m: np.ndarray         # (3,) tool point
    anchor_a_m: np.ndarray     # (A, 3) actuator plate-side anchors
    anchor_b_m: np.ndarray     # (A, 3) actuator rod-side anchors


class Skeleton:
    """The arm as points on links, posed by one FK call; strips for rods, pieces and actuators."""

    def __init__(self, arm: ArmDescription) -> None:
        self.arm = arm
        self.kin = kinematics_of(arm)
        S = arm.n_segments
        n = arm.n_joints
        # Which link each point rides. The top U-joint centre of segment s is the origin of
        # link 4s (its own first joint), the bottom one the origin of link 4s+2.
        c_links = np.array([4 * s + 2 * k for s in range(S) for k in (0, 1)])
        acts = arm.actuators
        pts0 = np.vstack([arm.ujoint_centres_m, arm.tool_point_m[None],
                          [a.anchor_a_m for a in acts], [a.anchor_b_m for a in acts]])
        links = np.concatenate([c_links, [n - 1], [a.link_a for a in acts], [a.link_b for a in acts]])
        origins0 = np.vstack([np.zeros(3), np.asarray(arm.link_frames0)[:, :3, 3]])
        self._idx = links + 1                        # into frames with the base prepended
        self._off = pts0 - origins0[self._idx]
        self._n_c, self._n_a = len(c_links), len(acts)
        # Rings: anchors on the same link at the same height at q = 0 form a plate (piece) or a
        # ring (rod), drawn as closed loops ordered by angle about their centroid.
        self.piece_loops: list[np.ndarray] = []
        self.rod_loops: list[np.ndarray] = []
        a0 = 2 * S + 1
        groups: dict[tuple[int, float], list[int]] = {}
        for i, a in enumerate(acts):
            groups.setdefault((a.link_a, round(float(a.anchor_a_m[2]), 6)), []).append(a0 + i)
            groups.setdefault((a.link_b, round(float(a.anchor_b_m[2]), 6)), []).append(a0 + len(acts) + i)
        rod_links = {4 * s + 1 for s in range(S)}
        for (link, _z), members in groups.items():
            if len(members) < 3:
                continue
            p = pts0[members]
            c = p.mean(axis=0)
            order = np.argsort(np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0]))
            loop = np.array(members)[order]
            loop = np.append(loop, loop[0])
            (self.rod_loops if link in rod_links else self.piece_loops).append(loop)
        # Rods: top to bottom centre of each segment. Pieces: bottom centre of a segment to
        # the top centre of the next (the spacer), and the last one to the tool point.
        rod_lines = [np.array([2 * s, 2 * s + 1]) for s in range(S)]
        piece_lines = [np.array([2 * s + 1, 2 * s + 2]) for s in range(S - 1)]
        piece_lines.append(np.array([2 * S - 1, 2 * S]))
        # Strips padded to one length (the last point repeated, which draws nothing more) so
        # rerun takes its fast path for a (k, L, 3) array instead of a list of strips.
        self.rod_idx = _pad(rod_lines + self.rod_loops)
        self.piece_idx = _pad(piece_lines + self.piece_loops)

    def points(self, q_rad: np.ndarray) -> np.ndarray:
        """(P, 3) every drawing point [m] at joint angles ``q_rad`` [rad], base frame."""
        F = self.kin.links(np.asarray(q_rad, dtype=float))
        R = np.concatenate([np.eye(3)[None], F[:, :3, :3]])[self._idx]
        t = np.concatenate([np.zeros((1, 3)), F[:, :3, 3]])[self._idx]
        return np.einsum("pij,pj->pi", R, self._off) + t

    def pose(self, q_rad: np.ndarray) -> Pose:
        P = self.points(q_rad)
        nc, na = self._n_c, self._n_a
        return Pose(centres_m=P[:nc], tool_m=P[nc], anchor_a_m=P[nc + 1:nc + 1 + na],
                    anchor_b_m=P[nc + 1 + na:])

    def strips(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rod strips (k, L, 3), piece strips (k', L', 3), actuator segments (A, 2, 3))."""
        nc, na = self._n_c, self._n_a
        acts = np.stack([P[nc + 1:nc + 1 + na], P[nc + 1 + na:]], axis=1)
        return P[self.rod_idx], P[self.piece_idx], acts


def _key_matches(pattern: str, key: str) -> bool:
    """``key`` is the message class's key (``health/{node}`` matches ``health/<any id>``)."""
    if "{" not in pattern:
        return key == pattern
    head = pattern.split("{", 1)[0]
    return key.startswith(head) and "/" not in key[len(head):] and len(key) > len(head)


def _pad(strips: list[np.ndarray]) -> np.ndarray:
    L = max(len(x) for x in strips)
    return np.array([np.concatenate([x, np.full(L - len(x), x[-1])]) for x in strips], dtype=np.int64)


# --- the scene ---------------------------------------------------------------------------------

@dataclass
class Update:
    """What one message changes: archetypes at ``t_ns`` [ns], static ones, scalar samples."""

    t_ns: int
    logs: list[tuple[str, Any]] = field(default_factory=list)
    static: list[tuple[str, Any]] = field(default_factory=list)
    scalars: list[tuple[str, float]] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.logs or self.static or self.scalars)


class Scene:
    """Turns decoded umarm messages into rerun archetypes for one arm."""

    def __init__(self, arm: ArmDescription, params: SceneParams = SceneParams()) -> None:
        self.arm = arm
        self.p = params
        self.skeleton = Skeleton(arm)
        self.set_rates(params)
        self._slot: dict[str, int] = {}
        self._traces: dict[str, deque[np.ndarray]] = {}
        self._seen: set[str] = set()
        self._last: dict[str, Any] = {}     # last values of text-worthy fields, to log changes
        # Latest actuator pressures for the colours: (t_meas_ns, p_kpa), from cmd/pressures
        # or bus/status, whichever is newer.
        self._p_colour: tuple[int, np.ndarray] | None = None
        self._p_cmd: np.ndarray | None = None          # the latest cmd/pressures [kPa]
        self._compliance: ComplianceModel | None = None
        self.act_names = [f"a{a.index:02d}" for a in arm.actuators]
        self.joint_names = arm.joint_names()
        self.ignored = 0                    # valid messages the scene does not draw
        self._styles_by_path = self._series_styles()

    def set_rates(self, params: SceneParams) -> None:
        """The decimation rates (``rate_hz``, ``trace_hz``, ``compliance_hz``) from ``params``; the
        next sample of each stream is drawn on the new slots (``umarm param set viz``)."""
        self.p = params
        self._period_ns = int(round(1e9 / params.rate_hz))
        self._trace_period_ns = int(round(1e9 / params.trace_hz))
        self._compliance_period_ns = int(round(1e9 / params.compliance_hz))

    # --- helpers -------------------------------------------------------------------------------
    def _due(self, stream: str, t_ns: int, period_ns: int | None = None) -> bool:
        """First sample of its slot of ``t_meas_ns`` for this stream (the decimation rule)."""
        slot = t_ns // (period_ns or self._period_ns)
        if self._slot.get(stream) == slot:
            return False
        self._slot[stream] = slot
        return True

    def _changed(self, name: str, value: Any) -> bool:
        if name in self._last and self._last[name] == value:
            return False
        self._last[name] = value
        return True

    def _series(self, u: Update, parent: str, names: Iterable[str], values: np.ndarray) -> None:
        u.scalars += [(f"{parent}/{name}", float(v)) for name, v in zip(names, values, strict=True)]

    def _event(self, u: Update, text: str, level: str = "INFO") -> None:
        u.logs.append(("events", rr.TextLog(text, level=level)))

    # --- static scene ------------------------------------------------------------------------
    def static(self) -> list[tuple[str, Any]]:
        """Logged once at start: axes, the mount, the 3-D styles. (A series' name and colour
        are logged with its first sample, so a stream that never comes leaves no entity.)"""
        p = self.p
        out: list[tuple[str, Any]] = [("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP)]
        out.append(("world/base", mount_transform(self.arm) if p.mount else rr.Transform3D()))
        out.append(("world/base/truth", rr.Transform3D(translation=p.truth_offset_m)))
        return out + self._styles()

    def _series_styles(self) -> dict[str, Any]:
        """SeriesLines (name, colour) per time-series entity."""
        out: list[tuple[str, Any]] = []
        colours = pressure_colours(np.linspace(0, 1, len(self.act_names)), 0.0, 1.0)
        for group in ("cmd", "sent", "chamber"):
            for a, name, c in zip(self.arm.actuators, self.act_names, colours, strict=True):
                label = f"{name} j{a.joint} {'+-'[a.side]} addr {a.address} ({group})"
                out.append((f"pressures/{group}/{name}", rr.SeriesLines(names=label, colors=c, widths=1.0)))
        named = {
            "supply/tank_kpa": ("tank (bus)", (230, 80, 80, 255)),
            "supply/line_kpa": ("supply line (bus)", (80, 160, 230, 255)),
            "supply/truth/tank_kpa": ("tank (sim truth)", (255, 170, 170, 255)),
            "supply/truth/line_kpa": ("supply line (sim truth)", (170, 210, 255, 255)),
            "air/used_g": ("air used (sim truth)", (200, 200, 200, 255)),
            "bus/age/max_ms": ("setpoint age max", (240, 90, 90, 255)),
            "bus/age/p99_ms": ("setpoint age p99", (240, 190, 60, 255)),
            "bus/load/utilisation": ("bus utilisation", (120, 200, 120, 255)),
            "mission/step": ("step", (200, 200, 255, 255)),
            "mission/progress": ("progress (step / n)", (140, 220, 140, 255)),
            "mission/elapsed_s": ("elapsed", (200, 200, 200, 255)),
            "mission/eta_s": ("ETA", (255, 200, 120, 255)),
            "control/gain": ("gain", (200, 200, 200, 255)),
        }
        for path, (name, c) in named.items():
            out.append((path, rr.SeriesLines(names=name, colors=c, widths=1.5)))
        jc = pressure_colours(np.linspace(0, 1, len(self.joint_names)), 0.0, 1.0)
        for group in ("q", "ref"):
            for name, c in zip(self.joint_names, jc, strict=True):
                out.append((f"joints/{group}/{name}", rr.SeriesLines(names=f"{name} ({group})", colors=c)))
        for name, c in zip(self.joint_names, jc, strict=True):
            out.append((f"control/u/{name}", rr.SeriesLines(names=name, colors=c)))
        return dict(out)

    # --- per message -------------------------------------------------------------------------
    def on_message(self, msg: Message, key: str | None = None, t_ns: int | None = None) -> Update:
        """The archetypes and samples one decoded message adds (possibly none: decimated).

        ``key`` is the key relative to ``umarm/<robot>/`` it came on: a message on a key that
        is not its type's (e.g. the probe's PressureCommand on ``probe/in``) is not drawn.
        ``t_ns`` [ns] overrides the time (default the message's ``t_meas_ns``).
        """
        u = Update(t_ns=int(msg.t_meas_ns if t_ns is None else t_ns))
        handler = self._HANDLERS.get(type(msg))
        if handler is None or (key is not None and not _key_matches(type(msg).KEY, key)):
            self.ignored += 1
            return u
        handler(self, msg, u)
        for path, _ in u.scalars:
            if path not in self._seen:
                self._seen.add(path)
                style = self._styles_by_path.get(path)
                if style is not None:
                    u.static.append((path, style))
        return u

    def _styles(self) -> list[tuple[str, Any]]:
        """Radii, constant colours and labels, logged static once: each frame then carries the
        geometry only (half the cost of a log call, and of its bytes in a recording)."""
        p = self.p
        out: list[tuple[str, Any]] = []
        for root, colour, label in (("world/base/arm", p.arm_colour, "estimated"),
                                    ("world/base/truth", p.truth_colour, "sim truth")):
            col = int(packed(colour))
            out += [
                (f"{root}/ujoints", rr.Points3D.from_fields(radii=p.ujoint_radius_m, colors=col)),
                (f"{root}/rods", rr.LineStrips3D.from_fields(radii=p.rod_radius_m, colors=col)),
                (f"{root}/pieces", rr.LineStrips3D.from_fields(radii=p.piece_radius_m, colors=col)),
                (f"{root}/actuators", rr.LineStrips3D.from_fields(radii=p.actuator_radius_m)),
                (f"{root}/tool", rr.Points3D.from_fields(radii=p.tool_radius_m, colors=col, labels=label)),
            ]
        out.append(("world/base/compliance", rr.Ellipsoids3D.from_fields(
            colors=int(packed(p.compliance_colour)), labels=f"Cx x {p.compliance_force_n:g} N",
            fill_mode=rr.components.FillMode.Solid)))
        for name, colour in (("target", p.target_colour), ("commanded", p.commanded_colour),
                             ("actual", p.actual_colour)):
            col = int(packed(colour))
            out += [
                (f"world/base/tool/{name}", rr.Points3D.from_fields(radii=p.tool_radius_m * 0.8, colors=col)),
                (f"world/base/trace/{name}", rr.LineStrips3D.from_fields(radii=p.trace_radius_m, colors=col)),
            ]
        return out

    def _skeleton(self, u: Update, root: str, q: np.ndarray, alpha: int, p_kpa: np.ndarray | None) -> None:
        P = self.skeleton.points(q).astype(np.float32)
        rods, pieces, acts = self.skeleton.strips(P)
        nc = len(self.arm.ujoint_centres_m)
        if p_kpa is None:
            act_col: Any = int(packed((150, 150, 150, 160)))
        else:
            c = pressure_colours(p_kpa, self.arm.p_min_kpa, self.arm.p_max_kpa)
            c[:, 3] = alpha          # a translucent skeleton gets translucent actuators
            act_col = packed(c)
        u.logs += [
            (f"{root}/ujoints", rr.Points3D(P[:nc])),
            (f"{root}/rods", rr.LineStrips3D(rods)),
            (f"{root}/pieces", rr.LineStrips3D(pieces)),
            (f"{root}/actuators", rr.LineStrips3D.from_fields(strips=acts, colors=act_col)),
            (f"{root}/tool", rr.Points3D(P[nc:nc + 1])),
        ]

    def _tool(self, u: Update, name: str, p_m: np.ndarray) -> None:
        u.logs.append((f"world/base/tool/{name}", rr.Points3D(np.reshape(p_m, (1, 3)).astype(np.float32))))

    def _trace(self, u: Update, name: str, p_m: np.ndarray) -> None:
        if not self._due(f"trace/{name}", u.t_ns, self._trace_period_ns):
            return
        tr = self._traces.setdefault(name, deque(maxlen=self.p.trace_points))
        tr.append(np.array(p_m, dtype=np.float32))
        if len(tr) >= 2:
            u.logs.append((f"world/base/trace/{name}", rr.LineStrips3D(np.array(tr)[None])))

    def _colour_pressures(self, t_ns: int, p_kpa: np.ndarray) -> None:
        if self._p_colour is None or t_ns >= self._p_colour[0]:
            self._p_colour = (t_ns, np.asarray(p_kpa, dtype=float))

    def _joint_state(self, m: JointState, u: Update) -> None:
        if not self._due("state/joints", u.t_ns):
            return
        p_kpa = None if self._p_colour is None else self._p_colour[1]
        self._skeleton(u, "world/base/arm", m.q_rad, self.p.arm_colour[3], p_kpa)
        if self.p.joint_series:
            self._series(u, "joints/q", self.joint_names, m.q_rad)
        if self.p.compliance and self._p_cmd is not None and np.all(m.valid) \
                and self._due("compliance", u.t_ns, self._compliance_period_ns):
            self._ellipsoid(u, np.asarray(m.q_rad, dtype=float), self._p_cmd)

    def _ellipsoid(self, u: Update, q: np.ndarray, p_kpa: np.ndarray) -> None:
        if self._compliance is None:
            self._compliance = ComplianceModel(self.arm)
        try:
            Cx = task_compliance_m_n(self._compliance.posture(q), p_kpa)
        except np.linalg.LinAlgError:
            return
        lam, V = np.linalg.eigh(Cx)
        if lam[0] <= 0 or not np.all(np.isfinite(lam)):
            if self._changed("compliance unstable", True):
                self._event(u, "compliance: the posture is not a stable equilibrium at these pressures",
                            "WARN")
            return
        self._last["compliance unstable"] = False
        if np.linalg.det(V) < 0:
            V[:, 0] = -V[:, 0]
        half = (lam * self.p.compliance_force_n).astype(np.float32)
        centre = self.skeleton.kin.position(q).astype(np.float32)
        u.logs.append(("world/base/compliance", rr.Ellipsoids3D(
            centers=centre[None], half_sizes=half[None],
            quaternions=[rr.Quaternion(xyzw=quat_xyzw_from_matrix(V))])))
        # the two tangent-plane principal compliances (the third, along the spine, is ~0)
        u.scalars += [("compliance/soft_mm_n", float(lam[2] * 1e3)),
                      ("compliance/stiff_mm_n", float(lam[1] * 1e3))]

    def _truth(self, m: SimTruth, u: Update) -> None:
        if not self._due("sim/truth", u.t_ns):
            return
        self._skeleton(u, "world/base/truth", m.q_rad, self.p.truth_colour[3], m.p_chamber_kpa)
        self._series(u, "pressures/chamber", self.act_names, m.p_chamber_kpa)
        u.scalars += [("supply/truth/tank_kpa", m.p_tank_kpa), ("supply/truth/line_kpa", m.p_supply_kpa),
                      ("air/used_g", m.air_used_g)]

    def _tool_state(self, m: ToolState, u: Update) -> None:
        was_valid = self._last.get("state/ee valid")
        self._last["state/ee valid"] = bool(m.valid)
        if not m.valid:
            if was_valid is not False:
                self._event(u, "tool pose lost (state/ee invalid)", "WARN")
            return
        if was_valid is False:
            self._event(u, "tool pose tracked again")
        if self._due("state/ee", u.t_ns):
            self._tool(u, "actual", m.p_m)
        self._trace(u, "actual", m.p_m)

    def _tool_command(self, m: ToolCommand, u: Update) -> None:
        if self._due("cmd/ee", u.t_ns):
            self._tool(u, "target", m.p_m)
        self._trace(u, "target", m.p_m)

    def _joint_command(self, m: JointCommand, u: Update) -> None:
        if self._changed("cmd/joints reachable", m.reachable):
            self._event(u, "IK: target reachable" if m.reachable else
                        "IK: target outside the workspace, nearest point used",
                        "INFO" if m.reachable else "WARN")
        due = self._due("cmd/joints", u.t_ns)
        trace_due = self._slot.get("trace/commanded") != u.t_ns // self._trace_period_ns
        if not (due or trace_due):
            return
        p_m = self.skeleton.kin.position(m.q_rad)
        if due:
            self._tool(u, "commanded", p_m)
            if self.p.joint_series:
                self._series(u, "joints/ref", self.joint_names, m.q_rad)
        self._trace(u, "commanded", p_m)

    def _pressures(self, m: PressureCommand, u: Update) -> None:
        self._colour_pressures(u.t_ns, m.p_kpa)
        self._p_cmd = np.asarray(m.p_kpa, dtype=float)
        if self._due("cmd/pressures", u.t_ns):
            self._series(u, "pressures/cmd", self.act_names, m.p_kpa)

    def _bus(self, m: BusStatus, u: Update) -> None:
        self._colour_pressures(u.t_ns, m.p_sent_kpa)
        self._series(u, "pressures/sent", self.act_names, m.p_sent_kpa)
        u.scalars += [("bus/age/max_ms", m.age_max_ms), ("bus/age/p99_ms", m.age_p99_ms),
                      ("bus/load/utilisation", m.utilisation)]
        if self._changed("bus", (m.link, m.mode, m.estop)):
            bad = m.mode in ("hold", "safe") or m.link != "up"
            level = "ERROR" if m.estop else ("WARN" if bad else "INFO")
            latched = ", E-STOP latched" if m.estop else ""
            self._event(u, f"bus: link {m.link}, bridge {m.mode}{latched}", level)

    def _tank(self, m: TankState, u: Update) -> None:
        if m.p_tank_kpa is not None:
            u.scalars.append(("supply/tank_kpa", m.p_tank_kpa))
        if m.p_supply_kpa is not None:
            u.scalars.append(("supply/line_kpa", m.p_supply_kpa))
        if m.remaining_s is not None:
            u.scalars.append(("left/air_s", m.remaining_s))
        if self._changed("air level", m.level) and m.level in ("low", "critical"):
            left = f", {m.remaining_s:.0f} s left" if m.remaining_s is not None else ""
            self._event(u, f"air {m.level.upper()} ({m.source}){left}",
                        "ERROR" if m.level == "critical" else "WARN")

    def _battery(self, m: BatteryState, u: Update) -> None:
        if m.v_v is not None:
            u.scalars.append(("battery/v", m.v_v))
        if m.i_a is not None:
            u.scalars.append(("battery/i_a", m.i_a))
        if m.remaining_s is not None:
            u.scalars.append(("left/battery_s", m.remaining_s))
        if self._changed("battery level", m.level) and m.level in ("low", "critical"):
            soc = f", {m.soc * 100:.0f} % charge" if m.soc is not None else ""
            self._event(u, f"battery {m.level.upper()}{soc}", "ERROR" if m.level == "critical" else "WARN")

    def _control(self, m: ControllerStatus, u: Update) -> None:
        if self._changed("control", (m.mode, m.feedforward)):
            self._event(u, f"controller: {m.mode}, feedforward {'on' if m.feedforward else 'off'}",
                        "WARN" if m.mode == "hold" else "INFO")
        if self._due("control/status", u.t_ns):
            self._series(u, "control/u", self.joint_names, m.u)
            u.scalars.append(("control/gain", m.gain))

    def _mission(self, m: MissionStatus, u: Update) -> None:
        n = max(m.n_steps, 1)
        u.scalars += [("mission/step", float(m.step)), ("mission/progress", m.step / n),
                      ("mission/elapsed_s", m.elapsed_s), ("mission/eta_s", m.eta_s)]
        text = (f"### {m.mission or '(no mission)'}\n\n**{m.state}** -- step **{m.step} / {m.n_steps}**"
                f" ({m.step_kind or '-'})\n\nelapsed {m.elapsed_s:.1f} s, ETA {m.eta_s:.1f} s\n\n"
                f"{_supply_md(m)}{m.message}")
        u.logs.append(("mission/status", rr.TextDocument(text, media_type="text/markdown")))
        if self._changed("mission", (m.mission, m.state, m.step, m.message)):
            level = {"failed": "ERROR", "aborted": "WARN"}.get(m.state, "INFO")
            u.logs.append(("mission/log", rr.TextLog(
                f"{m.mission}: {m.state}, step {m.step}/{m.n_steps} {m.step_kind}, "
                f"ETA {m.eta_s:.0f} s. {m.message}".rstrip(), level=level)))

    def _estop(self, m: EStop, u: Update) -> None:
        self._event(u, f"E-stop {m.action}: {m.reason}", "ERROR" if m.action == "engage" else "WARN")

    def _health(self, m: Health, u: Update) -> None:
        h = f"health/{m.node}"
        u.scalars += [(f"{h}/loop_hz", m.loop_hz), (f"{h}/loop_p99_ms", m.loop_p99_ms)]
        if m.invalid and self._changed(f"health {m.node} invalid", m.invalid):
            self._event(u, f"{m.node}: {m.invalid} invalid samples so far", "WARN")

    def _stiffness(self, m: StiffnessCommand, u: Update) -> None:
        self._event(u, f"stiffness p_antg = {np.round(m.p_antg_kpa, 1).tolist()} kPa")

    def _gripper(self, m: GripperCommand, u: Update) -> None:
        self._event(u, f"gripper -> {m.angle_deg:.0f} deg")

    def _mission_cmd(self, m: MissionCommand, u: Update) -> None:
        self._event(u, f"mission command: {m.action} {m.mission}".rstrip())

    _HANDLERS: dict[type, Any] = {
        JointState: _joint_state, SimTruth: _truth, ToolState: _tool_state, ToolCommand: _tool_command,
        JointCommand: _joint_command, PressureCommand: _pressures, BusStatus: _bus, TankState: _tank,
        BatteryState: _battery, ControllerStatus: _control, MissionStatus: _mission, EStop: _estop,
        Health: _health,
        StiffnessCommand: _stiffness, GripperCommand: _gripper, MissionCommand: _mission_cmd,
    }

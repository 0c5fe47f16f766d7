"""A Motive emulator: a NatNet server on loopback streaming the arm's rigid bodies.

It answers what our client (and OptiTrack's SDK clients) send on the command port: connect and
discovery (server info), model-definition requests (one rigid-body description per body),
keep-alives, echo requests (clock sync), a few text requests, disconnects. It streams
``NAT_FRAMEOFDATA`` at ``rate_hz`` in the NatNet 3.0 or 4.1 layout, multicast (to
``multicast_group:data_port`` through the loopback interface only: IP_MULTICAST_IF = the bind
address, TTL ``multicast_ttl`` (0: never leaves the host), loop on) or unicast (to every client
that connected or sent a keep-alive within ``client_timeout_s``, at the address it sent from).
It refuses to bind or multicast on anything but a loopback address.

The bodies are attached as in the lab (hardware-facts section 5, ``arm.mocap_bodies``): each
rides on a rigid piece, pivot at its U-joint centre (or the tool point), axes parallel to the
piece's frame unless an ``offsets`` transform says otherwise (what a zero-pose calibration must
recover). No body rides on a central rod. Body poses come from ``piece_poses() -> (n_pieces, 4,
4)``, the world frame of every piece (piece 0 = base), which the plant provides; in tests FK of
the arm description does.

Each frame samples the poses at its camera mid-exposure time and leaves ``latency_s`` later
(Motive's system latency; ``software_latency_s`` of it after "camera data received"), with the
frame's three timestamps in a server clock of ``clock_hz`` ticks per second derived from the
injected clock. Configurable imperfections: Gaussian noise (``noise_position_m`` per axis,
``noise_orientation_rad`` per axis of a body-frame rotation vector), dropped frames (random with
``drop_probability`` or :meth:`drop_next`), and lost bodies (:meth:`set_lost`: ``"untracked"``
sends the body with its tracking-valid bit off and a zero pose, ``"absent"`` leaves it out).
"""

from __future__ import annotations

import ipaddress
import logging
import math
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field, replace
from typing import Literal, Protocol

import numpy as np

from ..arm.description import ArmDescription
from ..arm.rotations import exp_so3, quat_xyzw_from_matrix
from ..config import in_open_range, non_negative, port_or_any, positive
from ..errors import TransportError
from ..estimator import natnet as nn

log = logging.getLogger(__name__)

LostMode = Literal["untracked", "absent"]


@dataclass(frozen=True)
class MotiveParams:
    """The emulator's settings. Defaults: Motive's ports and group on loopback, 120 Hz, NatNet
    4.1 (Motive 3.1), 0.2 mm / 1 mrad noise, 5 ms system latency."""

    address: str = "127.0.0.1"
    command_port: int = field(default=1510, metadata={"check": port_or_any})
    data_port: int = field(default=1511, metadata={"check": port_or_any})
    multicast: bool = True
    multicast_group: str = "239.255.42.99"
    multicast_ttl: int = field(default=0, metadata={"check": lambda v: None if 0 <= v <= 1 else
                                                     f"must be 0 or 1 (never leave the host), got {v}"})
    natnet_version: str = "4.1"
    rate_hz: float = field(default=120.0, metadata={"check": positive})
    clock_hz: int = field(default=10_000_000, metadata={"check": positive})
    noise_position_m: float = field(default=0.0002, metadata={"check": non_negative})
    noise_orientation_rad: float = field(default=0.001, metadata={"check": non_negative})
    latency_s: float = field(default=0.005, metadata={"check": non_negative})
    software_latency_s: float = field(default=0.001, metadata={"check": non_negative})
    drop_probability: float = field(default=0.0, metadata={"check": in_open_range(0.0, 1.0, closed_lo=True)})
    markers_per_body: int = field(default=0, metadata={"check": non_negative})
    marker_radius_m: float = field(default=0.03, metadata={"check": positive})
    client_timeout_s: float = field(default=5.0, metadata={"check": positive})
    first_frame: int = 1
    seed: int = 0
    app_name: str = "Motive"
    app_version: str = "3.1.0.0"

    def __post_init__(self) -> None:
        for name in ("address",):
            if not ipaddress.ip_address(getattr(self, name)).is_loopback:
                raise ValueError(f"{name} must be a loopback address (the emulator never uses a "
                                 f"real interface), got {getattr(self, name)!r}")
        if not ipaddress.ip_address(self.multicast_group).is_multicast:
            raise ValueError(f"multicast_group {self.multicast_group} is not a multicast address")
        v = nn.NatNetVersion.parse(self.natnet_version)
        if (v.major, v.minor) < nn.SUPPORTED_MIN:
            raise ValueError(f"natnet_version {v} is not supported (3.0 or later)")
        if self.software_latency_s > self.latency_s:
            raise ValueError("software_latency_s must not exceed latency_s")

    @property
    def version(self) -> nn.NatNetVersion:
        return nn.NatNetVersion.parse(self.natnet_version)


class Clock(Protocol):
    def monotonic_ns(self) -> int: ...


class SystemClock:
    monotonic_ns = staticmethod(time.monotonic_ns)


@dataclass(frozen=True)
class EmulatedBody:
    """A streamed rigid body: Motive id and name, the piece it rides on (-1: none, a free body
    such as the wand), and its frame in the piece's frame (4x4)."""

    id: int
    name: str
    piece: int
    piece_T_body: np.ndarray


@dataclass(frozen=True, slots=True)
class FrameRecord:
    """What the emulator did with one frame number (for tests): mid-exposure and send times in
    the injected clock [ns] (sent 0 if dropped)."""

    frame_number: int
    t_exposure_ns: int
    t_sent_ns: int
    dropped: bool


def piece_origins0(arm: ArmDescription) -> np.ndarray:
    """(n_pieces, 3) origin of each piece's frame at q = 0 (base frame)."""
    n = arm.n_segments
    out = np.zeros((n + 1, 3))
    for k in range(1, n + 1):
        out[k] = arm.link_frames0[arm.piece_link(k)][:3, 3]
    return out


def arm_bodies(arm: ArmDescription, offsets: Mapping[int, np.ndarray] | None = None
               ) -> tuple[EmulatedBody, ...]:
    """The arm's mocap bodies as the lab attaches them; ``offsets[id]`` (4x4) moves a body's frame
    away from its ideal one (at the pivot, axes of the piece): piece_T_body = ideal @ offset."""
    origins = piece_origins0(arm)
    out = []
    for b in arm.mocap_bodies:
        g = np.eye(4)
        g[:3, 3] = b.pivot_m - origins[b.piece]
        if offsets is not None and b.id in offsets:
            g = g @ np.asarray(offsets[b.id], dtype=float)
        out.append(EmulatedBody(b.id, f"umarm_{b.id}", b.piece, g))
    return tuple(out)


class MotiveEmulator:
    """The NatNet server. ``start()`` binds and runs the thread; ``stream=False`` answers
    requests but sends frames only when :meth:`publish` is called (deterministic tests)."""

    def __init__(self, arm: ArmDescription, piece_poses: Callable[[], np.ndarray],
                 params: MotiveParams = MotiveParams(), *,
                 offsets: Mapping[int, np.ndarray] | None = None,
                 only: Collection[int] | None = None,
                 free_bodies: Mapping[int, Callable[[int], np.ndarray]] | None = None,
                 clock: Clock | None = None) -> None:
        """``only``: stream and describe just these body ids (a Motive project in which the
        others were never created); default all of ``arm.mocap_bodies``. ``free_bodies``: bodies
        on no piece of the arm (the hand-held wand), id -> world pose (4x4) at a mid-exposure
        time [ns, the injected clock]."""
        self.arm = arm
        self.params = params
        self.version = params.version
        self.bodies = arm_bodies(arm, offsets)
        if only is not None:
            unknown = set(only) - {b.id for b in self.bodies}
            if unknown:
                raise KeyError(f"no bodies {sorted(unknown)}; bodies are {[b.id for b in self.bodies]}")
            self.bodies = tuple(b for b in self.bodies if b.id in set(only))
        self._free = dict(free_bodies or {})
        clash = set(self._free) & {b.id for b in self.bodies}
        if clash:
            raise KeyError(f"free bodies {sorted(clash)} have the ids of the arm's bodies")
        self.bodies += tuple(EmulatedBody(i, f"umarm_{i}", -1, np.eye(4)) for i in self._free)
        self._on_arm = [i for i, b in enumerate(self.bodies) if b.piece >= 0]
        self._piece_T = np.array([self.bodies[i].piece_T_body for i in self._on_arm]).reshape(-1, 4, 4)
        self._piece_poses = piece_poses
        self._clock = clock or SystemClock()
        self._rng = np.random.default_rng(params.seed)
        self._lock = threading.RLock()
        self._lost: dict[int, LostMode] = {}
        self._drop_next = 0
        # faults (the fault bench): each encoded frame -> the packets actually sent (none, one,
        # two, reordered with the next, corrupted); None: the frame as it is
        self.mangle: Callable[[bytes], list[bytes]] | None = None
        self._paused = False
        self._frame_number = params.first_frame
        self._t0_ns = 0
        self._clients: dict[tuple[str, int], int] = {}
        self._pending: deque[tuple[int, nn.FrameOfData, int]] = deque()
        self.history: deque[FrameRecord] = deque(maxlen=4096)
        self.requests_bad = 0
        self.frames_sent = 0
        self.pose_errors = 0
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stream = True
        self._stop = threading.Event()
        self._marker_offsets = self._make_marker_offsets()

    # --- lifecycle ---------------------------------------------------------------------------

    def start(self, *, stream: bool = True) -> MotiveEmulator:
        if self._thread is not None:
            return self
        p = self.params
        self._stream = stream
        self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._cmd.bind((p.address, p.command_port))
        self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._data.bind((p.address, 0))
        if p.multicast:
            self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(p.address))
            self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, p.multicast_ttl)
            self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        self._wake_r, self._wake_w = socket.socketpair()
        self._t0_ns = self._clock.monotonic_ns()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="motive-emulator", daemon=True)
        self._thread.start()
        log.info("motive emulator: NatNet %s on %s:%d, %s, %.0f Hz", self.version, p.address,
                 self.command_port, f"multicast {p.multicast_group}:{p.data_port}"
                 if p.multicast else "unicast", p.rate_hz)
        return self

    def stop(self) -> None:
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            if self._wake_w is not None:
                self._wake_w.send(b"x")
            thread.join(timeout=5.0)
        for s in (self._cmd, self._data, self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._cmd = self._data = self._wake_r = self._wake_w = None

    def __enter__(self) -> MotiveEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def command_port(self) -> int:
        """The bound command port (the real one when ``command_port`` was 0)."""
        if self._cmd is None:
            raise TransportError("motive emulator not started")
        return self._cmd.getsockname()[1]

    @property
    def clients(self) -> list[tuple[str, int]]:
        """Unicast clients currently subscribed (address they sent from); empty in multicast."""
        with self._lock:
            return list(self._clients)

    # --- imperfections -----------------------------------------------------------------------

    def set_lost(self, body_id: int, mode: LostMode | None) -> None:
        """Lose a body (``"untracked"`` or ``"absent"``) or bring it back (None)."""
        if body_id not in {b.id for b in self.bodies}:
            raise KeyError(f"no body {body_id}; bodies are {[b.id for b in self.bodies]}")
        with self._lock:
            if mode is None:
                self._lost.pop(body_id, None)
            elif mode in ("untracked", "absent"):
                self._lost[body_id] = mode
            else:
                raise ValueError(f"lost mode must be 'untracked', 'absent' or None, got {mode!r}")

    def drop_next(self, n: int = 1) -> None:
        """Do not send the next ``n`` frames (their numbers are used up, as when UDP drops)."""
        with self._lock:
            self._drop_next += n

    def pause(self, paused: bool = True) -> None:
        """Stop (or resume) streaming while still answering requests: a server that went quiet."""
        with self._lock:
            self._paused = paused

    # --- frames ------------------------------------------------------------------------------

    def ticks(self, t_ns: int) -> int:
        """The server clock (``clock_hz`` ticks per second) at host time ``t_ns``."""
        return t_ns * self.params.clock_hz // 1_000_000_000

    def build_frame(self, frame_number: int, t_exposure_ns: int) -> nn.FrameOfData:
        """Sample the piece poses now and make the frame for ``frame_number`` (no stamps sent)."""
        p = self.params
        poses = np.asarray(self._piece_poses(), dtype=float)
        n_pieces = self.arm.n_segments + 1
        if poses.shape != (n_pieces, 4, 4):
            raise ValueError(f"piece_poses() must return ({n_pieces}, 4, 4), got {poses.shape}")
        with self._lock:
            lost = dict(self._lost)
        g = np.empty((len(self.bodies), 4, 4))
        g[self._on_arm] = poses[[self.bodies[i].piece for i in self._on_arm]] @ self._piece_T
        for i in range(len(self._on_arm), len(self.bodies)):
            g[i] = self._free[self.bodies[i].id](t_exposure_ns)
        rot = g[:, :3, :3]
        pos = g[:, :3, 3].copy()
        if p.noise_orientation_rad > 0:
            rot = rot @ exp_so3(self._rng.normal(0.0, p.noise_orientation_rad, (len(self.bodies), 3)))
        if p.noise_position_m > 0:
            pos += self._rng.normal(0.0, p.noise_position_m, pos.shape)
        quat = quat_xyzw_from_matrix(rot)
        rbs = []
        marker_sets = []
        labeled = []
        for i, b in enumerate(self.bodies):
            mode = lost.get(b.id)
            if mode == "absent":
                continue
            if mode == "untracked":
                rbs.append(nn.RigidBody(b.id, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, 0))
                continue
            err = abs(float(self._rng.normal(0.0, p.noise_position_m))) if p.noise_position_m else 0.0
            rbs.append(nn.RigidBody(b.id, tuple(pos[i]), tuple(quat[i]), err, 1))
            if p.markers_per_body:
                pts = pos[i] + self._marker_offsets @ rot[i].T
                marker_sets.append(nn.MarkerSet(b.name, tuple(map(tuple, pts))))
                labeled += [nn.LabeledMarker((b.id << 16) | (k + 1), tuple(pt), 0.014, 0x0A, err)
                            for k, pt in enumerate(pts)]
        return nn.FrameOfData(
            frame_number=frame_number, rigid_bodies=tuple(rbs), marker_sets=tuple(marker_sets),
            labeled_markers=tuple(labeled),
            timestamp_s=(frame_number - p.first_frame) / p.rate_hz,
            stamp_mid_exposure=self.ticks(t_exposure_ns),
            stamp_data_received=self.ticks(t_exposure_ns + int((p.latency_s - p.software_latency_s) * 1e9)))

    def publish(self) -> int:
        """Build and send one frame now (mid-exposure ``latency_s`` ago); returns its number."""
        now = self._clock.monotonic_ns()
        with self._lock:
            number = self._frame_number
            self._frame_number += 1
        frame = self.build_frame(number, now - int(self.params.latency_s * 1e9))
        self._send_frame(number, frame, now - int(self.params.latency_s * 1e9))
        return number

    def _send_frame(self, number: int, frame: nn.FrameOfData, t_exposure_ns: int) -> None:
        p = self.params
        with self._lock:
            drop = self._drop_next > 0 or (p.drop_probability > 0
                                          and self._rng.random() < p.drop_probability)
            if self._drop_next > 0:
                self._drop_next -= 1
        if drop:
            self.history.append(FrameRecord(number, t_exposure_ns, 0, True))
            return
        now = self._clock.monotonic_ns()
        raw = nn.encode_frame(replace(frame, stamp_transmit=self.ticks(now)), self.version)
        packets = [raw] if self.mangle is None else self.mangle(raw)
        targets = self._targets(now)
        sock = self._data if p.multicast else self._cmd
        assert sock is not None
        for addr in targets:
            for pkt in packets:
                try:
                    sock.sendto(pkt, addr)
                except OSError as e:
                    log.warning("motive emulator: send to %s: %s", addr, e)
        self.frames_sent += 1
        self.history.append(FrameRecord(number, t_exposure_ns, now, False))

    def _targets(self, now: int) -> list[tuple[str, int]]:
        p = self.params
        if p.multicast:
            return [(p.multicast_group, p.data_port)]
        with self._lock:
            limit = now - int(p.client_timeout_s * 1e9)
            for addr in [a for a, t in self._clients.items() if t < limit]:
                del self._clients[addr]
            return list(self._clients)

    # --- the server thread -------------------------------------------------------------------

    def _run(self) -> None:
        p = self.params
        period_ns = 1_000_000_000 / p.rate_hz
        latency_ns = int(p.latency_s * 1e9)
        k = 0
        assert self._cmd is not None and self._wake_r is not None
        while not self._stop.is_set():
            now = self._clock.monotonic_ns()
            if self._stream:
                # frames whose exposure time has come: sample now, send latency_ns later
                due_k = int((now - self._t0_ns) // period_ns)
                if due_k >= k:
                    k = due_k + 1      # a late thread skips frames, as the cameras keep going
                    with self._lock:
                        paused = self._paused
                        number = p.first_frame + due_k
                        self._frame_number = max(self._frame_number, number + 1)
                    if not paused:
                        t_exp = self._t0_ns + int(due_k * period_ns)
                        try:
                            self._pending.append((number, self.build_frame(number, t_exp), t_exp))
                        except Exception as e:   # noqa: BLE001 - a plant bug must not kill the server
                            self.pose_errors += 1
                            if self.pose_errors == 1 or self.pose_errors % 1000 == 0:
                                log.error("motive emulator: frame %d: piece_poses failed "
                                          "(%d times): %r", number, self.pose_errors, e)
                while self._pending and now >= self._pending[0][2] + latency_ns:
                    number, frame, t_exp = self._pending.popleft()
                    self._send_frame(number, frame, t_exp)
                nxt = self._t0_ns + k * period_ns
                if self._pending:
                    nxt = min(nxt, self._pending[0][2] + latency_ns)
                timeout = min(max((nxt - self._clock.monotonic_ns()) / 1e9, 0.0), 0.005)
            else:
                timeout = 0.05
            ready, _, _ = select.select([self._cmd, self._wake_r], [], [], timeout)
            if self._wake_r in ready:
                return
            if self._cmd in ready:
                self._serve()

    def _serve(self) -> None:
        assert self._cmd is not None
        while True:
            try:
                data, addr = self._cmd.recvfrom(65536, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return
            except OSError as e:
                log.warning("motive emulator: recv: %s", e)
                return
            try:
                request = nn.decode(data)
            except nn.NatNetDecodeError as e:
                self.requests_bad += 1
                log.debug("motive emulator: bad request from %s: %s", addr, e)
                continue
            for reply in self._answer(request, addr):
                try:
                    self._cmd.sendto(reply, addr)
                except OSError as e:
                    log.warning("motive emulator: reply to %s: %s", addr, e)

    def _answer(self, request: nn.Packet, addr: tuple[str, int]) -> list[bytes]:
        p = self.params
        now = self._clock.monotonic_ns()
        if isinstance(request, nn.Connect):          # also Discovery
            if not p.multicast and not isinstance(request, nn.Discovery):
                with self._lock:
                    self._clients[addr] = now
            return [nn.encode(self.server_info())]
        if isinstance(request, nn.KeepAlive):
            if not p.multicast:
                with self._lock:
                    self._clients[addr] = now
            return []
        if isinstance(request, nn.Disconnect):
            with self._lock:
                self._clients.pop(addr, None)
            return []
        if isinstance(request, nn.RequestModelDef):
            return [nn.encode(self.model_definitions(), self.version)]
        if isinstance(request, nn.EchoRequest):
            return [nn.encode(nn.EchoResponse(request.client_stamp, self.ticks(now)))]
        if isinstance(request, nn.Request):
            cmd = request.command.split(",")[0]
            if cmd == "FrameRate":
                return [nn.encode(nn.Response.of_float(p.rate_hz))]
            if cmd == "Bitstream":
                return [nn.encode(nn.Response.of_text(f"Bitstream,{self.version.major}."
                                                      f"{self.version.minor}"))]
        return [nn.encode(nn.UnrecognizedRequest())]

    def server_info(self) -> nn.ServerInfo:
        p = self.params
        return nn.ServerInfo(
            name=p.app_name, app_version=tuple(nn.NatNetVersion.parse(p.app_version)),
            natnet_version=tuple(self.version), clock_hz=p.clock_hz, data_port=p.data_port,
            multicast=p.multicast, multicast_group=p.multicast_group)

    def model_definitions(self) -> nn.ModelDefinitions:
        names = self.version.has_marker_names
        descs = []
        for b in self.bodies:
            markers = tuple(nn.RigidBodyMarker(tuple(o), 0, f"{b.name}_{k + 1}" if names else "")
                            for k, o in enumerate(self._marker_offsets))
            descs.append(nn.RigidBodyDescription(b.name, b.id, -1, (0.0, 0.0, 0.0), markers,
                                                 (0.0, 0.0, 0.0, 1.0)
                                                 if self.version.has_description_orientation else None))
        return nn.ModelDefinitions(tuple(descs))

    def _make_marker_offsets(self) -> np.ndarray:
        n = max(self.params.markers_per_body, 3)
        a = np.arange(n) * (2 * math.pi / n)
        r = self.params.marker_radius_m
        return np.stack([r * np.cos(a), r * np.sin(a), np.linspace(-0.01, 0.01, n)], -1)[
            :self.params.markers_per_body or 3]

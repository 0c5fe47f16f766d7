"""The estimator node as a real process, against the Motive emulator over real UDP on loopback,
publishing on a real Zenoh router; and ``umarm calibrate mocap`` against the emulator.

The emulator's bodies sit on their pieces with known, arbitrary orientations (what a zero-pose
calibration must recover) in a Motive world frame that is not the arm's base frame; the node
reads the calibration that ``umarm calibrate mocap`` wrote for them. Noise is off, so every
published angle must equal the emulator's truth to NatNet's float32 precision.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, free_port, write_profile
from scipy.spatial.transform import Rotation

from nodes.arm.kinematics import fk_links, fk_tool
from nodes.cli import main as umarm
from nodes.estimator.calibration import load_calibration
from nodes.profile import load_profile
from nodes.sim.motive import MotiveEmulator, MotiveParams
from schemas import Codec, Health, JointState, MocapFrame, SchemaError, ToolState
from schemas.keys import key

TOL_RAD = 1e-5          # NatNet carries float32 (issue 6); we see ~1e-6
TOL_M = 1e-5
MODES = [(True, "4.1"), (False, "3.0")]
IDS = ["multicast-4.1", "unicast-3.0"]
WORLD = np.eye(4)       # Motive's world: y up, the base hanging 1.9 m up, turned about y
WORLD[:3, :3] = Rotation.from_euler("xyz", [-90.0, 30.0, 0.0], degrees=True).as_matrix()
WORLD[:3, 3] = [0.4, 1.9, -0.7]


def body_offsets(arm, seed=3, axial_m=None):
    """Each body's frame turned arbitrarily on its piece (body 1000 only about base +x, the
    convention that fixes the base frame's x); ``axial_m[id]`` shifts a pivot along the spine."""
    rng = np.random.default_rng(seed)
    out = {}
    for b in arm.mocap_bodies:
        g = np.eye(4)
        if b.id == arm.mocap_bodies[0].id:
            g[:3, :3] = Rotation.from_rotvec([0.7, 0.0, 0.0]).as_matrix()
        else:
            g[:3, :3] = Rotation.from_rotvec(rng.uniform(-1.5, 1.5, 3)).as_matrix()
        if axial_m and b.id in axial_m:
            g[2, 3] = axial_m[b.id]
        out[b.id] = g
    return out


class Truth:
    """The arm configuration the emulator streams: piece poses in Motive's world."""

    def __init__(self, arm):
        self.arm = arm
        self.q = np.zeros(arm.n_joints)

    def __call__(self):
        links = fk_links(self.arm, self.q)
        pieces = np.concatenate([np.eye(4)[None],
                                 links[[4 * s - 1 for s in range(1, self.arm.n_segments + 1)]]])
        return WORLD @ pieces


def wait_until(pred, timeout=10.0, what="condition"):
    end = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.002)


class Listener:
    """The test's own Zenoh session: every estimator message, decoded, in arrival order."""

    CLASSES = (JointState, ToolState, MocapFrame, Health)

    def __init__(self, profile_path, robot, arm):
        import zenoh

        prof = load_profile(profile_path)
        self.session = zenoh.open(prof.zenoh_config("local", role="peer"))
        self.codec = Codec(arm.dims)
        self.cond = threading.Condition()
        self.msgs = {c: [] for c in self.CLASSES}
        self.bad = []
        self._subs = []
        for cls in self.CLASSES:
            k = key(robot, Health, node="estimator") if cls is Health else key(robot, cls)
            self._subs.append(self.session.declare_subscriber(
                k, lambda s, cls=cls: self._on(cls, s.payload.to_bytes())))

    def _on(self, cls, payload):
        try:
            msg = self.codec.decode(cls, payload)
        except SchemaError as e:
            self.bad.append(e)
            return
        with self.cond:
            self.msgs[cls].append(msg)
            self.cond.notify_all()

    def count(self, cls):
        with self.cond:
            return len(self.msgs[cls])

    def wait(self, cls, pred=lambda m: True, start=0, timeout=10.0):
        """The first message of ``cls`` from index ``start`` on satisfying ``pred``."""
        with self.cond:
            found = []

            def scan():
                found[:] = [m for m in self.msgs[cls][start:] if pred(m)][:1]
                return bool(found)

            assert self.cond.wait_for(scan, timeout), \
                f"no {cls.__name__} matched within {timeout} s ({len(self.msgs[cls])} received)"
            return found[0]

    def frame(self, cls, n, timeout=10.0):
        return self.wait(cls, lambda m: m.frame == n, timeout=timeout)

    def close(self):
        for s in self._subs:
            s.undeclare()
        self.session.close()


class Rig:
    """Router + emulator in this process, the estimator node as a subprocess, a listener."""

    def __init__(self, arm, tmp: Path, multicast: bool, version: str):
        import zenoh

        self.arm, self.multicast, self.version = arm, multicast, version
        self.cmd, self.data = free_port(), free_port()
        self.truth = Truth(arm)
        self.offsets = body_offsets(arm)
        self.path, _ = write_profile(tmp, f"""
[nodes.estimator]
[nodes.estimator.params]
calibration = "mocap_cal.toml"
frame_every = 1
status_period_s = 1.0
[nodes.estimator.params.natnet]
command_port = {self.cmd}
data_port = {self.data}
multicast = {str(multicast).lower()}
server_timeout_s = 0.2
connect_retry_s = 0.1
""", robot="est")
        self.cal_path = tmp / "mocap_cal.toml"
        self.router = zenoh.open(load_profile(self.path).zenoh_config("local", role="router"))
        self.emu: MotiveEmulator | None = None
        self.next_first = 1
        self.proc: subprocess.Popen | None = None
        self.lines: list[str] = []
        self.listener: Listener | None = None

    def serve(self, *, stream: bool) -> MotiveEmulator:
        """(Re)start the Motive emulator on the same ports, frames numbered from a fresh range."""
        self.stop_server()
        self.emu = MotiveEmulator(self.arm, self.truth, MotiveParams(
            command_port=self.cmd, data_port=self.data, multicast=self.multicast,
            natnet_version=self.version, noise_position_m=0.0, noise_orientation_rad=0.0,
            first_frame=self.next_first), offsets=self.offsets).start(stream=stream)
        self.next_first += 100_000
        self.streaming = stream
        return self.emu

    def stop_server(self):
        if self.emu is not None:
            self.emu.stop()
            self.emu = None
        self.streaming = False

    def publish(self) -> int:
        """One frame of the current truth, once the node is subscribed (unicast) to this server."""
        if not self.multicast:
            wait_until(lambda: self.emu.clients, what="the node to subscribe (unicast)")
        return self.emu.publish()

    def start_node(self):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "nodes.cli", "run", "estimator", "--profile", str(self.path)],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        threading.Thread(target=lambda: [self.lines.append(x) for x in self.proc.stdout],
                         daemon=True).start()
        self.listener = Listener(self.path, "est", self.arm)

    def wait_line(self, text, start=0, timeout=10.0) -> int:
        return wait_until(lambda: next((i + 1 for i, x in enumerate(self.lines[start:], start)
                                        if text in x), None), timeout, f"log line {text!r}")

    def close(self):
        if self.listener is not None:
            self.listener.close()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                raise
        self.stop_server()
        self.router.close()


@pytest.fixture(scope="module", params=MODES, ids=IDS)
def rig(arm, request, tmp_path_factory):
    multicast, version = request.param
    r = Rig(arm, tmp_path_factory.mktemp("est"), multicast, version)
    try:
        r.serve(stream=True)
        # the lab's procedure: arm at zero, calibrate, then run the node with that file
        assert umarm(["calibrate", "mocap", "--profile", str(r.path), "--frames", "30"]) == 0
        r.start_node()
        yield r
        assert r.proc.poll() is None, "".join(r.lines[-30:])
    finally:
        r.close()
    assert r.proc.returncode == 0, "".join(r.lines[-30:])
    assert any("source ok" in x or "source degraded" in x for x in r.lines), "final status logged"
    assert not r.listener.bad, r.listener.bad[:3]


def tool_truth(arm, q):
    t = fk_tool(arm, q)
    return t[:3, 3], Rotation.from_matrix(t[:3, :3]).as_quat(scalar_first=True)


def test_joints_equal_the_truth(rig, arm):
    """Random configurations within +-0.4 rad: every frame's state/joints equals the emulator's
    truth, state/ee the tool pose and mocap/frame the bodies, to float32 precision."""
    rig.listener.wait(JointState, timeout=20.0)       # the node is up and streaming
    rig.serve(stream=False)
    rng = np.random.default_rng(11)
    worst_q = worst_p = 0.0
    for _ in range(25):
        rig.truth.q = q = rng.uniform(-0.4, 0.4, arm.n_joints)
        # The three outputs of one frame; a sample Zenoh drops under load (congestion control
        # DROP, by design for streams) is sent again as a new frame of the same configuration.
        for attempt in range(3):
            n = rig.publish()
            try:
                js = rig.listener.frame(JointState, n, timeout=3.0)
                ee = rig.listener.frame(ToolState, n, timeout=3.0)
                mf = rig.listener.frame(MocapFrame, n, timeout=3.0)
                break
            except AssertionError:
                if attempt == 2:
                    raise
        assert js.valid.all() and js.source == "mocap"
        worst_q = max(worst_q, float(np.abs(js.q_rad - q).max()))
        assert np.abs(js.q_rad - q).max() <= TOL_RAD, (js.q_rad - q)
        p, quat = tool_truth(arm, q)
        worst_p = max(worst_p, float(np.abs(ee.p_m - p).max()))
        assert ee.valid and np.abs(ee.p_m - p).max() <= TOL_M
        assert min(np.abs(ee.quat_wxyz - quat).max(), np.abs(ee.quat_wxyz + quat).max()) <= 1e-5
        assert list(mf.body_ids) == [b.id for b in arm.mocap_bodies] and mf.tracked.all()
        poses = rig.truth()
        want = np.stack([poses[e.piece] @ e.piece_T_body for e in rig.emu.bodies])
        assert np.abs(mf.p_m.reshape(-1, 3) - want[:, :3, 3]).max() <= 1e-6
        assert js.t_meas_ns <= js.t_sent_ns and js.t_meas_ns == ee.t_meas_ns == mf.t_meas_ns
    print(f"[{IDS[MODES.index((rig.multicast, rig.version))]}] through the node: worst joint error "
          f"{worst_q:.2e} rad, worst tool error {worst_p:.2e} m")


def test_lost_bodies_invalidate_their_joints_within_one_frame(rig, arm):
    """The first frame without a body marks the joints next to its piece invalid and holds their
    values; they are measured again in the first frame it is back. A piece with two bodies
    survives losing one."""
    rig.listener.wait(JointState, timeout=20.0)
    if rig.streaming:
        rig.serve(stream=False)
    lis = rig.listener
    rng = np.random.default_rng(12)
    q_a = rng.uniform(-0.3, 0.3, arm.n_joints)
    q_b = rng.uniform(-0.3, 0.3, arm.n_joints)
    rig.truth.q = q_a
    before = lis.frame(JointState, rig.publish())
    ee_before = lis.frame(ToolState, before.frame)
    assert before.valid.all()

    rig.truth.q = q_b
    rig.emu.set_lost(1000, "untracked")            # alone on the base piece: segment 1 blind
    lost_frames = []
    for _ in range(2):
        n = rig.publish()
        lost_frames.append(n)
        js, ee = lis.frame(JointState, n), lis.frame(ToolState, n)
        assert not js.valid[:4].any() and js.valid[4:].all()
        assert np.array_equal(js.q_rad[:4], before.q_rad[:4]) and not js.dq_rad_s[:4].any()
        assert np.abs(js.q_rad[4:] - q_b[4:]).max() <= TOL_RAD
        assert not ee.valid and np.array_equal(ee.p_m, ee_before.p_m)
    # MocapFrame is the viewers' stream, batched (express off) and dropped under congestion
    # like every publisher's: one of the two frames may be shed on a loaded machine (CI saw
    # it once); every one that arrives shows the body untracked
    lis.wait(MocapFrame, lambda m: m.frame in lost_frames)
    with lis.cond:
        got = [m for m in lis.msgs[MocapFrame] if m.frame in lost_frames]
    assert got and all(not m.tracked[list(m.body_ids).index(1000)] for m in got)
    rig.emu.set_lost(1000, None)
    js = lis.frame(JointState, rig.publish())
    assert js.valid.all() and np.abs(js.q_rad - q_b).max() <= TOL_RAD

    rig.emu.set_lost(1003, "absent")               # piece 2 still has body 1004
    js = lis.frame(JointState, rig.publish())
    assert js.valid.all() and np.abs(js.q_rad - q_b).max() <= TOL_RAD
    rig.emu.set_lost(1004, "absent")               # now piece 2 is blind: segments 2 and 3
    n = rig.publish()
    js = lis.frame(JointState, n)
    assert 1003 not in lis.frame(MocapFrame, n).body_ids
    assert js.valid[:4].all() and not js.valid[4:].any()
    rig.emu.set_lost(1003, None)
    rig.emu.set_lost(1004, None)
    js = lis.frame(JointState, rig.publish())
    assert js.valid.all() and np.abs(js.q_rad - q_b).max() <= TOL_RAD
    assert lis.frame(ToolState, js.frame).valid


def test_server_loss_silences_the_node_until_motive_returns(rig, arm):
    """Motive stops: the node keeps running (health goes on) and publishes nothing, so every
    consumer sees state/joints go stale; when Motive is back, so is the stream."""
    lis = rig.listener
    rig.truth.q = q = np.linspace(-0.3, 0.3, arm.n_joints)
    emu = rig.serve(stream=True)
    first = emu.params.first_frame
    lis.wait(JointState, lambda m: m.frame >= first + 10)
    line0 = len(rig.lines)
    rig.stop_server()
    sent = [r.frame_number for r in emu.history if not r.dropped]
    rig.wait_line("natnet client: lost", start=line0)
    h0 = lis.count(Health)
    lis.wait(Health, start=h0, timeout=10.0)           # anything in flight has landed by now
    n_silent = lis.count(JointState)
    lis.wait(Health, start=h0 + 1, timeout=10.0)       # another health message, ~1 s later
    assert rig.proc.poll() is None
    assert lis.count(JointState) == n_silent, "nothing published while Motive is gone"
    assert max(m.frame for m in lis.msgs[JointState] if m.frame >= first) <= max(sent)
    pids = {h.pid for h in lis.msgs[Health]}
    assert len(pids) == 1, f"the node never restarted: {pids}"

    emu = rig.serve(stream=True)
    js = lis.wait(JointState, lambda m: m.frame >= emu.params.first_frame, start=n_silent)
    assert js.valid.all() and np.abs(js.q_rad - q).max() <= TOL_RAD


def test_garbage_on_the_data_port_is_counted_not_fatal(rig, arm):
    """Datagrams that are not NatNet frames arrive where frames do: each is one ``invalid`` in
    the node's health, and the stream goes on."""
    import socket

    from nodes.estimator import natnet as nn

    lis = rig.listener
    if not rig.streaming:
        rig.serve(stream=True)
    lis.wait(JointState, lambda m: m.frame >= rig.emu.params.first_frame)
    good = nn.encode(nn.FrameOfData(5, rigid_bodies=(nn.RigidBody(1000, (0.0, 0, 0), (0.0, 0, 0, 1)),)),
                     nn.V4_1)
    junk = [b"\x07", b"\x07\x00\x10\x00short", good[:-7], good[:40] + b"\xff" * 30,
            bytes(range(256)), b"\x07\x00\x3c\x00" + np.random.default_rng(5).bytes(60)]
    base = lis.wait(Health, start=lis.count(Health)).invalid    # a fresh one
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rogue:
        if rig.multicast:
            rogue.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
            rogue.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            target = (rig.emu.params.multicast_group, rig.data)
        else:
            target = wait_until(lambda: rig.emu.clients)[0]    # where the node's frames go
        for raw in junk:
            rogue.sendto(raw, target)
    h = lis.wait(Health, lambda m: m.invalid >= base + len(junk), start=0)
    n = lis.count(JointState)
    lis.wait(JointState, start=n)                   # still streaming
    later = lis.wait(Health, start=lis.count(Health))
    assert later.invalid == h.invalid == base + len(junk), "each garbage packet counted once"
    assert rig.proc.poll() is None


# --- umarm calibrate mocap ---------------------------------------------------------------------

@pytest.fixture
def motive(arm, tmp_path):
    """An emulator factory on free ports and a profile whose estimator points at it."""
    cmd, data = free_port(), free_port()
    path, _ = write_profile(tmp_path, f"""
[nodes.estimator]
[nodes.estimator.params]
calibration = "cal/mocap.toml"
[nodes.estimator.params.natnet]
command_port = {cmd}
data_port = {data}
""", robot="cal")
    made = []

    def make(q=None, **kw):
        truth = Truth(arm)
        if q is not None:
            truth.q = q
        kw.setdefault("offsets", body_offsets(arm))
        emu = MotiveEmulator(arm, truth, MotiveParams(command_port=cmd, data_port=data,
                                                      noise_position_m=0.0, noise_orientation_rad=0.0),
                             **kw).start()
        made.append(emu)
        return emu

    yield path, make
    for e in made:
        e.stop()


def test_calibrate_recovers_the_body_offsets_and_reports_residuals(arm, motive, capsys):
    path, make = motive
    axial = {1002: 0.0012, 1004: -0.0008, 1006: 0.0025}      # pivots off along the spine [m]
    offsets = body_offsets(arm, seed=8, axial_m=axial)
    make(offsets=offsets)
    assert umarm(["calibrate", "mocap", "--profile", str(path), "--frames", "40"]) == 0
    out = capsys.readouterr().out
    cal = load_calibration(path.parent / "cal" / "mocap.toml", arm)   # where the profile says
    assert cal.frames == 40
    for b in cal.body:
        r = Rotation.from_quat(b.quat_xyzw).as_matrix()
        err = Rotation.from_matrix(r.T @ offsets[b.id][:3, :3]).magnitude()
        assert err <= 1e-5, (b.id, err)
        assert abs(b.residual_m - abs(axial.get(b.id, 0.0))) <= 2e-6, (b.id, b.residual_m)
        row = next(x for x in out.splitlines() if x.startswith(str(b.id)))
        assert f"{abs(axial.get(b.id, 0.0)) * 1e3:.3f}" in row and "40/40" in row
    assert "wrote" in out and "worst residual 2.50 mm, body 1006" in out


def test_calibrate_refuses_missing_bodies(arm, motive, capsys):
    path, make = motive
    out_file = path.parent / "x.toml"
    emu = make(only=[b.id for b in arm.mocap_bodies if b.id not in (1003, 1005)])
    assert umarm(["calibrate", "mocap", "--profile", str(path), "--frames", "20",
                  "--out", str(out_file)]) == 1
    err = capsys.readouterr().err
    assert "no rigid body with streaming ID 1003, 1005" in err and "nothing written" in err
    emu.stop()
    emu = make()
    emu.set_lost(1004, "untracked")
    assert umarm(["calibrate", "mocap", "--profile", str(path), "--frames", "20",
                  "--out", str(out_file)]) == 1
    assert "1004 (tracked in 0 of 20 frames)" in capsys.readouterr().err
    assert not out_file.exists()


def test_calibrate_refuses_a_bent_arm(arm, motive, capsys):
    path, make = motive
    q = np.zeros(arm.n_joints)
    q[6] = 0.05                                       # segment 2's lower U-joint
    make(q=q)
    out_file = path.parent / "x.toml"
    assert umarm(["calibrate", "mocap", "--profile", str(path), "--frames", "20",
                  "--out", str(out_file)]) == 1
    cap = capsys.readouterr()
    assert "is the arm at zero" in cap.err and "nothing written" in cap.err
    assert "residual [mm]" in cap.out                 # the table is shown to find the culprit
    assert not out_file.exists()


def test_calibrate_without_motive_or_file_says_so(arm, tmp_path, capsys):
    path, _ = write_profile(tmp_path, f"""
[nodes.estimator]
[nodes.estimator.params.natnet]
command_port = {free_port()}
data_port = {free_port()}
connect_retry_s = 0.05
""", robot="cal")
    assert umarm(["calibrate", "mocap", "--profile", str(path), "--frames", "5"]) == 2
    assert "names no calibration file" in capsys.readouterr().err
    assert umarm(["calibrate", "mocap", "--profile", str(path), "--out", str(tmp_path / "c.toml"),
                  "--timeout", "0.3"]) == 1
    assert "no NatNet server info" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_estimator_json():
    """``umarm bench estimator --json`` through the real node process, one short run: sniffed
    frames are matched to their JointStates and every figure is a real, ordered duration."""
    import json

    out = subprocess.run([sys.executable, "-m", "nodes.cli", "bench", "estimator", "--json", "--runs", "1",
                          "--duration", "0.5", "--warmup", "0.2", "--no-relay",
                          "--inprocess-frames", "30"], cwd=REPO, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout)
    assert {"p50_us", "p99_us", "max_us", "frames", "decode_errors"} <= r.keys()
    # frames_unmatched is not asserted: under CPU load Zenoh may drop a sample of a DROP-congestion
    # publisher (the runtime's choice for control streams), which the bench reports
    assert r["frames"] >= 30 and r["decode_errors"] == 0 and r["frames_unmatched"] < r["frames"]
    assert 0 < r["p50_us"] <= r["p99_us"] <= r["max_us"]     # t_sent after the arrival: causal
    assert r["p50_us"] < r["delivered_p50_us"]
    assert 0 < r["inprocess_p50_us"] <= r["inprocess_p99_us"]

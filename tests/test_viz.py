"""The rerun viewer node: the scene's geometry and decimation, and the node as a real process.

The integration test starts a real router and the viz node (``umarm run viz``) on a free
loopback port, publishes a realistic stream from its own Zenoh session with malformed payloads
mixed in, stops the node with SIGINT and reads the .rrd back with rerun's own reader
(``rerun.chunk.RrdReader``), checking each entity's row count against the number computed
from what was published and the decimation rule of ``viz.scene`` (the first sample of each
``1/rate_hz`` slot of ``t_meas_ns``). Halfway through, a remote viewer joins the node's gRPC
server late (the rerun CLI saving what it receives, on loopback): its copy must hold the same
rows, history included.
"""

from __future__ import annotations

import argparse
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
from helpers import REPO, free_port, write_profile

from nodes.arm.kinematics import fk_links, tool_position
from nodes.errors import ConfigError
from schemas import (
    BusStatus,
    Codec,
    ControllerStatus,
    Health,
    JointCommand,
    JointState,
    MissionStatus,
    PressureCommand,
    SchemaError,
    SimTruth,
    TankState,
    ToolCommand,
    ToolState,
)
from schemas.keys import key
from viz.node import VizParams, add_arguments, apply_options, options_from
from viz.scene import Scene, SceneParams, Skeleton, pressure_colours

ROBOT = "vz"
T0_NS = 1_750_000_000_000_000_000


def n_slots(ts_ns, hz: float) -> int:
    """Samples the scene draws of a stream with these times: one per 1/hz slot (times ascending)."""
    period = int(round(1e9 / hz))
    return len({t // period for t in ts_ns})


# --- the scene, pure -----------------------------------------------------------------------------

def test_skeleton_points_ride_their_links(arm):
    """Posed U-joint centres, anchors and tool equal FK of the link each rides; q = 0 is the
    description's geometry."""
    sk = Skeleton(arm)
    z = sk.pose(np.zeros(arm.n_joints))
    np.testing.assert_allclose(z.centres_m, arm.ujoint_centres_m, atol=1e-12)
    np.testing.assert_allclose(z.tool_m, arm.tool_point_m, atol=1e-12)
    np.testing.assert_allclose(z.anchor_a_m, [a.anchor_a_m for a in arm.actuators], atol=1e-12)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(arm.q_min_rad, arm.q_max_rad)
        pose = sk.pose(q)
        F = fk_links(arm, q)
        np.testing.assert_allclose(pose.tool_m, tool_position(arm, q), atol=1e-12)
        for a, pa, pb in zip(arm.actuators, pose.anchor_a_m, pose.anchor_b_m, strict=True):
            for link, p0, got in ((a.link_a, a.anchor_a_m, pa), (a.link_b, a.anchor_b_m, pb)):
                if link < 0:
                    want = p0
                else:
                    g = F[link]
                    want = g[:3, :3] @ (p0 - arm.link_frames0[link][:3, 3]) + g[:3, 3]
                np.testing.assert_allclose(got, want, atol=1e-12)
        # rigid: the U-joint centres keep their distances along the spine
        d0 = np.linalg.norm(np.diff(arm.ujoint_centres_m, axis=0), axis=1)
        np.testing.assert_allclose(np.linalg.norm(np.diff(pose.centres_m, axis=0), axis=1), d0, atol=1e-12)
    rods, pieces, acts = sk.strips(sk.points(np.zeros(arm.n_joints)))
    assert acts.shape == (arm.n_actuators, 2, 3)
    # one axis line and two anchor rings per rod; spacers, the tool stem and two plates per segment
    assert rods.shape[0] == 3 * arm.n_segments and pieces.shape[0] == 3 * arm.n_segments


def test_pressure_colours_run_from_p_min_to_p_max(arm):
    lo, hi = arm.p_min_kpa, arm.p_max_kpa
    c = pressure_colours(np.linspace(lo[0] - 50, hi[0] + 50, 24), lo, hi)
    assert c.shape == (24, 4) and c.dtype == np.uint8
    assert (c[0] == pressure_colours(lo[:1], lo[:1], hi[:1])[0]).all(), "clipped below p_min"
    assert (c[-1] == pressure_colours(hi[:1], lo[:1], hi[:1])[0]).all(), "clipped above p_max"
    # the map gets brighter with pressure (plasma is monotone in luminance)
    lum = c[:, :3].astype(float) @ [0.299, 0.587, 0.114]
    assert np.all(np.diff(lum) >= -1e-9) and lum[-1] > lum[0] + 100


def test_scene_decimates_per_slot_and_ignores_wrong_keys(arm):
    p = SceneParams(rate_hz=25.0)
    scene = Scene(arm, p)
    n = arm.n_joints
    rng = np.random.default_rng(1)
    ts = T0_NS + np.cumsum(rng.integers(2_000_000, 12_000_000, 200))
    drawn = 0
    for t in ts:
        u = scene.on_message(JointState(q_rad=np.zeros(n), dq_rad_s=np.zeros(n), valid=np.ones(n, bool),
                                        t_meas_ns=int(t)), "state/joints")
        drawn += any(path == "world/base/arm/actuators" for path, _ in u.logs)
    assert drawn == n_slots(ts, 25.0)
    # `umarm param set viz scene.rate_hz 5` (viz/node.py: apply_params -> Scene.set_rates)
    scene.set_rates(SceneParams(rate_hz=5.0))
    ts2 = ts[-1] + np.cumsum(rng.integers(2_000_000, 12_000_000, 200))
    drawn = sum(any(path == "world/base/arm/actuators" for path, _ in scene.on_message(
        JointState(q_rad=np.zeros(n), dq_rad_s=np.zeros(n), valid=np.ones(n, bool), t_meas_ns=int(t)),
        "state/joints").logs) for t in ts2)
    assert abs(drawn - n_slots(ts2, 5.0)) <= 1
    # a PressureCommand on the probe's key is not the controller's command
    u = scene.on_message(PressureCommand(p_kpa=np.ones(arm.n_actuators), t_meas_ns=T0_NS), "probe/in")
    assert not u and scene.ignored == 1
    u = scene.on_message(Health(node="ik", loop_hz=120.0, loop_p50_ms=0.1, loop_p99_ms=0.5, received=1,
                                dropped=0, invalid=0, uptime_s=1.0, pid=1, t_meas_ns=T0_NS), "health/ik")
    assert ("health/ik/loop_hz", 120.0) in u.scalars


def test_scene_draws_the_compliance_ellipsoid_from_posture_and_commanded_pressures(arm):
    from nodes.arm.compliance import ComplianceModel, task_compliance_m_n
    from nodes.arm.rotations import matrix_from_quat_xyzw

    scene = Scene(arm, SceneParams(compliance_hz=10.0, compliance_force_n=2.0))
    n = arm.n_joints
    q = np.linspace(-0.1, 0.1, n)
    js = JointState(q_rad=q, dq_rad_s=np.zeros(n), valid=np.ones(n, bool), t_meas_ns=T0_NS)
    u = scene.on_message(js, "state/joints")
    assert not any(path == "world/base/compliance" for path, _ in u.logs), "no pressures yet: none"
    p = np.linspace(40.0, 200.0, arm.n_actuators)
    scene.on_message(PressureCommand(p_kpa=p, t_meas_ns=T0_NS + 1), "cmd/pressures")
    u = scene.on_message(JointState(q_rad=q, dq_rad_s=np.zeros(n), valid=np.ones(n, bool),
                                    t_meas_ns=T0_NS + 200_000_000), "state/joints")
    (ell,) = [a for path, a in u.logs if path == "world/base/compliance"]
    half = np.asarray(ell.half_sizes.as_arrow_array().to_pylist()[0])
    xyzw = np.asarray(ell.quaternions.as_arrow_array().to_pylist()[0])
    centre = np.asarray(ell.centers.as_arrow_array().to_pylist()[0])
    Cx = task_compliance_m_n(ComplianceModel(arm).posture(q), p)
    R = matrix_from_quat_xyzw(xyzw)
    assert np.allclose(R @ np.diag(half) @ R.T, 2.0 * Cx, atol=1e-6)   # axes and sizes: 2 N of push
    assert np.allclose(centre, scene.skeleton.kin.position(q), atol=1e-6)
    assert dict(u.scalars)["compliance/soft_mm_n"] == pytest.approx(np.linalg.eigvalsh(Cx)[2] * 1e3, rel=1e-5)
    # decimated to compliance_hz
    u = scene.on_message(JointState(q_rad=q, dq_rad_s=np.zeros(n), valid=np.ones(n, bool),
                                    t_meas_ns=T0_NS + 210_000_000), "state/joints")
    assert not any(path == "world/base/compliance" for path, _ in u.logs)


def test_options_override_profile_params():
    p = VizParams()
    args = options_from(["--save", "x.rrd", "--headless", "--serve", "--grpc-port", "9999",
                         "--rate-hz", "12"])
    q = apply_options(p, args)
    assert (q.save, q.spawn, q.serve, q.grpc_port, q.scene.rate_hz) == ("x.rrd", "no", "yes", 9999, 12.0)
    assert apply_options(p, options_from([])) == p
    with pytest.raises(ConfigError, match="unknown viewer options"):
        options_from(["--frobnicate"])
    ap = argparse.ArgumentParser()
    add_arguments(ap)
    with pytest.raises(ConfigError, match="port"):
        apply_options(p, ap.parse_args(["--grpc-port", "0"]))


# --- the node as a process --------------------------------------------------------------------------

class Stream:
    """A realistic 2-second stream of the arm moving, with its publishing schedule."""

    RATES_HZ = {JointState: 120.0, ToolState: 120.0, PressureCommand: 120.0, JointCommand: 120.0,
                ToolCommand: 120.0, SimTruth: 60.0, ControllerStatus: 30.0, BusStatus: 10.0,
                MissionStatus: 5.0, TankState: 2.0}

    def __init__(self, arm, duration_s: float, seed: int = 11):
        self.arm = arm
        rng = np.random.default_rng(seed)
        self.t0 = T0_NS + int(rng.integers(0, 10**9))
        self.phase = rng.uniform(0, 2 * np.pi, arm.n_joints)
        self.duration_s = duration_s
        self.times: dict[type, list[int]] = {}
        events = []
        for cls, hz in self.RATES_HZ.items():
            period = int(round(1e9 / hz))
            ts = [self.t0 + k * period for k in range(int(duration_s * hz))]
            self.times[cls] = ts
            events += [(t, i, cls) for i, t in enumerate(ts)]
        self.events = sorted(events, key=lambda e: (e[0], e[2].__name__))

    def q(self, t_ns: int) -> np.ndarray:
        s = (t_ns - self.t0) / 1e9
        amp = 0.5 * np.minimum(-self.arm.q_min_rad, self.arm.q_max_rad)
        return amp * np.sin(2 * np.pi * 0.4 * s + self.phase)

    def message(self, cls: type, i: int, t: int):
        arm, n, m = self.arm, self.arm.n_joints, self.arm.n_actuators
        q = self.q(t)
        p = np.full(m, 100.0)
        pairs = arm.pairs
        p[pairs[:, 0]] = np.clip(arm.p_antg_kpa + 150 * q, 7, 275)
        p[pairs[:, 1]] = np.clip(arm.p_antg_kpa - 150 * q, 7, 275)
        s = (t - self.t0) / 1e9
        if cls is JointState:
            return JointState(q_rad=q, dq_rad_s=np.zeros(n), valid=np.ones(n, bool), source="mocap",
                              frame=i, t_meas_ns=t)
        if cls is ToolState:
            return ToolState(p_m=tool_position(arm, q), quat_wxyz=np.array([1.0, 0, 0, 0]), valid=True,
                             frame=i, t_meas_ns=t)
        if cls is PressureCommand:
            return PressureCommand(p_kpa=p, t_meas_ns=t)
        if cls is JointCommand:
            qr = self.q(t + 50_000_000)
            return JointCommand(q_rad=qr, p_target_m=tool_position(arm, qr), reachable=True, t_meas_ns=t)
        if cls is ToolCommand:
            return ToolCommand(p_m=tool_position(arm, self.q(t + 100_000_000)), t_meas_ns=t)
        if cls is SimTruth:
            qt = q + 0.01
            return SimTruth(t_sim_s=s, q_rad=qt, dq_rad_s=np.zeros(n), p_tool_m=tool_position(arm, qt),
                            p_chamber_kpa=p * 0.97, p_set_kpa=p, p_tank_kpa=800 - 3 * s, p_supply_kpa=300.0,
                            air_used_g=0.2 * s, t_meas_ns=t)
        if cls is ControllerStatus:
            return ControllerStatus(mode="run", q_ref_rad=q, u=np.tanh(q), gain=1.0, feedforward=True,
                                    t_meas_ns=t)
        if cls is BusStatus:
            return BusStatus(link="up", mode="run", bytes_per_s=9000.0, utilisation=0.78, age_max_ms=40 + i,
                             age_p99_ms=30.0, age_ms=np.full(m, 20.0), p_sent_kpa=p, lines_sent=100 * i,
                             lines_dropped=0, estop=False, t_meas_ns=t)
        if cls is MissionStatus:
            return MissionStatus(mission="circle", state="running", step=1 + i // 4, n_steps=4,
                                 step_kind="trace", elapsed_s=s, eta_s=10 - s, message="", t_meas_ns=t)
        if cls is TankState:
            return TankState(p_tank_kpa=800 - 3 * s, p_supply_kpa=300.0, t_meas_ns=t)
        raise AssertionError(cls)


def _bad_payloads(codec: Codec, n: int, rng: np.random.Generator) -> list[bytes]:
    good = msgpack.unpackb(codec.encode(JointState(q_rad=np.zeros(12), dq_rad_s=np.zeros(12),
                                                   valid=np.ones(12, bool))))
    makers = [
        lambda: rng.bytes(int(rng.integers(0, 200))),
        lambda: msgpack.packb({**good, "q_rad": [0.0] * 11}),
        lambda: msgpack.packb({**good, "q_rad": [float("nan")] * 12}),
        lambda: msgpack.packb({**good, "_m": "NoSuchMessage"}),
        lambda: msgpack.packb({**good, "_v": 99}),
        lambda: msgpack.packb([1, 2, 3]),
        lambda: b"",
    ]
    out = [makers[i % len(makers)]() for i in range(n)]
    for b in out:
        with pytest.raises(SchemaError):
            codec.decode_any(b)
    return out


def _wait_port(port: int, proc: subprocess.Popen, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"router exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.02)
    raise AssertionError("router never listened")


def _rows(path: Path, footer: bool = True) -> Counter:
    """Non-static rows per entity, read back with rerun's own reader."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    rows: Counter = Counter()
    for chunk in reader.stream().to_chunks():
        if not chunk.is_static:
            rows[chunk.entity_path.lstrip("/")] += chunk.num_rows
    if footer:   # written by a clean flush on SIGINT; makes the manifest readable alone
        assert "world/base/arm/actuators" in reader.store().summary()
    return rows


@pytest.mark.slow
def test_viz_node_records_a_stream_to_rrd_and_survives_garbage(tmp_path, arm, codec):
    import zenoh

    rrd, remote_rrd = tmp_path / "out.rrd", tmp_path / "remote.rrd"
    grpc_port = free_port()
    rate_hz, trace_hz = 30.0, 10.0
    path, router = write_profile(tmp_path, f'''
[nodes.viz]
[nodes.viz.params]
save = "{rrd}"
spawn = "no"
serve = "yes"
grpc_bind = "127.0.0.1"
grpc_port = {grpc_port}
server_memory_limit = "64MiB"
[nodes.viz.params.scene]
rate_hz = {rate_hz}
trace_hz = {trace_hz}
''', robot=ROBOT)
    port = int(router.rsplit(":", 1)[1])
    cli = [sys.executable, "-m", "nodes.cli"]
    procs: list[subprocess.Popen] = []
    lines: list[str] = []
    try:
        rp = subprocess.Popen([*cli, "router", "--profile", str(path)], cwd=REPO, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
        procs.append(rp)
        _wait_port(port, rp)
        vp = subprocess.Popen([*cli, "run", "viz", "--profile", str(path)], cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
        procs.append(vp)
        threading.Thread(target=lambda: [lines.append(x) for x in vp.stdout], daemon=True).start()

        from nodes.profile import load_profile

        sess = zenoh.open(load_profile(path).zenoh_config("local", role="peer"))
        health: dict[str, Health] = {}

        def on_health(s):
            try:
                h = codec.decode(Health, s.payload.to_bytes())
            except SchemaError:
                return
            health[h.node] = h

        hsub = sess.declare_subscriber(key(ROBOT, Health, node="viz"), on_health)
        kw = {"express": True, "congestion_control": zenoh.CongestionControl.BLOCK,
              "reliability": zenoh.Reliability.RELIABLE}
        stream = Stream(arm, duration_s=2.0)
        pubs = {cls: sess.declare_publisher(key(ROBOT, cls), **kw) for cls in stream.RATES_HZ}
        probe = sess.declare_publisher(key(ROBOT, "probe/in"), **kw)
        deadline = time.monotonic() + 20
        while not all(p.matching_status.matching for p in [*pubs.values(), probe]):
            assert vp.poll() is None, "".join(lines)
            assert time.monotonic() < deadline, "the viz node never subscribed"
            time.sleep(0.02)

        rng = np.random.default_rng(5)
        bad = _bad_payloads(codec, 70, rng)
        bad_at = set(rng.choice(len(stream.events), len(bad) - 1, replace=False).tolist())
        n_bad = 0
        wall0 = time.monotonic()
        for j, (t, i, cls) in enumerate(stream.events):
            # paced like the real system: publish each message at its own time
            lag = (t - stream.t0) / 1e9 - (time.monotonic() - wall0)
            if lag > 0.002:
                time.sleep(lag)
            pubs[cls].put(codec.encode(stream.message(cls, i, t), seq=i + 1))
            if j in bad_at:
                pubs[JointState].put(bad[n_bad])
                n_bad += 1
            if j == len(stream.events) // 2:
                # a remote viewer joining late (the rerun CLI saving what it receives): it must
                # get the history the server kept, then the live rest
                remote = subprocess.Popen(
                    [sys.executable, "-m", "rerun_cli", "--save", str(remote_rrd), "--bind", "127.0.0.1",
                     "--port", str(free_port()), f"rerun+http://127.0.0.1:{grpc_port}/proxy"],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                procs.append(remote)
            if j == 10:   # a valid message on a key that is not its type's: counted, not drawn
                probe.put(codec.encode(PressureCommand(p_kpa=np.full(24, 999.0), t_meas_ns=t)))
        pubs[JointState].put(bad[n_bad])      # last of all: once it is counted, all was processed
        n_bad += 1
        deadline = time.monotonic() + 20
        while not (health.get("viz") and health["viz"].invalid >= n_bad):
            assert vp.poll() is None, "".join(lines)
            assert time.monotonic() < deadline, f"viz never counted {n_bad} invalid: {health.get('viz')}"
            time.sleep(0.05)
        h = health["viz"]
        assert h.invalid == n_bad, "every malformed payload counted once"
        assert h.dropped == 0, "no sample overwritten, so the counts below are exact"
        hsub.undeclare()
        sess.close()

        vp.send_signal(signal.SIGINT)
        assert vp.wait(20) == 0, "".join(lines)
        assert remote.wait(20) == 0, "the remote viewer stops when the server closes"
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()

    rows = _rows(rrd)
    T = stream.times
    expect = {
        **{f"world/base/arm/{e}": n_slots(T[JointState], rate_hz)
           for e in ("ujoints", "rods", "pieces", "actuators", "tool")},
        **{f"world/base/truth/{e}": n_slots(T[SimTruth], rate_hz)
           for e in ("ujoints", "rods", "pieces", "actuators", "tool")},
        "world/base/tool/actual": n_slots(T[ToolState], rate_hz),
        "world/base/tool/target": n_slots(T[ToolCommand], rate_hz),
        "world/base/tool/commanded": n_slots(T[JointCommand], rate_hz),
        # a trace is drawn from its second point on
        "world/base/trace/actual": n_slots(T[ToolState], trace_hz) - 1,
        "world/base/trace/commanded": n_slots(T[JointCommand], trace_hz) - 1,
        **{f"pressures/cmd/a{a:02d}": n_slots(T[PressureCommand], rate_hz) for a in range(24)},
        **{f"pressures/chamber/a{a:02d}": n_slots(T[SimTruth], rate_hz) for a in range(24)},
        **{f"pressures/sent/a{a:02d}": len(T[BusStatus]) for a in range(24)},
        **{f"joints/q/{j}": n_slots(T[JointState], rate_hz) for j in arm.joint_names()},
        "supply/tank_kpa": len(T[TankState]),
        "supply/line_kpa": len(T[TankState]),
        "supply/truth/tank_kpa": n_slots(T[SimTruth], rate_hz),
        "bus/age/max_ms": len(T[BusStatus]),
        "bus/age/p99_ms": len(T[BusStatus]),
        "bus/load/utilisation": len(T[BusStatus]),
        "mission/step": len(T[MissionStatus]),
        "mission/eta_s": len(T[MissionStatus]),
        "mission/status": len(T[MissionStatus]),
        "control/gain": n_slots(T[ControllerStatus], rate_hz),
    }
    print({e: (rows.get(e, 0), n) for e, n in list(expect.items())[:12]}, "".join(lines[-6:]))
    wrong = {e: (rows.get(e, 0), n) for e, n in expect.items() if rows.get(e, 0) != n}
    assert not wrong, f"entity: (rows, expected) {wrong}"
    # the compliance ellipsoid: 10 Hz, once cmd/pressures has arrived
    assert 0.8 * n_slots(T[JointState], 10.0) <= rows.get("world/base/compliance", 0) \
        <= n_slots(T[JointState], 10.0)
    remote_rows = _rows(remote_rrd, footer=False)
    wrong = {e: (remote_rows.get(e, 0), n) for e, n in expect.items() if remote_rows.get(e, 0) != n}
    assert not wrong, f"remote viewer, entity: (rows, expected) {wrong}"
    # decimation did something: 120 Hz state drawn at 30 Hz
    assert expect["world/base/arm/actuators"] <= math.ceil(len(T[JointState]) / 4) + 1
    # mission progress in the text log: state or step changes only (steps 1..N)
    assert rows["mission/log"] == len({1 + i // 4 for i in range(len(T[MissionStatus]))})
    assert any("invalid sample" in x for x in lines), "malformed samples are logged (throttled)"

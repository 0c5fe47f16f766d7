"""Exact U-joint angles from the mocap bodies: pure reconstruction, calibration, the stateful
estimator, and end to end against the Motive emulator over real UDP on loopback."""

from __future__ import annotations

import contextlib
import threading
from pathlib import Path

import numpy as np
import pytest
from helpers import free_port
from scipy.spatial.transform import Rotation

from nodes.arm.description import load_arm
from nodes.arm.kinematics import fk_links, fk_tool
from nodes.config import deploy_dir
from nodes.errors import ConfigError
from nodes.estimator.calibration import (
    CalibrationError,
    CalibrationParams,
    calibrate_zero_pose,
    load_calibration,
    nominal,
    save_calibration,
)
from nodes.estimator.client import NatNetClientParams
from nodes.estimator.joints import (
    Geometry,
    JointEstimator,
    ReconstructionError,
    VelocityFilterParams,
    body_in_base,
    reconstruct,
    reconstruct_1,
)
from nodes.estimator.source import MocapSource, SourceSample, frame_body_arrays
from nodes.sim.motive import MotiveEmulator, MotiveParams, arm_bodies

LIMIT = 0.4


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    """The lab arm with +-0.4 rad joint limits (the lab code's range)."""
    text = (deploy_dir() / "arms" / "umarm.toml").read_text()
    assert "q_limit_rad = 0.3" in text
    path = tmp_path_factory.mktemp("arm") / "umarm04.toml"
    path.write_text(text.replace("q_limit_rad = 0.3", f"q_limit_rad = {LIMIT}"))
    a = load_arm(path)
    assert np.allclose(a.q_max_rad, LIMIT) and np.allclose(a.q_min_rad, -LIMIT)
    return a


# A Motive-like world: Y up, the arm hanging from a frame somewhere in the room.
WORLD = np.eye(4)
WORLD[:3, :3] = Rotation.from_euler("xyz", [-90, 20, 5], degrees=True).as_matrix()
WORLD[:3, 3] = [0.8, 1.9, -0.4]


def piece_poses(arm, q, world=WORLD):
    """(..., K, 4, 4) world frames of the pieces: base, then the child of joint 4s-1."""
    q = np.asarray(q, float)
    links = fk_links(arm, q)
    idx = [arm.piece_link(k) for k in range(1, arm.n_segments + 1)]
    base = np.broadcast_to(np.eye(4), q.shape[:-1] + (1, 4, 4))
    return world @ np.concatenate([base, links[..., idx, :, :]], axis=-3)


def body_poses(arm, q, offsets=None, world=WORLD):
    """Body positions and (x, y, z, w) quaternions as the emulator attaches the bodies."""
    bodies = arm_bodies(arm, offsets)
    g = piece_poses(arm, q, world)[..., [b.piece for b in bodies], :, :] @ np.stack(
        [b.piece_T_body for b in bodies])
    quat = Rotation.from_matrix(g[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(
        g.shape[:-2] + (4,))
    return g[..., :3, 3], quat, np.ones(g.shape[:-2], dtype=bool)


def random_q(rng, n_configs, arm):
    return rng.uniform(arm.q_min_rad, arm.q_max_rad, (n_configs, arm.n_joints))


def random_offsets(arm, rng, along_m=0.0, lateral_m=0.0):
    """Arbitrary body frames, as Motive creates them (the base body's x axis kept across the
    spine's y: the calibration's convention), pivots off their U-joint centres by up to
    ``along_m`` along the spine and ``lateral_m`` across it (piece frame)."""
    out = {}
    for b in arm.mocap_bodies:
        g = np.eye(4)
        if b.piece == 0:
            g[:3, :3] = Rotation.from_euler("YX", rng.uniform(-60, 60, 2), degrees=True).as_matrix()
        else:
            g[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
        shift = np.array([*rng.uniform(-lateral_m, lateral_m, 2), rng.uniform(-along_m, along_m)])
        g[:3, 3] = g[:3, :3].T @ shift            # expressed in the body frame
        out[b.id] = g
    return out


# --- pure reconstruction ---------------------------------------------------------------------

def test_angles_are_exact_over_random_configurations(arm):
    """With exact body poses the 12 angles and the tool pose match FK to float64 round-off."""
    rng = np.random.default_rng(1)
    q = random_q(rng, 2000, arm)
    p, quat, tracked = body_poses(arm, q)
    rec = reconstruct(Geometry.from_arm(arm), p, quat, tracked)
    assert rec.valid.all() and rec.tool_valid.all()
    np.testing.assert_allclose(rec.q_rad, q, atol=1e-12, rtol=0)
    tool = fk_tool(arm, q)
    np.testing.assert_allclose(rec.tool_p_m, tool[..., :3, 3], atol=1e-12)
    np.testing.assert_allclose(rec.tool_r, tool[..., :3, :3], atol=1e-12)


def test_exact_far_beyond_the_limits_where_swing_only_methods_fail(arm):
    """+-1.2 rad on every joint: still exact (the lab's swing-only method is 0.06 rad off at 0.35)."""
    rng = np.random.default_rng(2)
    q = rng.uniform(-1.2, 1.2, (500, arm.n_joints))
    p, quat, tracked = body_poses(arm, q)
    rec = reconstruct(Geometry.from_arm(arm), p, quat, tracked)
    np.testing.assert_allclose(rec.q_rad, q, atol=1e-10, rtol=0)


def test_fast_path_equals_the_vectorised_one(arm):
    """reconstruct_1 (plain floats, per frame) and reconstruct (numpy) agree, noise and losses
    included, on every output."""
    rng = np.random.default_rng(3)
    geom = Geometry.from_arm(arm)
    q = random_q(rng, 300, arm)
    p, quat, tracked = body_poses(arm, q)
    p = p + rng.normal(0, 2e-4, p.shape)
    quat = quat + rng.normal(0, 1e-3, quat.shape)
    quat[rng.random(quat.shape[:-1]) < 0.3] *= -1           # either sign is the same rotation
    tracked = rng.random(tracked.shape) > 0.2
    rec = reconstruct(geom, p, quat, tracked)
    for i in range(len(q)):
        qf, vf, tp, tr, tv = reconstruct_1(geom, p[i], quat[i], tracked[i])
        assert vf == rec.valid[i].tolist() and tv == rec.tool_valid[i]
        np.testing.assert_allclose(np.array(qf)[vf], rec.q_rad[i][rec.valid[i]], atol=1e-12)
        if tv:
            np.testing.assert_allclose(tp, rec.tool_p_m[i], atol=1e-12)
            np.testing.assert_allclose(tr, rec.tool_r[i], atol=1e-12)


def test_validity_follows_the_pieces(arm):
    """A segment's 4 joints are valid iff both pieces around it keep a tracked body; a piece
    with two bodies survives losing either (hardware-facts section 5's layout)."""
    geom = Geometry.from_arm(arm)
    rng = np.random.default_rng(4)
    q = random_q(rng, 1, arm)[0]
    p, quat, _ = body_poses(arm, q)
    piece = np.array([b.piece for b in arm.mocap_bodies])
    for mask in range(1 << len(piece)):
        tracked = np.array([(mask >> i) & 1 == 0 for i in range(len(piece))])
        piece_ok = np.array([tracked[piece == k].any() for k in range(arm.n_segments + 1)])
        seg_ok = piece_ok[:-1] & piece_ok[1:]
        q1, valid, *_, tool_valid = reconstruct_1(geom, p, quat, tracked)
        assert valid == np.repeat(seg_ok, 4).tolist(), mask
        assert tool_valid == (piece_ok[0] and piece_ok[-1])
        np.testing.assert_allclose(np.array(q1)[valid], q[np.array(valid)], atol=1e-12)
    # the lab's layout: only body 0 (alone on the base) takes joints with it
    tracked = np.ones(len(piece), dtype=bool)
    tracked[0] = False
    assert reconstruct_1(geom, p, quat, tracked)[1] == [False] * 4 + [True] * 8


def test_bad_poses_count_as_untracked(arm):
    geom = Geometry.from_arm(arm)
    p, quat, tracked = body_poses(arm, np.zeros(arm.n_joints))
    for bad in ("nan_p", "inf_q", "zero_q"):
        pp, qq = p.copy(), quat.copy()
        if bad == "nan_p":
            pp[0, 1] = np.nan
        elif bad == "inf_q":
            qq[0, 2] = np.inf
        else:
            qq[0] = 0.0
        rec = reconstruct(geom, pp, qq, tracked)
        assert not rec.valid[:4].any() and rec.valid[4:].all()
        assert reconstruct_1(geom, pp, qq, tracked)[1] == rec.valid.tolist()


def test_a_piece_without_bodies_is_refused(arm, tmp_path):
    text = (deploy_dir() / "arms" / "umarm.toml").read_text()
    head, _, _ = text.partition("[[mocap.body]]")
    bodies = "".join(f'[[mocap.body]]\nid = {1000 + i}\npiece = {pc}\npivot = "{pv}"\n'
                     for i, (pc, pv) in enumerate([(0, "u0"), (1, "u1"), (3, "u5")]))
    path = tmp_path / "sparse.toml"
    path.write_text(head + bodies)
    with pytest.raises(ReconstructionError, match=r"pieces \[2\]"):
        Geometry.from_arm(load_arm(path))


# --- the stateful estimator ------------------------------------------------------------------

def test_lost_body_holds_its_joints_and_they_come_back(arm):
    est = JointEstimator(arm)
    rng = np.random.default_rng(7)
    qs = random_q(rng, 4, arm)
    dt = 8_333_333
    p, quat, tracked = body_poses(arm, qs[0])
    e0 = est.update(p, quat, tracked, frame=1, t_meas_mono_ns=dt, t_meas_wall_ns=dt)
    assert e0.valid.all()
    p, quat, tracked = body_poses(arm, qs[1])
    tracked[0] = False                                   # base body lost: segment 1 unobservable
    e1 = est.update(p, quat, tracked, frame=2, t_meas_mono_ns=2 * dt, t_meas_wall_ns=2 * dt)
    assert e1.valid.tolist() == [False] * 4 + [True] * 8
    np.testing.assert_allclose(e1.q_rad[:4], qs[0][:4], atol=1e-12)          # held
    np.testing.assert_allclose(e1.q_rad[4:], qs[1][4:], atol=1e-12)
    assert (e1.dq_rad_s[:4] == 0).all() and not e1.tool_valid
    np.testing.assert_allclose(e1.tool_p_m, e0.tool_p_m)                       # held too
    p, quat, tracked = body_poses(arm, qs[2])
    e2 = est.update(p, quat, tracked, frame=3, t_meas_mono_ns=3 * dt, t_meas_wall_ns=3 * dt)
    assert e2.valid.all() and e2.tool_valid
    np.testing.assert_allclose(e2.q_rad, qs[2], atol=1e-12)
    assert (e2.dq_rad_s[:4] == 0).all()                  # restarted, no spike across the gap
    assert (e2.dq_rad_s[4:] != 0).all()


def test_velocity_filter_tracks_a_ramp_and_weighs_dropped_frames(arm):
    params = VelocityFilterParams(cutoff_hz=20.0, max_gap_s=0.1)
    est = JointEstimator(arm, velocity=params)
    rate = np.linspace(-0.3, 0.3, arm.n_joints)          # rad/s
    t = 0
    for k in range(60):
        t += 8_333_333 * (3 if k == 30 else 1)           # two frames dropped at k = 30
        q = rate * t * 1e-9
        p, quat, tracked = body_poses(arm, q)
        e = est.update(p, quat, tracked, frame=k, t_meas_mono_ns=t, t_meas_wall_ns=t)
    np.testing.assert_allclose(e.dq_rad_s, rate, rtol=1e-6, atol=1e-9)
    t += int(0.2e9)                                      # a gap longer than max_gap_s
    p, quat, tracked = body_poses(arm, rate * t * 1e-9)
    e = est.update(p, quat, tracked, frame=99, t_meas_mono_ns=t, t_meas_wall_ns=t)
    assert (e.dq_rad_s == 0).all() and e.valid.all()


def test_velocity_filter_step_response_is_first_order(arm):
    """One step of the raw difference moves dq by alpha = 1 - exp(-2 pi fc dt)."""
    est = JointEstimator(arm, velocity=VelocityFilterParams(cutoff_hz=10.0))
    dt = 0.01
    q = np.zeros(arm.n_joints)
    for k in range(2):
        q[0] = 0.0 if k == 0 else 0.001
        p, quat, tracked = body_poses(arm, q)
        e = est.update(p, quat, tracked, frame=k, t_meas_mono_ns=int((k + 1) * dt * 1e9),
                       t_meas_wall_ns=0)
    alpha = 1 - np.exp(-2 * np.pi * 10.0 * dt)
    assert e.dq_rad_s[0] == pytest.approx(alpha * 0.001 / dt, rel=1e-6)


# --- calibration -----------------------------------------------------------------------------

def capture_at_zero(arm, offsets, rng, n=120, noise_p=0.0, noise_r=0.0, world=WORLD):
    p, quat, tracked = body_poses(arm, np.zeros((n, arm.n_joints)), offsets, world)
    p = p + rng.normal(0, noise_p, p.shape) if noise_p else p
    if noise_r:
        rv = rng.normal(0, noise_r, p.shape)
        quat = (Rotation.from_quat(quat.reshape(-1, 4)) * Rotation.from_rotvec(rv.reshape(-1, 3))
                ).as_quat().reshape(quat.shape)
    return p, quat, tracked


def test_calibration_recovers_arbitrary_body_frames(arm):
    """Bodies in arbitrary orientations: after a zero-pose capture the angles are exact again.
    The base body may be tilted any way that keeps its x axis across the spine's y."""
    rng = np.random.default_rng(8)
    offsets = random_offsets(arm, rng)
    p, quat, tracked = capture_at_zero(arm, offsets, rng)
    cal = calibrate_zero_pose(arm, p, quat, tracked)
    geom = Geometry.from_arm(arm, cal)
    q = random_q(rng, 500, arm)
    p, quat, tracked = body_poses(arm, q, offsets)
    rec = reconstruct(geom, p, quat, tracked)
    np.testing.assert_allclose(rec.q_rad, q, atol=1e-9, rtol=0)
    tool = fk_tool(arm, q)
    np.testing.assert_allclose(rec.tool_p_m, tool[..., :3, 3], atol=1e-9)
    assert max(b.residual_m for b in cal.body) < 1e-12
    # without the calibration the same bodies give garbage
    bad = reconstruct(Geometry.from_arm(arm), p, quat, tracked)
    assert np.abs(bad.q_rad - q).max() > 0.1


def test_lateral_pivot_errors_are_not_observable_and_bounded(arm, capsys):
    """A pivot off its U-joint centre *across* the spine cannot be told from a bent spine at
    q = 0, so no calibration removes it: 1 mm gives a bias of a few mrad, and the calibration
    reports the residual so the operator can fix the pivot in Motive."""
    rng = np.random.default_rng(18)
    offsets = random_offsets(arm, rng, along_m=0.0, lateral_m=0.001)
    cal = calibrate_zero_pose(arm, *capture_at_zero(arm, offsets, rng))
    q = random_q(rng, 300, arm)
    rec = reconstruct(Geometry.from_arm(arm, cal), *body_poses(arm, q, offsets))
    err = np.abs(rec.q_rad - q).max()
    with capsys.disabled():
        print(f"\n[1 mm lateral pivot error] max joint bias {err * 1e3:.2f} mrad, largest "
              f"calibration residual {max(b.residual_m for b in cal.body) * 1e3:.2f} mm")
    assert 1e-5 < err < 0.02


def test_calibration_with_noisy_capture(arm):
    rng = np.random.default_rng(9)
    offsets = random_offsets(arm, rng)
    p, quat, tracked = capture_at_zero(arm, offsets, rng, n=240, noise_p=2e-4, noise_r=1e-3)
    cal = calibrate_zero_pose(arm, p, quat, tracked)
    q = random_q(rng, 300, arm)
    p, quat, tracked = body_poses(arm, q, offsets)
    rec = reconstruct(Geometry.from_arm(arm, cal), p, quat, tracked)
    err = np.abs(rec.q_rad - q)
    assert err.max() < 2e-3, err.max()       # 240 frames of 0.2 mm / 1 mrad: ~0.1 mrad offsets


def test_nominal_calibration_is_the_identity(arm):
    rng = np.random.default_rng(10)
    q = random_q(rng, 50, arm)
    p, quat, tracked = body_poses(arm, q)
    a = reconstruct(Geometry.from_arm(arm), p, quat, tracked)
    b = reconstruct(Geometry.from_arm(arm, nominal(arm)), p, quat, tracked)
    np.testing.assert_allclose(a.q_rad, b.q_rad, atol=1e-14)


def test_calibration_capture_checks(arm):
    rng = np.random.default_rng(11)
    offsets = random_offsets(arm, rng)
    p, quat, tracked = capture_at_zero(arm, offsets, rng, n=50)
    t2 = tracked.copy()
    t2[:30, 3] = False
    with pytest.raises(CalibrationError, match="body 1003 tracked in 20 of 50"):
        calibrate_zero_pose(arm, p, quat, t2)
    p2 = p.copy()
    p2[:, 5] += np.linspace(0, 0.01, 50)[:, None]
    with pytest.raises(CalibrationError, match="body 1005 moved"):
        calibrate_zero_pose(arm, p2, quat, tracked)
    q_bent = np.zeros(arm.n_joints)
    q_bent[4] = 0.2                                   # not at zero
    pb, qb, tb = body_poses(arm, np.broadcast_to(q_bent, (50, arm.n_joints)), offsets)
    with pytest.raises(CalibrationError, match="is the arm at zero"):
        calibrate_zero_pose(arm, pb, qb, tb)
    with pytest.raises(CalibrationError, match="expected"):
        calibrate_zero_pose(arm, p[:, :3], quat[:, :3], tracked[:, :3])
    ok = calibrate_zero_pose(arm, p, quat, tracked, CalibrationParams(max_residual_m=0.02))
    assert ok.frames == 50


def test_calibration_file_round_trip_and_validation(arm, tmp_path):
    rng = np.random.default_rng(12)
    offsets = random_offsets(arm, rng)
    cal = calibrate_zero_pose(arm, *capture_at_zero(arm, offsets, rng, n=10))
    path = tmp_path / "mocap.toml"
    save_calibration(path, cal)
    back = load_calibration(path, arm)
    assert back == cal
    text = path.read_text()
    cases = {
        "unknown key": (text.replace("residual_m =", "residu_m =", 1), "unknown key"),
        "wrong arm": (text.replace('arm = "umarm"', 'arm = "other"'), "not 'umarm'"),
        "bad quaternion": (text.replace("quat_xyzw = [", "quat_xyzw = [3.0, ", 1)
                           .replace(", ", ",", 0), "quat_xyzw"),
        "missing body": (text[:text.rindex("[[body]]")], "do not match"),
        "not toml": ("arm = ", "not valid TOML"),
    }
    for name, (bad, match) in cases.items():
        p = tmp_path / f"{name.replace(' ', '_')}.toml"
        p.write_text(bad)
        with pytest.raises(ConfigError, match=match):
            load_calibration(p, arm)
    with pytest.raises(ConfigError, match="file not found"):
        load_calibration(tmp_path / "nope.toml", arm)


# --- end to end: the Motive emulator over real UDP, our client, the estimator ---------------

class Rig:
    """Emulator (frames on demand) + MocapSource on loopback; measure(q) -> the estimate."""

    def __init__(self, arm, *, multicast, version, noise=False, offsets=None, calibration=None,
                 seed=0, free_bodies=None):
        self.arm = arm
        self.q = np.zeros(arm.n_joints)
        cmd, data = free_port(), free_port()
        extra = {} if noise else {"noise_position_m": 0.0, "noise_orientation_rad": 0.0}
        self.emu = MotiveEmulator(
            arm, lambda: piece_poses(arm, self.q), MotiveParams(
                command_port=cmd, data_port=data, multicast=multicast, natnet_version=version,
                seed=seed, **extra), offsets=offsets, free_bodies=free_bodies)
        self.samples: dict[int, SourceSample] = {}
        self.cond = threading.Condition()
        self.source = MocapSource(arm, NatNetClientParams(
            command_port=cmd, data_port=data, multicast=multicast, echo_period_s=0.2),
            calibration, on_sample=self._sample)

    def _sample(self, s: SourceSample) -> None:
        with self.cond:
            self.samples[s.estimate.frame] = s
            self.cond.notify_all()

    def __enter__(self):
        self.emu.start(stream=False)
        self.source.start()
        self.source.client.wait_connected(5.0)
        return self

    def __exit__(self, *exc):
        self.source.stop()
        self.emu.stop()

    def measure(self, q) -> SourceSample:
        self.q = np.asarray(q, float)
        n = self.emu.publish()
        with self.cond:
            assert self.cond.wait_for(lambda: n in self.samples, 5.0), f"frame {n} never arrived"
            return self.samples.pop(n)


MODES = [(True, "3.0"), (True, "4.1"), (False, "3.0"), (False, "4.1")]


@pytest.mark.parametrize(("multicast", "version"), MODES,
                         ids=[f"{'multicast' if m else 'unicast'}-{v}" for m, v in MODES])
def test_emulator_to_angles_exact_without_noise(arm, multicast, version, capsys):
    """Real NatNet frames (float32) over UDP: every angle within 1e-5 rad of the truth."""
    rng = np.random.default_rng(13)
    with Rig(arm, multicast=multicast, version=version) as rig:
        worst = 0.0
        worst_tool = 0.0
        for q in random_q(rng, 40, arm):
            s = rig.measure(q)
            assert s.estimate.valid.all() and s.estimate.tool_valid
            worst = max(worst, float(np.abs(s.estimate.q_rad - q).max()))
            worst_tool = max(worst_tool, float(np.linalg.norm(
                s.estimate.tool_p_m - fk_tool(arm, q)[:3, 3])))
        assert rig.source.client_stats().decode_errors == 0
        assert rig.source.client_stats().version.major == int(version[0])
    with capsys.disabled():
        print(f"\n[no noise, {'multicast' if multicast else 'unicast'} NatNet {version}] worst "
              f"joint error {worst:.2e} rad, worst tool error {worst_tool:.2e} m over 40 configs")
    assert worst <= 1e-5, worst
    assert worst_tool <= 1e-5, worst_tool


def test_emulator_to_angles_with_calibration(arm):
    """Arbitrary Motive body frames, calibrated from a capture streamed at q = 0, over UDP."""
    rng = np.random.default_rng(14)
    offsets = random_offsets(arm, rng)
    with Rig(arm, multicast=True, version="4.1", offsets=offsets) as rig:
        frames = [rig.measure(np.zeros(arm.n_joints)).raw.frame for _ in range(10)]
    ids = np.array([b.id for b in arm.mocap_bodies])
    arrays = [frame_body_arrays(f, ids) for f in frames]
    cal = calibrate_zero_pose(arm, *(np.stack(a) for a in zip(*arrays, strict=True)))
    with Rig(arm, multicast=True, version="4.1", offsets=offsets, calibration=cal) as rig:
        for q in random_q(rng, 20, arm):
            s = rig.measure(q)
            assert np.abs(s.estimate.q_rad - q).max() <= 1e-5


def test_default_noise_rms_figure(arm, capsys):
    """The figure for the report: RMS joint and tool errors with Motive-like noise (0.2 mm per
    axis, 1 mrad per axis). Only a loose sanity bound is asserted."""
    rng = np.random.default_rng(15)
    errs, tool_errs = [], []
    with Rig(arm, multicast=True, version="4.1", noise=True, seed=16) as rig:
        for q in random_q(rng, 300, arm):
            s = rig.measure(q)
            errs.append(s.estimate.q_rad - q)
            tool_errs.append(np.linalg.norm(s.estimate.tool_p_m - fk_tool(arm, q)[:3, 3]))
    errs = np.array(errs)
    rms_joint = np.sqrt(np.mean(errs ** 2, axis=0))
    rms_tool = float(np.sqrt(np.mean(np.square(tool_errs))))
    with capsys.disabled():
        print(f"\n[noise 0.2 mm / 1 mrad] RMS joint error per joint [mrad]: "
              f"{np.array2string(rms_joint * 1e3, precision=2)}; all joints "
              f"{np.sqrt(np.mean(errs ** 2)) * 1e3:.2f} mrad; RMS tool position error "
              f"{rms_tool * 1e3:.3f} mm")
    assert rms_joint.max() < 0.01 and rms_tool < 0.002


@pytest.mark.parametrize("mode", ["untracked", "absent"])
def test_lost_body_over_udp(arm, mode):
    """A body lost -> its joints invalid in the very next frame, held, valid again on return."""
    rng = np.random.default_rng(17)
    qs = random_q(rng, 6, arm)
    with Rig(arm, multicast=True, version="4.1") as rig:
        s = rig.measure(qs[0])
        assert s.estimate.valid.all()
        rig.emu.set_lost(1000, mode)                      # the base body: segment 1 unobservable
        for q in qs[1:4]:
            s = rig.measure(q)
            assert s.estimate.valid.tolist() == [False] * 4 + [True] * 8
            np.testing.assert_allclose(s.estimate.q_rad[:4], qs[0][:4], atol=1e-5)
            np.testing.assert_allclose(s.estimate.q_rad[4:], q[4:], atol=1e-5)
            assert not s.estimate.tool_valid
        assert rig.source.status().state == "degraded"
        rig.emu.set_lost(1000, None)
        s = rig.measure(qs[4])
        assert s.estimate.valid.all() and s.estimate.tool_valid
        np.testing.assert_allclose(s.estimate.q_rad, qs[4], atol=1e-5)
        assert rig.source.status().state == "ok"
        # a second body on a two-body piece costs nothing
        rig.emu.set_lost(1002, mode)
        s = rig.measure(qs[5])
        assert s.estimate.valid.all()
        np.testing.assert_allclose(s.estimate.q_rad, qs[5], atol=1e-5)


def test_the_wand_in_the_base_frame_over_udp(arm):
    """The hand-held wand (a free body of the emulated Motive) comes out of real NatNet frames in
    the arm's base frame, whatever the arm's posture and the room's frame; untracked (or with
    the base body untracked) it has no pose."""
    rng = np.random.default_rng(19)
    t_bw = np.eye(4)
    t_bw[:3, :3] = Rotation.from_euler("zyx", [30, -10, 5], degrees=True).as_matrix()
    t_bw[:3, 3] = [0.12, -0.07, -0.61]
    wid = arm.wand_id
    assert wid == 1007
    geom = Geometry.from_arm(arm)

    def wand_pose(s):
        return body_in_base(geom, {b.id: (b.position, b.orientation, bool(b.params & 1))
                                   for b in s.raw.frame.rigid_bodies}, wid)

    with Rig(arm, multicast=True, version="4.1", free_bodies={wid: lambda t_ns: WORLD @ t_bw}) as rig:
        assert wid in {d.id for d in rig.emu.model_definitions().rigid_bodies}
        for q in random_q(rng, 10, arm):
            p, r = wand_pose(rig.measure(q))
            assert np.linalg.norm(p - t_bw[:3, 3]) < 1e-5          # float32 on the wire
            assert np.abs(r - t_bw[:3, :3]).max() < 1e-5
        rig.emu.set_lost(wid, "untracked")
        assert wand_pose(rig.measure(np.zeros(arm.n_joints))) is None
        rig.emu.set_lost(wid, None)
        rig.emu.set_lost(1000, "untracked")                       # the base unseen: no base frame
        assert wand_pose(rig.measure(np.zeros(arm.n_joints))) is None


def test_measurement_time_is_the_exposure_time(arm):
    """t_meas = arrival - Motive's latency - transit: close to the emulator's exposure time
    (20 ms before sending here), in both host clocks."""
    with Rig(arm, multicast=True, version="4.1") as rig, contextlib.ExitStack():
        errors = []
        for _ in range(15):
            s = rig.measure(np.zeros(arm.n_joints))
            rec = next(r for r in rig.emu.history if r.frame_number == s.estimate.frame)
            errors.append(s.estimate.t_meas_mono_ns - rec.t_exposure_ns)
            rf = s.raw
            assert rf.t_arrival_mono_ns - rf.t_meas_mono_ns == rf.latency_ns + rf.transit_ns
            assert rf.t_arrival_wall_ns - rf.t_meas_wall_ns == rf.latency_ns + rf.transit_ns
            assert s.t_ready_mono_ns >= rf.t_arrival_mono_ns
    # latency 5 ms (the default) is subtracted; what remains is the transit estimate's error
    assert min(abs(e) for e in errors) < 1_000_000, errors


def test_default_arm_path_is_not_touched(arm):
    assert Path(arm.file).name == "umarm04.toml"

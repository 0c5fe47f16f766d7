"""The Hall encoders from the sensor to the closed loop: the calibration's maths against the
simulator's sensor model, the ``hall`` source over a real pty (the hub) and a real socket (the
SPI chain), ``umarm calibrate encoders``, and a stack on encoders alone losing its hub."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, wait_for

from nodes.arm.description import load_arm
from nodes.errors import ConfigError
from nodes.estimator.encoder_calibration import (
    RAD_PER_COUNT,
    EncoderCalibrationError,
    fit_sweep,
    fit_zero,
    joint_angles_rad,
    load_encoder_calibration,
    save_encoder_calibration,
)
from nodes.estimator.hall import HallSource, HubReadout, SpiReadout, SpiReadoutParams
from nodes.estimator.hall_hub import HubReaderParams
from nodes.sim.encoders import As5048Chain, EncoderModel, EncoderModelParams, HubEmulator
from nodes.sim.spi_server import SpiSocketServer

MIXED = (1, -1, 1, 1, -1, 1, -1, -1, 1, 1, -1, 1)
NOISE_RAD = math.radians(0.06)          # the sensor model's default: the data sheet's maximum


@pytest.fixture(scope="module")
def arm():
    return load_arm()


def circ_mean(counts: np.ndarray) -> np.ndarray:
    return np.mod(np.angle(np.exp(1j * counts * RAD_PER_COUNT).mean(axis=0)), 2 * math.pi)


def sweep_data(arm, model, poses=24, per_pose=40, ref_sigma_rad=0.3e-3, seed=1):
    """What the sweep gathers: per pose the sensors' circular mean and a reference with a
    mocap-like error (averaged frames)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(arm.q_min_rad * 0.85, arm.q_max_rad * 0.85, (poses, arm.n_joints))
    m = np.array([circ_mean(np.array([model.measure_counts(x) for _ in range(per_pose)])) for x in q])
    return m, q + rng.normal(0.0, ref_sigma_rad, q.shape)


def errors_over_range(arm, model, cal, noise=False):
    d, z, h = cal.arrays()
    qs = np.linspace(arm.q_min_rad, arm.q_max_rad, 301)
    return np.array([joint_angles_rad(model.measure_counts(q, noise=noise) * RAD_PER_COUNT, d, z, h) - q
                     for q in qs])


# --- the calibration's maths -------------------------------------------------------------------

def test_a_full_turn_recovers_each_sensors_offset_direction_and_harmonics(arm):
    """On a rotary bench (a whole turn) the five terms are identifiable: the fitted correction
    equals the model's harmonics and its zero the model's offset."""
    model = EncoderModel(EncoderModelParams(directions=MIXED, seed=7))
    q = np.linspace(-math.pi, math.pi, 3600, endpoint=False)[:, None] * np.ones(arm.n_joints)
    m = model.measure_counts(q) * RAD_PER_COUNT     # noise 1 mrad: each term +-0.025 mrad (1 sigma)
    # a turn is outside the joint limits: fit against the bench's angle, no span checks apply
    cal = fit_sweep(arm, m, q, reference_sigma_rad=1e-6, prior_rad=1.0, min_span_rad=0.0)
    d, z, h = cal.arrays()
    assert np.array_equal(d, np.array(MIXED, dtype=float))
    a, ph = model.amps_rad, model.phases_rad
    # model: e(theta) = a1 sin(theta + p1) + a2 sin(2 theta + p2); the fit's h(m) ~ e(m) + b0
    want = np.stack([a[:, 0] * np.sin(ph[:, 0]), a[:, 0] * np.cos(ph[:, 0]),
                     a[:, 1] * np.sin(ph[:, 1]), a[:, 1] * np.cos(ph[:, 1])], axis=1)
    got = h[:, 1:]
    assert np.abs(got - want).max() < 0.1e-3, (got - want) * 1e3       # 0.1 mrad of ~5-9 mrad terms
    offset = np.mod(z + h[:, 0], 2 * math.pi)       # the magnet's angle at q = 0
    assert np.abs(np.angle(np.exp(1j * (offset - model.offsets_rad)))).max() < 0.1e-3


def test_a_sweep_over_the_joint_range_calibrates_to_well_under_a_milliradian(arm):
    model = EncoderModel(EncoderModelParams(directions=MIXED, seed=3))
    m, q_ref = sweep_data(arm, model)
    cal = fit_sweep(arm, m, q_ref)
    assert [s.direction for s in cal.sensor] == list(MIXED)
    sys_err = errors_over_range(arm, model, cal)
    rms = np.sqrt((sys_err ** 2).mean(axis=0))
    # the noiseless reading still carries the 14-bit quantisation (0.11 mrad RMS)
    assert rms.max() < 0.5e-3, rms * 1e3
    total = errors_over_range(arm, model, cal, noise=True)
    total_rms = float(np.sqrt((total ** 2).mean()))
    # one reading is limited by the sensor's own noise (0.06 deg = 1.05 mrad RMS, data sheet max)
    assert total_rms < math.hypot(NOISE_RAD, 0.5e-3), total_rms
    print(f"sweep calibration: systematic {np.sqrt((sys_err ** 2).mean()) * 1e3:.3f} mrad RMS "
          f"(worst joint {rms.max() * 1e3:.3f}), one reading {total_rms * 1e3:.3f} mrad RMS")


def test_the_zero_calibration_leaves_the_harmonic_error(arm):
    """Without mocap: the zero is exact, the eccentricity remains (a few mrad at the ends)."""
    model = EncoderModel(EncoderModelParams(seed=3))
    m = np.array([model.measure_counts(np.zeros(arm.n_joints)) * RAD_PER_COUNT for _ in range(500)])
    cal = fit_zero(arm, m)
    err = errors_over_range(arm, model, cal)
    assert np.abs(err[150]).max() < 0.3e-3                  # q = 0: the zero itself
    assert 0.5e-3 < np.abs(err).max() < 20e-3               # the harmonic error is left


def test_swapped_sensors_are_refused_naming_both(arm):
    model = EncoderModel(EncoderModelParams(seed=3))
    m, q_ref = sweep_data(arm, model, poses=16)
    m[:, [2, 5]] = m[:, [5, 2]]
    with pytest.raises(EncoderCalibrationError, match="sensor 2 follows joint 5"):
        fit_sweep(arm, m, q_ref)


def test_a_joint_that_did_not_move_and_a_moving_zero_are_refused(arm):
    model = EncoderModel(EncoderModelParams(seed=3))
    m, q_ref = sweep_data(arm, model, poses=12)
    q_ref[:, 4] = 0.01
    with pytest.raises(EncoderCalibrationError, match="joint 4 .* moved 0.000 rad"):
        fit_sweep(arm, m, q_ref)
    q = np.zeros((200, arm.n_joints))
    q[:, 7] = np.linspace(0, 0.1, 200)
    m = np.array([model.measure_counts(x) * RAD_PER_COUNT for x in q])
    with pytest.raises(EncoderCalibrationError, match=r"sensor 7 \(s2_bot_b\) spread"):
        fit_zero(arm, m)


def test_the_digest_follows_the_joints_not_the_mocap_layout(arm, tmp_path):
    """Naming the wand (or moving a mocap body) keeps an encoder calibration; a joint limit
    changed voids it."""
    from nodes.arm.description import load_arm

    text = arm.file.read_text()
    assert "wand_id = 1007" in text and "q_limit_rad = 0.3" in text
    (tmp_path / "a.toml").write_text(text.replace("wand_id = 1007", "wand_id = 1008"))
    (tmp_path / "b.toml").write_text(text.replace("q_limit_rad = 0.3", "q_limit_rad = 0.35"))
    assert load_arm(tmp_path / "a.toml").digest == arm.digest
    assert load_arm(tmp_path / "b.toml").digest != arm.digest


def test_a_calibration_for_another_arm_or_description_is_refused(arm, tmp_path):
    model = EncoderModel(EncoderModelParams(seed=3))
    cal = fit_zero(arm, np.array([model.measure_counts(np.zeros(12)) * RAD_PER_COUNT for _ in range(50)]))
    path = tmp_path / "enc.toml"
    save_encoder_calibration(path, cal)
    assert load_encoder_calibration(path, arm).sensor == cal.sensor
    text = path.read_text()
    path.write_text(text.replace(f'arm_digest = "{arm.digest}"', 'arm_digest = "0123456789abcdef"'))
    with pytest.raises(ConfigError, match="arm_digest.*another version of the arm description"):
        load_encoder_calibration(path, arm)
    path.write_text(text.replace('arm = "umarm"', 'arm = "other"'))
    with pytest.raises(ConfigError, match="calibration of arm 'other'"):
        load_encoder_calibration(path, arm)
    path.write_text(text.replace("direction = 1", "direction = 2", 1))
    with pytest.raises(ConfigError, match="direction"):
        load_encoder_calibration(path, arm)


def test_the_shipped_sim_calibration_fits_the_simulators_sensors(arm):
    """deploy/calibration/sim-encoders.toml came from the mocap sweep on sim-encoders.toml;
    against the simulator's (seeded) sensors it is well under a milliradian over the range."""
    cal = load_encoder_calibration(REPO / "deploy" / "calibration" / "sim-encoders.toml", arm)
    model = EncoderModel(EncoderModelParams(directions=tuple(int(d) for d in arm.encoder_directions)))
    err = errors_over_range(arm, model, cal)
    rms = float(np.sqrt((err ** 2).mean()))
    assert cal.method == "sweep" and rms < 0.5e-3, rms


# --- the hall source on real devices -------------------------------------------------------------

class Angles:
    def __init__(self, n):
        self.q = np.zeros(n)

    def __call__(self):
        return self.q


def exact_calibration(arm, model, tmp_path):
    m, q_ref = sweep_data(arm, model, poses=16, ref_sigma_rad=0.0)
    cal = fit_sweep(arm, m, q_ref)
    path = tmp_path / "enc.toml"
    save_encoder_calibration(path, cal)
    return cal, path


def test_the_hub_source_tracks_the_truth_and_invalidates_a_frozen_sensor(arm, tmp_path):
    params = EncoderModelParams(directions=MIXED, seed=5)
    cal, _ = exact_calibration(arm, EncoderModel(params), tmp_path)
    angles = Angles(arm.n_joints)
    angles.q = np.linspace(-0.25, 0.25, arm.n_joints)
    samples = []
    with HubEmulator(angles, EncoderModel(params), rate_hz=500.0) as hub:
        src = HallSource(arm, HubReadout(HubReaderParams(port=hub.port)), cal, on_sample=samples.append)
        with src:
            wait_for(lambda: len(samples) > 200, 5.0, "no hub readings")
            q = np.array([s.estimate.q_rad for s in samples[-200:]])
            assert np.abs(q.mean(axis=0) - angles.q).max() < 0.5e-3
            assert all(s.estimate.valid.all() and s.estimate.tool_valid for s in samples[-200:])
            assert src.status().state == "ok"
            held = samples[-1].estimate.q_rad[3]
            t0 = time.monotonic()
            hub.freeze(3)
            wait_for(lambda: not samples[-1].estimate.valid[3], 1.0, "the frozen sensor stayed valid")
            dt = time.monotonic() - t0
            last = samples[-1].estimate
            assert last.valid.sum() == arm.n_joints - 1 and not last.tool_valid
            assert abs(last.q_rad[3] - held) < 5e-3 and last.dq_rad_s[3] == 0.0   # held
            assert src.status().state == "degraded" and "s1_bot_b" in src.status().detail
            # detection is bounded by frozen_after_s = 0.1 s (and 50 frames) plus scheduling
            assert dt < 0.3, dt
            hub.freeze(3, False)
            wait_for(lambda: samples[-1].estimate.valid.all(), 1.0, "the sensor never came back")
            print(f"frozen sensor invalid after {dt * 1e3:.0f} ms")


def test_an_unplugged_hub_silences_the_source_and_a_replug_resumes_it(arm, tmp_path):
    params = EncoderModelParams(seed=5)
    cal, _ = exact_calibration(arm, EncoderModel(params), tmp_path)
    samples = []
    with HubEmulator(Angles(arm.n_joints), EncoderModel(params), rate_hz=500.0) as hub:
        src = HallSource(arm, HubReadout(HubReaderParams(port=hub.port, wait_for_device=True)), cal,
                         on_sample=samples.append)
        with src:
            wait_for(lambda: len(samples) > 20, 5.0, "no hub readings")
            hub.unplug()
            wait_for(lambda: src.status().state == "lost", 1.0, "the unplug went unnoticed")
            n = len(samples)
            time.sleep(0.2)
            assert len(samples) == n, "readings after the unplug"
            hub.replug()
            wait_for(lambda: len(samples) > n + 20 and src.status().state == "ok", 5.0, "no resume")


def test_the_spi_chain_over_the_simulators_socket_gives_the_same_angles(arm, tmp_path):
    params = EncoderModelParams(directions=MIXED, seed=9)
    cal, _ = exact_calibration(arm, EncoderModel(params), tmp_path)
    angles = Angles(arm.n_joints)
    angles.q = np.linspace(0.2, -0.2, arm.n_joints)
    chain = As5048Chain(angles, EncoderModel(params))
    server = SpiSocketServer(tmp_path / "spi", chain).start()
    samples = []
    try:
        readout = SpiReadout(SpiReadoutParams(device=f"unix://{tmp_path / 'spi'}", rate_hz=500.0),
                             arm.n_joints)
        with HallSource(arm, readout, cal, on_sample=samples.append) as src:
            wait_for(lambda: len(samples) > 200, 5.0, "no SPI readings")
            q = np.array([s.estimate.q_rad for s in samples[-150:]])
            assert np.abs(q.mean(axis=0) - angles.q).max() < 0.5e-3
            n_before = len(samples)
            chain.corrupt_next_answer(6)         # a flipped bit on MISO: parity catches it
            wait_for(lambda: readout.chain.parity_errors >= 1, 1.0, "the corrupted answer passed")
            # the reading the parity check flagged reaches the source just after it is counted
            wait_for(lambda: any(not s.estimate.valid[6] for s in samples[n_before:]), 2.0,
                     "the flagged reading")
            bad = [s for s in samples[n_before:] if not s.estimate.valid[6]]
            assert bad and all(s.estimate.valid[[0, 1, 2, 3, 4, 5, 7]].all() for s in bad)
            assert src.status().errors >= 1
    finally:
        server.close()


# --- the command line and the closed loop --------------------------------------------------------

@pytest.mark.slow
def test_calibrate_encoders_zero_against_a_simulated_hanging_arm(arm, tmp_path):
    """`umarm calibrate encoders --method zero` on the simulator's hub: the sim arm starts at
    q = 0 vented; the file written loads, and it is exact at zero."""
    from nodes.bench.simstack import SimStack

    hub = tmp_path / "hub"
    ov = {"nodes": {"sim": {"params": {"hub_link": str(hub), "motive_enabled": False}},
                    "estimator": {"params": {"source": "hall", "hall": {
                        "calibration": str(tmp_path / "enc.toml"), "hub": {"port": str(hub)}}}}}}
    with SimStack(ov, robot="calz", only=["sim"]) as s:
        wait_for(lambda: hub.exists(), 20.0, "no hub pty")
        r = subprocess.run([sys.executable, "-m", "nodes.cli", "calibrate", "encoders", "--profile",
                            str(s.profile_path), "--method", "zero", "--samples", "300"],
                           capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "wrote" in r.stdout and (tmp_path / "enc.toml").exists()
    cal = load_encoder_calibration(tmp_path / "enc.toml", arm)
    model = EncoderModel(EncoderModelParams(directions=tuple(int(d) for d in arm.encoder_directions)))
    err = errors_over_range(arm, model, cal)
    assert np.abs(err[150]).max() < 0.5e-3


@pytest.mark.slow
def test_calibrate_encoders_without_a_file_or_a_hub_says_so(tmp_path):
    prof = tmp_path / "p.toml"
    prof.write_text(f'''robot = "x"
arm = "{REPO / 'deploy' / 'arms' / 'umarm.toml'}"
[hosts.local]
router = "tcp/127.0.0.1:7999"
[nodes.estimator.params]
source = "hall"
[nodes.estimator.params.hall.hub]
port = "{tmp_path / 'nohub'}"
''')
    r = subprocess.run([sys.executable, "-m", "nodes.cli", "calibrate", "encoders", "--profile",
                        str(prof)], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 2 and "hall.calibration" in r.stderr, r.stderr
    text = prof.read_text().replace('source = "hall"', 'source = "hall"\n[nodes.estimator.params.hall]\n'
                                    f'calibration = "{tmp_path / "c.toml"}"', 1)
    prof.write_text(text)
    r = subprocess.run([sys.executable, "-m", "nodes.cli", "calibrate", "encoders", "--profile",
                        str(prof)], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 1 and "no such device" in r.stderr and not (tmp_path / "c.toml").exists()


@pytest.mark.slow
def test_the_loop_on_encoders_alone_holds_when_the_hub_is_unplugged(arm, tmp_path):
    """No mocap in the profile: the estimator reads a hub (here in this process, fed the
    simulator's truth, so the test can pull its plug). Unplugged: the source reports it, the
    controller goes stale and holds, the bridge holds then vents -- as when mocap is lost;
    replugged, the loop runs again."""
    from nodes.bench.simstack import SimStack
    from schemas import BusStatus, ControllerStatus, SimTruth

    params = EncoderModelParams(seed=11)
    _, cal_path = exact_calibration(arm, EncoderModel(params), tmp_path)
    angles = Angles(arm.n_joints)
    hub = HubEmulator(angles, EncoderModel(params), rate_hz=500.0, link=tmp_path / "hub").start()
    ov = {"nodes": {"sim": {"params": {"truth_hz": 250.0, "motive_enabled": False}},
                    "estimator": {"restart": False, "params": {"source": "hall", "hall": {
                        "calibration": str(cal_path), "hub": {"port": hub.port}}}}}}
    ctl, bus = [], []
    try:
        with SimStack(ov, robot="hallcut", only=["sim", "bridge", "estimator", "controller"]) as s:
            s.subscribe(SimTruth, lambda m: setattr(angles, "q", np.array(m.q_rad)))
            s.subscribe(ControllerStatus, lambda m: ctl.append((time.monotonic(), m.mode)))
            s.subscribe(BusStatus, lambda m: bus.append((time.monotonic(), m.mode)))
            s.wait_nodes(["sim", "bridge", "estimator", "controller"])
            s.wait_for(lambda: bus and bus[-1][1] == "run" and ctl and ctl[-1][1] == "run", 30,
                       "the loop never ran on the encoders")
            time.sleep(1.0)
            t_cut = time.monotonic()
            hub.unplug()
            s.wait_for(lambda: bus[-1][1] == "safe", 5, "the bridge never went safe")
            after = [(t - t_cut, m) for t, m in bus if t >= t_cut]
            t_hold = next(t for t, m in after if m == "hold")
            t_safe = next(t for t, m in after if m == "safe")
            t_ctl = next(t - t_cut for t, m in ctl if t >= t_cut and m in ("hold", "idle"))
            assert t_ctl < t_hold < t_safe < 2.0, (t_ctl, t_hold, t_safe)
            hub.replug()
            n = len(bus)
            s.wait_for(lambda: any(m == "run" for _, m in bus[n:]), 15, "the loop did not resume")
            print(f"hub unplugged: controller hold {t_ctl:.2f} s, bridge hold {t_hold:.2f} s, "
                  f"safe {t_safe:.2f} s; replugged: running again")
    finally:
        hub.close()


def test_the_field_sim_profiles_read_the_encoders_not_mocap():
    from nodes.profile import load_profile

    for name in ("wearable-sim", "inchworm-sim"):
        p = load_profile(name)
        assert p.node("estimator").params["source"] == "hall"
        assert p.node("sim").params["motive_enabled"] is False
        cal = Path(p.file).parent / p.node("estimator").params["hall"]["calibration"]
        assert cal.resolve() == (REPO / "deploy" / "calibration" / "sim-encoders.toml").resolve()
    for name in ("wearable", "inchworm"):
        assert load_profile(name).node("estimator").params["source"] == "hall"


def test_hall_velocities_are_the_windowed_slope_and_restart_after_an_invalid_joint(arm, tmp_path):
    from nodes.estimator.hall import EncoderReading

    params = EncoderModelParams(seed=5)
    model = EncoderModel(params)
    cal, _ = exact_calibration(arm, EncoderModel(params), tmp_path)
    src = HallSource(arm, HubReadout(HubReaderParams(port="unused")), cal)
    v = np.linspace(-0.5, 0.5, arm.n_joints)            # rad/s
    dq = []
    for k in range(400):
        t_ns = 1_000_000_000 + k * 2_000_000
        q = v * k * 0.002 - 0.2 * np.sign(v)
        valid = np.ones(arm.n_joints, dtype=bool)
        if 200 <= k < 210:
            valid[0] = False
        e = src.estimate(EncoderReading(model.measure_counts(q), valid, t_ns, k))
        dq.append(e.dq_rad_s)
        if k == 205:
            assert e.dq_rad_s[0] == 0.0 and not e.valid[0]
    dq = np.array(dq)
    steady = dq[300:]
    assert np.abs(steady.mean(axis=0) - v).max() < 0.01
    # 1.05 mrad sensor noise: the slope of 10 readings 2 ms apart has sigma ~0.06 rad/s
    assert steady.std(axis=0).max() < 0.1, steady.std(axis=0)
    assert abs(dq[215, 0] - v[0]) < 0.3            # back, from a fresh window


def test_hub_frames_are_stamped_by_the_hubs_clock_not_their_bursty_arrival():
    """Five frames 2 ms apart that arrive together keep their 2 ms spacing (a velocity fitted
    to arrival times would be several times too large); the u32 wrap is unwrapped and a hub
    that restarts its clock starts over."""
    from nodes.estimator.hall import HubClock

    c = HubClock(window_s=2.0)
    rng = np.random.default_rng(0)
    t_hub = np.arange(0, 2000) * 2000                       # 500 Hz, us
    delay_ns = rng.exponential(0.3e6, t_hub.size)            # USB/scheduling delay
    burst = (np.arange(t_hub.size) % 5 == 4)                 # every 5th: the four before it queued
    t_rx = 10**12 + t_hub * 1000 + delay_ns.astype(np.int64)
    for k in np.flatnonzero(burst):
        t_rx[k - 4:k + 1] = t_rx[k]                          # arrive together
    stamps = np.array([c.stamp(int(a), int(b)) for a, b in zip(t_rx, t_hub, strict=True)])
    steps = np.diff(stamps[200:])
    # the hub's 2 ms, give or take the offset's small moves (a less delayed frame comes along)
    dev = np.abs(steps - 2_000_000)
    assert np.percentile(dev, 99) < 20_000 and np.max(dev) < 300_000
    assert np.all(stamps <= t_rx)                            # never later than it arrived
    # arrival-time spacing inside a burst is 0: a fitted velocity would be unbounded
    assert np.min(np.diff(t_rx)) == 0
    # wrap of the u32 microsecond clock
    near = HubClock.WRAP_US - 1000
    a = c.stamp(2 * 10**12, near)
    b = c.stamp(2 * 10**12 + 2_000_000, 1000)                # 2 ms later, after the wrap
    assert b - a == 2_000_000
    # the hub restarted (replugged): its clock went back by far less than a wrap
    c.stamp(3 * 10**12, 5_000_000)
    s = c.stamp(3 * 10**12 + 10**6, 100)
    assert s == 3 * 10**12 + 10**6                           # a fresh start: stamped at arrival


def test_a_wall_clock_step_moves_the_stamps_with_it(arm, tmp_path, monkeypatch):
    """An NTP step of the wall clock: the estimate's wall stamp follows the new clock (a stamp
    fixed to the start-up offset would look 10 s old to every reader after a +10 s step)."""
    import time as _time

    from nodes.estimator.hall import EncoderReading

    params = EncoderModelParams(seed=5)
    model = EncoderModel(params)
    cal, _ = exact_calibration(arm, EncoderModel(params), tmp_path)
    src = HallSource(arm, HubReadout(HubReaderParams(port="unused")), cal)
    q = np.zeros(arm.n_joints)
    valid = np.ones(arm.n_joints, dtype=bool)
    for step_s in (0.0, 10.0, -10.0):
        real = _time.time_ns
        monkeypatch.setattr(_time, "time_ns", lambda real=real, step_s=step_s: real() + int(step_s * 1e9))
        t_mono = _time.monotonic_ns()
        e = src.estimate(EncoderReading(model.measure_counts(q), valid, t_mono, 1))
        assert abs((_time.time_ns() - e.t_meas_wall_ns) / 1e9) < 0.05, step_s
        monkeypatch.undo()

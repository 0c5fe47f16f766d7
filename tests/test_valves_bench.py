"""``umarm bench valves`` (nodes/bench/valves.py): the spectrum and noise it measures, the captures it
refuses, and that the fit names the band a hold ran with -- on the harness, and through the real
process chain (Motive emulator over loopback UDP, estimator, controller, bridge, bus pty)."""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal

import mujoco  # noqa: F401  (the harness imports the plant)
import numpy as np
import pytest
from helpers import free_port, loopback_peer, wait_for, write_profile

from nodes.arm.description import load_arm
from nodes.arm.rotations import exp_so3, quat_xyzw_from_matrix
from nodes.bench import valves
from nodes.bench.harness import Harness, HarnessParams
from nodes.sim.params import SimParams
from schemas import BusStatus, Codec, PressureCommand
from schemas.keys import key

RATE_HZ = 120.0


@pytest.fixture(scope="module")
def arm():
    return load_arm()


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    valves.add_arguments(p)
    return p.parse_args(list(argv))


def _still_frames(arm, n: int, seed: int = 0, noise_m: float = 2e-4, noise_rad: float = 1e-3):
    """n frames of the arm at q = 0 with Gaussian position and body-frame rotation noise."""
    rng = np.random.default_rng(seed)
    nb = len(arm.mocap_bodies)
    pivots = np.array([b.pivot_m for b in arm.mocap_bodies])
    p = pivots[None] + rng.normal(0.0, noise_m, (n, nb, 3))
    r = exp_so3(rng.normal(0.0, noise_rad, (n * nb, 3)))
    q = quat_xyzw_from_matrix(r).reshape(n, nb, 4)
    return p, q, np.ones((n, nb), dtype=bool)


def test_white_noise_reads_its_level_in_every_band_and_a_tone_only_in_its_own():
    rng = np.random.default_rng(1)
    sigma = 2e-4
    x = rng.normal(0.0, sigma, (int(60 * RATE_HZ), 3))
    feats, lines = valves.spectrum_features(x, RATE_HZ)
    assert feats.shape == lines.shape == (len(valves.BINS_HZ) - 1,) and np.all(lines >= 1)
    # one-sided PSD of white noise: 2 sigma^2 / fs per axis, three axes
    assert np.allclose(feats, np.log(6 * sigma**2 / RATE_HZ), atol=0.35), feats
    t = np.arange(x.shape[0]) / RATE_HZ
    tone = x.copy()
    tone[:, 0] += 1e-3 * np.sin(2 * np.pi * 2.0 * t)
    lift = valves.spectrum_features(tone, RATE_HZ)[0] - feats
    k = int(np.searchsorted(valves.BINS_HZ, 2.0)) - 1
    assert lift[k] > 3.0 and np.all(np.delete(lift, k) < 1.0), lift


def test_motive_noise_is_read_off_a_still_body(arm):
    p, q, _ = _still_frames(arm, 3000, noise_m=3e-4, noise_rad=2e-3)
    pos, rot = valves.motive_noise(p[:, 0], q[:, 0])
    assert pos == pytest.approx(3e-4, rel=0.05) and rot == pytest.approx(2e-3, rel=0.05)


def test_a_capture_it_cannot_fit_is_refused_saying_why(arm):
    n = int(12 * RATE_HZ)
    p, q, tr = _still_frames(arm, n)
    cap = valves.capture_from_frames(arm, p, q, tr, RATE_HZ)
    assert cap.p_tip_m.shape == (n, 3) and np.allclose(cap.tool_p_m.mean(0), arm.tool_point_m, atol=1e-3)
    tip, base = valves.tip_and_base(arm)
    tip_id = arm.mocap_bodies[tip].id
    with pytest.raises(valves.HoldError, match="need at least 10 s"):
        valves.capture_from_frames(arm, p[: int(5 * RATE_HZ)], q[: int(5 * RATE_HZ)], tr[: int(5 * RATE_HZ)],
                                   RATE_HZ)
    lost = tr.copy()
    lost[100:103, tip] = False
    with pytest.raises(valves.HoldError, match=f"body {tip_id} is untracked or not finite in 3 of"):
        valves.capture_from_frames(arm, p, q, lost, RATE_HZ)
    nan = p.copy()
    nan[7, base, 1] = np.nan
    with pytest.raises(valves.HoldError, match="not finite in 1 of"):
        valves.capture_from_frames(arm, nan, q, tr, RATE_HZ)
    moved = p.copy()
    moved[:, :, 0] += np.linspace(0.0, 0.006, n)[:, None]          # 6 mm over the capture
    with pytest.raises(valves.HoldError, match=r"the tip moved 6\.0 mm"):
        valves.capture_from_frames(arm, moved, q, tr, RATE_HZ)
    with pytest.raises(valves.HoldError, match="--seconds 5"):
        valves.run(_args("--seconds", "5", "--quiet"))


def test_a_calibration_the_profile_names_but_is_missing_is_refused_naming_the_key(arm, tmp_path):
    from nodes.errors import ConfigError
    from nodes.profile import load_profile

    path, _ = write_profile(tmp_path, '[nodes.estimator]\n[nodes.estimator.params]\n'
                                      'calibration = "no-such-calibration.toml"\n')
    with pytest.raises(ConfigError, match=r"nodes\.estimator\.params\.calibration.*"
                                          r"no-such-calibration\.toml does not exist"):
        valves.capture_profile(load_profile(path), "estimator", arm, 12.0, 1.0, lambda s: None)


def test_the_fit_names_the_band_a_harness_hold_ran_with(arm):
    sim = dataclasses.replace(SimParams(), deadband_kpa=1.0)
    h = Harness(arm, sim=sim, hp=HarnessParams(seed=7), p_antg_kpa=110.0)
    home = np.asarray(arm.tool_point_m, dtype=float)
    h.run(0.5)
    h.hold_until_within(home, 0.003, 8.0)
    h.run(valves.SETTLE_S, target=lambda t: home)
    frames: list[tuple] = []
    h.on_frame = lambda p, q, tr: frames.append((p.copy(), q.copy(), tr.copy()))
    h.run(12.0, target=lambda t: home)
    p, q, tr = (np.array(x) for x in zip(*frames, strict=True))
    cap = valves.capture_from_frames(arm, p, q, tr, RATE_HZ)
    out = valves.fit_capture(arm, cap, _args("--bands", "0.5", "1", "2", "--leak-factors", "1",
                                             "--seeds", "1"), 110.0)
    assert out["motive_noise_m"] == pytest.approx(2e-4, rel=0.1)
    assert [c["band_kpa"] for c in out["candidates"]][0] == 1.0, out["candidates"]
    assert out["fit"]["leak_kg_s_pa"] == pytest.approx(SimParams().leak_kg_s_pa)
    # under the controller a 0.5 kPa system read 1 kPa too (docs/simulator.md): not taken as read
    assert not out["fit"]["resolved"]


def test_the_open_loop_stream_is_a_source_the_lease_can_watch_and_checks_the_bridge_took_it(arm):
    port = free_port()
    a = loopback_peer(listen=f"tcp/127.0.0.1:{port}")
    b = loopback_peer(connect=f"tcp/127.0.0.1:{port}")
    codec = Codec(arm.dims)
    got: list = []
    sub = b.declare_subscriber(key("t", PressureCommand),
                               lambda smp: got.append((smp.payload.to_bytes(), smp.source_info)))
    status_pub = b.declare_publisher(key("t", BusStatus))
    p = valves.open_loop_pressures_kpa(arm, 110.0)
    assert p.shape == (arm.n_actuators,) and np.all(p == 110.0)
    try:
        with valves.PressureStream(a, codec, "t", p) as stream:
            with pytest.raises(valves.HoldError, match="no bus/status from the bridge"):
                stream.wait_taken(0.3)
            wait_for(lambda: len(got) >= 3, 5.0, "the stream's commands")
            raw, si = got[-1]
            assert np.array_equal(codec.decode(PressureCommand, raw).p_kpa, p)
            zid = str(a.zid())
            assert si is not None and str(si.source_id.zid) == zid
            tokens = [str(r.ok.key_expr) for r in b.liveliness().get(f"umarm/t/alive/valves/{zid}",
                                                                    timeout=2.0) if r.ok is not None]
            assert tokens == [f"umarm/t/alive/valves/{zid}"]

            def status(mode: str, sent: np.ndarray) -> None:
                status_pub.put(codec.encode(BusStatus(
                    link="up", mode=mode, bytes_per_s=0.0, utilisation=0.0, age_max_ms=0.0,
                    age_p99_ms=0.0, age_ms=np.zeros(arm.n_actuators), p_sent_kpa=sent, lines_sent=0,
                    lines_dropped=0, estop=False, lease_holder="controller@1a2b3c4d", lease_refused=7)))
            status("hold", p)
            with pytest.raises(valves.HoldError, match="bridge mode hold, lease held by controller@1a2b3c4d, "
                                                       "7 commands refused"):
                stream.wait_taken(0.3)
            status("run", p + 1.0)                   # running, but not on our setpoints
            with pytest.raises(valves.HoldError, match="bridge mode run"):
                stream.wait_taken(0.3)
            status("run", p + 0.2)
            stream.wait_taken(2.0)
    finally:
        sub.undeclare()
        b.close()
        a.close()


@pytest.mark.slow
def test_an_open_loop_hold_of_a_simulated_system_is_fitted_to_the_band_it_ran_with():
    # 0.5 kPa: the band a hold under the controller does not resolve
    out = valves.run(_args("--loop", "open", "--truth-bands", "0.5", "--bands", "0.25", "0.5", "1",
                           "--leak-factors", "1", "--seeds", "1", "--seconds", "12", "--quiet"))
    assert out["mode"] == "stack" and out["loop"] == "open"
    (hold,) = out["holds"]
    assert hold["truth_band_kpa"] == 0.5 and hold["frames"] == int(12 * RATE_HZ)
    assert hold["rate_hz"] == pytest.approx(120.0, rel=0.02)
    assert hold["fit"]["band_kpa"] == 0.5, hold["candidates"]
    assert hold["fit"]["resolved"]


@pytest.mark.slow
def test_the_lab_way_refuses_while_a_controller_runs_and_fits_once_it_is_gone():
    """``--profile``: the lab's path (its profile's Motive, router and bridge), here a simulated
    system's, first with a controller that would fight the stream, then without."""
    from nodes.bench.simstack import SimStack

    nodes = ["sim", "estimator", "controller", "bridge"]
    overrides = {"nodes": {"sim": {"params": {"plant": {"deadband_kpa": 1.0}}},
                           "controller": {"restart": False}}}

    def controller_alive() -> bool:
        replies = s.session.liveliness().get(f"umarm/{s.robot}/alive/controller", timeout=1.0)
        return any(r.ok is not None for r in replies)

    with SimStack(overrides, robot="valveslab", only=nodes) as s:
        s.wait_nodes(nodes, 40)
        with pytest.raises(valves.HoldError, match="the controller node controller is running"):
            valves.run(_args("--profile", str(s.profile_path), "--loop", "open", "--quiet"))
        os.kill(s.launcher.pid_of("controller"), signal.SIGTERM)
        wait_for(lambda: not controller_alive(), 20, "the controller's token to go")
        out = valves.run(_args("--profile", str(s.profile_path), "--loop", "open", "--seconds", "10",
                               "--bands", "0.5", "1", "2", "--leak-factors", "1", "--seeds", "1", "--quiet"))
    assert out["mode"] == "profile" and out["loop"] == "open"
    (hold,) = out["holds"]
    assert hold["truth_band_kpa"] is None and hold["fit"]["band_kpa"] == 1.0, hold["candidates"]

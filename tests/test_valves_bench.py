"""``umarm bench valves`` (nodes/bench/valves.py): the spectrum and noise it measures, the captures it
refuses, and that the fit names the band a hold ran with -- on the harness, and through the real
process chain (Motive emulator over loopback UDP, estimator, controller, bridge, bus pty)."""

from __future__ import annotations

import argparse
import dataclasses

import mujoco  # noqa: F401  (the harness imports the plant)
import numpy as np
import pytest

from nodes.arm.description import load_arm
from nodes.arm.rotations import exp_so3, quat_xyzw_from_matrix
from nodes.bench import valves
from nodes.bench.harness import Harness, HarnessParams
from nodes.sim.params import SimParams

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
                                             "--seeds", "1"))
    assert out["motive_noise_m"] == pytest.approx(2e-4, rel=0.1)
    assert [c["band_kpa"] for c in out["candidates"]][0] == 1.0, out["candidates"]
    assert out["fit"]["leak_kg_s_pa"] == pytest.approx(SimParams().leak_kg_s_pa)


@pytest.mark.slow
def test_a_simulated_system_held_still_is_fitted_to_the_band_it_ran_with():
    out = valves.run(_args("--truth-bands", "1", "--bands", "0.5", "1", "2", "--leak-factors", "1",
                           "--seeds", "1", "--seconds", "12", "--quiet"))
    assert out["mode"] == "stack"
    (hold,) = out["holds"]
    assert hold["truth_band_kpa"] == 1.0 and hold["frames"] == int(12 * RATE_HZ)
    assert hold["rate_hz"] == pytest.approx(120.0, rel=0.02)
    assert hold["fit"]["band_kpa"] == 1.0, hold["candidates"]

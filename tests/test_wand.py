"""Wand follow on the running system: the emulated Motive streams the hand-held wand along a
circle, the estimator puts it in the base frame at the mocap rate, a follow_wand step follows it,
and stops the tool where it is when the simulator hides the wand."""

from __future__ import annotations

import mujoco  # noqa: F401  (the simulator's plant, imported before the stack forks)
import pytest

from nodes.bench.wand import follow_once


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_the_tool_follows_the_wand_and_stops_when_it_is_lost():
    r = follow_once("circle", follow_s=6.0, hold_s=2.5, robot="wandt")
    f, same, lost = r["follow"], r["same_frame"], r["lost"]
    assert r["mission_state"] == "done", r
    assert f["ended"] == "lost" and f["lost_at_s"] == pytest.approx(6.1, abs=1.0), f
    assert r["wand_rate_hz"] > 90.0 and f["wand_rate_hz"] > 90.0, r   # the mocap rate, 120 Hz (not 30)
    # 63 mm/s along an 80 mm circle: a few mm behind, tens of ms late
    assert f["mean_mm"] < 10.0 and 0.0 < f["lag_ms"] < 200.0 and f["rms_at_lag_mm"] < f["rms_mm"], f
    # the step's own figure is what a subscriber sees pairing the wand and the tool by frame, over
    # the same window (a window a second off read 5.5 against 7.0 mm once: the error varies round
    # the circle)
    assert same["frames"] > 200 and same["mean_mm"] == pytest.approx(f["mean_mm"], abs=0.5), r
    # wand lost: the tool stops (it moved ~60 mm in the 1.5 s before)
    assert lost["moved_before_mm"] > 40.0 and lost["moved_after_mm"] < 15.0, lost

"""The in-process harness (nodes/bench/harness.py) runs the real engines on simulated time: a
smoke test that it closes the loop -- the arm, holding still, then moved 40 mm by IK, ends near
its target -- so tuning results obtained with it are of a working chain."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.bench.harness import Harness, HarnessParams
from nodes.controller.engine import ControllerParams


def test_the_harness_closes_the_loop_on_simulated_time(arm):
    h = Harness(arm, hp=HarnessParams(seed=3), p_antg_kpa=110.0)
    rest = h.run(1.0)                                   # settle at rest
    p0 = np.asarray(rest.p_true[-1])
    target = p0 + np.array([0.04, 0.0, 0.0])
    rec = h.run(4.0, target=lambda t: target)
    err = np.linalg.norm(np.asarray(rec.p_true[-50:]) - target, axis=1)
    moved = np.linalg.norm(np.asarray(rec.p_true[-1]) - p0)
    assert moved > 0.03, f"the tool moved only {moved * 1e3:.1f} mm"
    assert err.mean() < 0.005, f"mean error at the end {err.mean() * 1e3:.2f} mm"
    # the measurement follows the truth (the estimator in the loop, not the plant's own state)
    gap = np.linalg.norm(np.asarray(rec.p_meas[-50:]) - np.asarray(rec.p_true[-50:]), axis=1)
    assert 0 < gap.mean() < 0.003


@pytest.mark.parametrize("period_s, per_s", [(0.0, 120), (0.025, 40)])
def test_the_harness_computes_the_feedforward_at_the_nodes_cadence(arm, period_s, per_s):
    # the node recomputes it once per feedforward_period_s and holds it between (25 ms: every
    # third 120 Hz frame); a harness that ignored the period would model another controller
    h = Harness(arm, ctl=ControllerParams(feedforward_period_s=period_s), hp=HarnessParams(seed=3),
                p_antg_kpa=110.0)
    postures: list = []
    ff = h.ff
    h.ff = lambda q, p_antg: postures.append(np.array(q)) or ff(q, p_antg)
    h.run(0.5)
    n0 = len(postures)
    h.run(1.0)
    assert len(postures) - n0 == pytest.approx(per_s, abs=1)

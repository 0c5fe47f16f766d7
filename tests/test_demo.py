"""`umarm demo --headless --duration 20 --save demo.rrd`: the main job records what it did.

The demo runs as the user runs it (a subprocess of the CLI), on a profile like the shipped sim
profile but on free ports. The test's own Zenoh session listens to the same traffic from before
the router exists (a peer keeps retrying), and the recording, read back with rerun's own
reader, must hold the arm, pressure and tank entities with exactly the rows the viewer's
decimation rule gives for the samples that arrived while it recorded.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from collections import defaultdict

import numpy as np
import pytest
from helpers import REPO

from nodes.bench.simstack import SimStack
from schemas import Codec, JointState, PressureCommand, SchemaError, SimTruth, TankState
from schemas.keys import key

REPO_RATE_HZ = 30.0      # the viewer's decimation rate (VizParams.scene.rate_hz default)


def _entity_times(path) -> dict[str, np.ndarray]:
    """t_meas [ns] of every non-static row, per entity."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = defaultdict(list)
    for ch in RrdReader(path).stream().to_chunks():
        if ch.is_static:
            continue
        rb = ch.to_record_batch()
        if "t_meas" not in rb.schema.names:
            continue
        col = rb.column(rb.schema.names.index("t_meas"))
        out[ch.entity_path.lstrip("/")] += [int(v.value) for v in col]
    return {k: np.array(v, dtype=np.int64) for k, v in out.items()}


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_demo_headless_records_the_arm_pressures_and_tank(tmp_path):
    import zenoh

    stack = SimStack(robot="demo")           # writes the profile; the demo itself starts it
    rrd = tmp_path / "demo.rrd"
    codec = Codec(stack.arm.dims)
    seen: dict[type, list[int]] = defaultdict(list)
    session = zenoh.open(stack.profile.zenoh_config("local", role="peer"))   # retries until up

    def listen(cls):
        def cb(s):
            try:
                seen[cls].append(codec.decode(cls, s.payload.to_bytes()).t_meas_ns)
            except SchemaError:
                pass
        return session.declare_subscriber(key("demo", cls), cb)

    subs = [listen(c) for c in (JointState, PressureCommand, SimTruth, TankState)]
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "nodes.cli", "demo", "--headless", "--duration", "20",
             "--save", str(rrd), "--profile", str(stack.profile_path)],
            capture_output=True, text=True, timeout=200)
    finally:
        for s in subs:
            s.undeclare()
        session.close()
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "recording saved to" in proc.stdout
    assert "step 1 set_stiffness done" in proc.stdout, "the mission ran"
    m = re.search(r"step 2 move_to done: final ([0-9.]+) mm", proc.stdout)
    assert m and float(m.group(1)) < 10.0, proc.stdout[-3000:]
    assert rrd.exists() and rrd.stat().st_size > 100_000

    times = _entity_times(rrd)
    slot = round(1e9 / REPO_RATE_HZ)
    checks = {
        "world/base/arm/actuators": (JointState, True),    # the skeleton, from state/joints
        "pressures/cmd/a00": (PressureCommand, True),      # commanded pressures
        "world/base/truth/actuators": (SimTruth, True),    # the simulator's skeleton
        "supply/truth/tank_kpa": (SimTruth, True),         # tank pressure, decimated like the rest
    }
    if seen[TankState]:
        checks["supply/tank_kpa"] = (TankState, False)     # the bridge's tank sensor
    for entity, (cls, decimated) in checks.items():
        assert entity in times, f"{entity} missing; entities: {sorted(times)[:40]}"
        t_rec = times[entity]
        lo, hi = t_rec.min(), t_rec.max()
        mine = np.array([t for t in seen[cls] if lo <= t <= hi], dtype=np.int64)
        expected = len(set((mine // slot).tolist())) if decimated else len(mine)
        print(f"{entity}: {len(t_rec)} rows, expected {expected}")
        assert expected > (50 if decimated else 10)
        # two independent subscribers of one stream: allow a sample or two lost at either end
        assert abs(len(t_rec) - expected) <= max(2, 0.01 * expected), entity
    time.sleep(0.1)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_demo_names_a_viewer_that_dies_at_start_and_exits_non_zero(tmp_path):
    """The viewer node dies at start (as when a rerun release changed an API): the demo must
    say which node, show its error, exit non-zero, and never claim a recording was saved."""
    stack = SimStack(robot="demobad", overrides={"nodes": {"viz": {"module": "tests.fakes.broken_viewer"}}})
    rrd = tmp_path / "demo.rrd"
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "nodes.cli", "demo", "--headless", "--duration", "90",
         "--save", str(rrd), "--profile", str(stack.profile_path)],
        capture_output=True, text=True, timeout=150, cwd=REPO)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0, out[-3000:]
    assert "FAILED: node viz is FATAL" in out, out[-3000:]
    assert "unexpected keyword argument 'play_state'" in out      # its own last lines
    assert "recording saved" not in out
    assert not rrd.exists()
    assert time.monotonic() - t0 < 60, "the demo gave up on the viewer, not on its duration"

"""Live parameters: ``umarm param`` against a running controller and IK (the simulated stack):
a gain change lands in the loop (the next control/status carries it), a bad value is refused
with the profile's own error and changes nothing, a key the loop cannot change is refused,
``save`` writes what was set into the profile; and, offline, ``save`` keeps a profile's comments."""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from nodes.param_cli import save_changes

REPO = Path(__file__).resolve().parents[1]


def test_save_keeps_the_profiles_comments(tmp_path):
    import tomllib

    f = tmp_path / "sim.toml"
    shutil.copy(REPO / "deploy" / "profiles" / "sim.toml", f)
    before = f.read_text()
    comments = [ln for ln in before.splitlines() if ln.strip().startswith("#")]
    save_changes(f, "controller", {"gain": 0.5, "k_p": [1.0] * 12})
    save_changes(f, "ik", {"solver.damping_gain": 1.5})
    after = f.read_text()
    assert [ln for ln in after.splitlines() if ln.strip().startswith("#")] == comments
    doc = tomllib.loads(after)
    assert doc["nodes"]["controller"]["params"]["gain"] == 0.5
    assert doc["nodes"]["ik"]["params"]["solver"]["damping_gain"] == 1.5
    with pytest.raises(KeyError, match="nope"):
        save_changes(f, "nope", {"x": 1})


@pytest.mark.slow
def test_param_set_reaches_the_running_loop_and_bad_values_change_nothing():
    from nodes.bench.simstack import SimStack
    from schemas import ControllerStatus

    stack = SimStack(robot="params", only=["sim", "bridge", "estimator", "controller", "ik"])
    lock = threading.Lock()
    status: list[tuple[float, float]] = []        # (arrival, gain)

    def on_status(m: ControllerStatus) -> None:
        with lock:
            status.append((time.monotonic(), m.gain))

    cli = [sys.executable, "-m", "nodes.cli", "param"]

    def param(*a: str) -> subprocess.CompletedProcess:
        return subprocess.run([*cli, *a, "--profile", str(stack.profile_path)], cwd=REPO,
                              capture_output=True, text=True, timeout=60)

    with stack:
        sub = stack.subscribe(ControllerStatus, on_status)
        stack.wait_nodes(["controller", "ik"], 40)
        stack.wait_for(lambda: len(status) > 5, 20, "control/status")
        r = param("list", "controller")
        assert r.returncode == 0 and "gain" in r.stdout and "mapping" in r.stdout, r.stderr
        assert "restart" in next(ln for ln in r.stdout.splitlines() if ln.startswith("mapping"))
        r = param("set", "controller", "gain", "0.5")
        t_set = time.monotonic()
        assert r.returncode == 0 and "1.0 -> 0.5" in r.stdout, r.stderr
        time.sleep(0.3)
        with lock:
            after = [g for t, g in status if t > t_set]
        assert after and all(g == 0.5 for g in after), after

        r = param("set", "controller", "gain", "-1")
        assert r.returncode == 2
        assert "nodes.controller.params.gain" in r.stderr and "must be > 0" in r.stderr, r.stderr
        r = param("set", "controller", "k_p", "[1, 2, 3]")
        assert r.returncode == 2 and "k_p has 3 values" in r.stderr, r.stderr
        r = param("set", "controller", "mapping", "lab")
        assert r.returncode == 2 and "restart the node" in r.stderr
        r = param("set", "controller", "nope", "1")
        assert r.returncode == 2 and "no parameter 'nope'" in r.stderr
        t_bad = time.monotonic()
        time.sleep(0.3)
        with lock:
            assert all(g == 0.5 for t, g in status if t > t_bad), "a refused value changed nothing"

        r = param("set", "ik", "solver.damping_gain", "1.0")
        assert r.returncode == 0 and "-> 1.0" in r.stdout, r.stderr
        r = param("set", "ik", "solver.damping_down", "2.0")
        assert r.returncode == 2 and "damping_down" in r.stderr, r.stderr
        r = param("get", "ik", "solver.damping_gain")
        assert r.returncode == 0 and r.stdout.strip() == "1.0"

        # the bridge's safety times, only within the range a running bridge takes
        r = param("set", "bridge", "safety.t_safe_s", "0.5")
        assert r.returncode == 0 and "1.0 -> 0.5" in r.stdout, r.stderr
        r = param("get", "bridge", "safety.t_safe_s")
        assert r.returncode == 0 and r.stdout.strip() == "0.5"
        r = param("set", "bridge", "safety.t_safe_s", "2.0")
        assert r.returncode == 2 and "within [0.1, 1.0] s" in r.stderr, r.stderr
        r = param("set", "bridge", "safety.t_hold_s", "0.5")          # not below t_safe_s
        assert r.returncode == 2 and "must exceed t_hold_s" in r.stderr, r.stderr
        r = param("set", "bridge", "port", "pty:///tmp/x")
        assert r.returncode == 2 and "restart the node" in r.stderr
        r = param("get", "bridge", "safety.t_hold_s")
        assert r.returncode == 0 and r.stdout.strip() == "0.2", "a refused value changed nothing"

        r = param("save", "controller")
        assert r.returncode == 0 and "wrote gain" in r.stdout, r.stderr
        del sub
    import tomllib

    saved = tomllib.loads(stack.profile_path.read_text())
    assert saved["nodes"]["controller"]["params"]["gain"] == 0.5

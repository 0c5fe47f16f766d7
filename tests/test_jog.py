"""``umarm jog``: its key handling (pure), and (slow) the real thing in a real terminal: tmux
runs it against the simulated stack, send-keys moves the tool 10 mm along +x, space E-stops it,
capture-pane shows what the operator sees."""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from nodes.jog import JogState

REPO = Path(__file__).resolve().parents[1]


def _state() -> JogState:
    n = 12
    return JogState(n, np.full(n, -0.3), np.full(n, 0.3), np.full(n, 110.0), 10.0, 270.0, max_lead_mm=5.0)


def test_keys_move_the_target_and_it_never_runs_far_ahead():
    st = _state()
    tool = np.array([0.0, 0.0, -0.8])
    assert st.key("d", None, None) is None and not st.moved, "no tool position: nothing"
    st.key("d", tool, None)
    assert np.allclose(st.target_m, tool + [0.002, 0, 0]) and st.moved
    st.key("w", tool, None)
    st.key("r", tool, None)
    assert np.allclose(st.target_m, tool + [0.002, 0.002, 0.002])
    for _ in range(5):                                  # the tool does not follow: 5 mm lead at most
        st.key("d", tool, None)
    assert np.linalg.norm(st.target_m - tool) * 1e3 <= 5.0 + 1e-9
    assert "behind the target" in st.message
    st.key("]", tool, None)
    assert st.step_mm == 5.0
    assert st.key("=", tool, None) == "stiffness" and np.allclose(st.p_antg_kpa, 120.0)
    for _ in range(30):
        st.key("=", tool, None)
    assert np.allclose(st.p_antg_kpa, 270.0), "clipped to the window"


def test_joint_mode_clips_to_the_limits_and_space_stops_everything():
    st = _state()
    q = np.zeros(12)
    st.key("m", None, q)
    assert st.mode == "joint"
    st.key("DOWN", None, q)
    assert st.joint == 1
    for _ in range(40):
        st.key("RIGHT", None, q)
    assert st.q_ref[1] == pytest.approx(0.3) and np.all(st.q_ref[[0, 2]] == 0.0)
    assert st.key(" ", None, q) == "estop" and st.stopped
    before = st.q_ref.copy()
    st.key("LEFT", None, q)
    assert np.array_equal(st.q_ref, before) and "E-stopped" in st.message
    assert st.key("q", None, q) == "quit"


@pytest.mark.slow
def test_jog_in_a_real_terminal_moves_the_simulated_arm_and_stops_on_space():
    from nodes.bench.simstack import SimStack
    from schemas import BusStatus, ToolState

    assert shutil.which("tmux"), "tmux is needed for this test (apt install tmux)"
    lock = threading.Lock()
    latest: dict = {}
    ee: list = []

    def keep(name):
        def cb(m) -> None:
            with lock:
                latest[name] = m
                if name == "ee" and m.valid:
                    ee.append((time.monotonic(), np.array(m.p_m)))
        return cb

    def mean_ee(t0: float, t1: float) -> np.ndarray:
        with lock:
            return np.mean([p for t, p in ee if t0 <= t <= t1], axis=0)

    def settle(done, first_s: float, timeout_s: float) -> None:
        """Wait ``first_s``, then until ``done(now)`` or ``timeout_s`` from the call; a timeout
        is no failure here: the measurement after it is what the test judges."""
        t_end = time.monotonic() + timeout_s
        time.sleep(first_s)
        while time.monotonic() < t_end and not done(time.monotonic()):
            time.sleep(0.2)

    session = f"umarmjog{int(time.time() * 1000) % 100000}"
    stack = SimStack(robot="jog", only=["sim", "bridge", "estimator", "controller", "ik"])
    with stack:
        subs = [stack.subscribe(ToolState, keep("ee")), stack.subscribe(BusStatus, keep("bus"))]
        stack.wait_nodes(["sim", "bridge", "estimator", "controller", "ik"], 40)
        stack.wait_for(lambda: latest.get("ee") is not None and latest["ee"].valid, 20, "state/ee")

        def tmux(*a: str) -> str:
            return subprocess.run(["tmux", *a], capture_output=True, text=True, timeout=10).stdout

        cmd = f"{sys.executable} -m nodes.cli jog --profile {stack.profile_path}"
        subprocess.run(["tmux", "new-session", "-d", "-s", session, "-x", "120", "-y", "30", "-c", str(REPO),
                        cmd], check=True, timeout=10)
        try:
            stack.wait_for(lambda: "tool   [mm] +" in tmux("capture-pane", "-p", "-t", session), 20,
                           "the jog screen with the tool's position")
            # from rest: the arm may still be coming to its first hold on a loaded machine (CI
            # once read 4.5 mm sideways on a 7.4 mm jog), so wait, up to 10 s, until two
            # half-second means agree within 1 mm
            settle(lambda t: np.linalg.norm(mean_ee(t - 1.0, t - 0.5) - mean_ee(t - 0.5, t)) < 1e-3,
                   1.0, 10.0)
            t = time.monotonic()
            time.sleep(1.5)
            x0 = mean_ee(t, t + 1.5)                     # the arm hunts by a few mm at rest
            for _ in range(5):                          # 5 x 2 mm along +x
                tmux("send-keys", "-t", session, "d")
                time.sleep(0.3)
            # settled near the 10 mm (within the hunting), up to 8 s: a loaded machine slows
            # the arm's approach, and one measurement taken on its way read 4.7 mm
            settle(lambda t: abs((mean_ee(t - 0.5, t) - x0)[0] * 1e3 - 10.0) < 3.0, 1.5, 8.0)
            time.sleep(1.0)
            t = time.monotonic()
            time.sleep(1.5)
            dx = (mean_ee(t, t + 1.5) - x0) * 1e3
            screen = tmux("capture-pane", "-p", "-t", session)
            print("jog moved [mm]", np.round(dx, 2))
            # each 1.5 s mean carries the arm's hunting at rest (a few mm); 7.7-10.4 mm here,
            # 14.9 once in CI. A jog that did nothing, or went sideways, still fails.
            assert 5.0 <= dx[0] <= 16.0 and np.linalg.norm(dx[1:]) < 0.6 * dx[0], (dx, screen)
            assert "target [mm]" in screen
            tmux("send-keys", "-t", session, "Space")
            stack.wait_for(lambda: latest["bus"].estop, 5, "the bridge's E-stop")
            stack.wait_for(lambda: "E-STOP ENGAGED" in tmux("capture-pane", "-p", "-t", session), 5,
                           "the jog saying the E-stop was confirmed")
            tmux("send-keys", "-t", session, "q")
        finally:
            subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True, timeout=10)
            del subs

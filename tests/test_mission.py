"""Mission files and the runner state machine."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nodes.mission import paths
from nodes.mission.mission import MissionError, load_mission
from nodes.mission.runner import MissionRunner, step_metrics

REPO = Path(__file__).resolve().parent.parent


def write(tmp_path: Path, text: str, name: str = "m.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD = """
name = "t"
[[step]]
kind = "set_stiffness"
p_antg_kpa = 110
[[step]]
kind = "move_to"
offset_m = [0.0, 0.0, 0.01]
tolerance_mm = 1.0
settle_s = 0.2
[[step]]
kind = "trace"
shape = "circle"
center_offset_m = [0.0, 0.0, 0.01]
radius_m = 0.05
speed_mm_s = 50.0
[[step]]
kind = "gripper"
action = "close"
[[step]]
kind = "wait"
duration_s = 0.5
"""


@pytest.mark.parametrize("mutation, step, field", [
    (('kind = "move_to"', 'kind = "fly_to"'), 2, "kind"),
    (("tolerance_mm = 1.0", "tolerance_mm = -1.0"), 2, "tolerance_mm"),
    (("tolerance_mm = 1.0", "tolerance_mm = 1.0\ncolour = 3"), 2, "colour"),
    (("offset_m = [0.0, 0.0, 0.01]", "offset_m = [0.0, 0.01]"), 2, "offset_m"),
    (("offset_m = [0.0, 0.0, 0.01]", "p_m = [0, 0, -0.8]\noffset_m = [0, 0, 0]"), 2, "p_m"),
    (('shape = "circle"', 'shape = "square"'), 3, "shape"),
    (("speed_mm_s = 50.0", "speed_mm_s = 0.0"), 3, "speed_mm_s"),
    (('shape = "circle"', 'shape = "polyline"\ncsv = "nope.csv"'), 3, "csv"),
    (('action = "close"', 'action = "wave"'), 4, "action"),
    (("duration_s = 0.5", "duration_s = nan"), 5, "duration_s"),
    (("p_antg_kpa = 110", "p_antg_kpa = [1, 2, 3]"), 1, "p_antg_kpa"),
])
def test_bad_mission_names_file_step_and_field(tmp_path, mutation, step, field):
    old, new = mutation
    assert old in GOOD
    path = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(MissionError) as ei:
        load_mission(path, n_joints=12)
    e = ei.value
    assert e.file == path and e.step == step and e.field == field, str(e)
    assert f"step[{step}].{field}" in str(e)


def test_empty_mission_is_refused(tmp_path):
    with pytest.raises(MissionError, match="at least one"):
        load_mission(write(tmp_path, 'name = "x"\nstep = []\n'))


def test_shipped_missions_load():
    files = sorted((REPO / "deploy" / "missions").glob("*.toml"))
    for f in files:
        m = load_mission(f, n_joints=12)
        assert m.steps


def _run(runner: MissionRunner, lag: float = 0.0, dt: float = 1 / 120, t_max: float = 60.0):
    """Drive the runner with a tool that follows the target with a first-order lag."""
    t = 0.0
    p = runner.home_m.copy()
    outs = []
    while not runner.finished and t < t_max:
        out = runner.tick(t)
        outs.append(out)
        if out.tool_target_m is not None:
            alpha = 1.0 if lag == 0 else dt / (lag + dt)
            p = p + alpha * (out.tool_target_m - p)
        runner.observe(t, p)
        t += dt
    return outs, t


def test_runner_goes_through_every_step_and_reports(tmp_path):
    m = load_mission(write(tmp_path, GOOD), n_joints=12)
    r = MissionRunner(m, n_joints=12, gripper_close_deg=125.0)
    home = np.array([0.0, 0.0, -0.83])
    first = r.start(0.0, home)
    assert first.stiffness_kpa is not None and np.all(first.stiffness_kpa == 110.0)
    outs, t = _run(r, lag=0.05)
    assert r.state == "done", r.message
    kinds = [x["kind"] for x in r.public_results()]
    assert kinds == ["set_stiffness", "move_to", "trace", "gripper", "wait"]
    trace = r.public_results()[2]
    # a 50 mm/s target and a 50 ms lag: the error is about speed x lag = 2.5 mm
    assert 1.0 < trace["mean_mm"] < 4.0
    assert trace["length_mm"] == pytest.approx(2 * np.pi * 50, rel=1e-3)
    assert any(o.gripper_deg == 125.0 for o in outs)


def test_pause_freezes_mission_time_and_abort_stops(tmp_path):
    m = load_mission(write(tmp_path, GOOD), n_joints=12)
    r = MissionRunner(m, n_joints=12)
    r.start(0.0, np.zeros(3))
    r.tick(1.0)
    r.pause(1.0)
    assert r.mission_time(5.0) == pytest.approx(1.0)
    r.resume(5.0)
    assert r.mission_time(6.0) == pytest.approx(2.0)
    r.abort("E-stop")
    assert r.state == "aborted" and r.finished
    assert r.tick(7.0).tool_target_m is None


def test_step_metrics_settling_and_steady_error():
    t = np.linspace(0, 10, 1001)
    err = 0.25 * np.exp(-t / 0.5) + 0.0005
    m = step_metrics(t, err, 0.25, 0.05, 1.0)
    # 0.25 e^{-t/0.5} + 0.0005 = 0.0125 at t = 0.5 ln(0.25/0.012)
    assert m["settle_s"] == pytest.approx(0.5 * np.log(0.25 / 0.012), abs=0.02)
    assert m["steady_mm"] == pytest.approx(0.5, abs=0.01)
    m = step_metrics(t, np.full_like(t, 0.1), 0.25, 0.05, 1.0)
    assert m["settle_s"] is None


def test_paths_have_the_right_shape():
    c = paths.circle(np.zeros(3), 0.25)
    assert paths.length_m(c) == pytest.approx(2 * np.pi * 0.25, rel=1e-4)
    s = paths.star(np.zeros(3), 0.3, 0.1, samples_per_edge=200)
    assert s.shape == (2001, 3)
    tp = paths.timed(c, 0.05, 100.0)
    step = np.linalg.norm(np.diff(tp, axis=0), axis=1)
    assert step.max() == pytest.approx(0.05 / 100, rel=0.02)
    assert np.allclose(paths.at_time(c, 0.05, 1e9), c[-1])


@pytest.mark.parametrize("body, field, what", [
    ('kind = "pressures"\np_kpa = 300.0\n', "p_kpa", "actuator 0"),
    ('kind = "pressures"\np_kpa = [' + ", ".join(["50.0"] * 23 + ["1.0"]) + "]\n", "p_kpa", "actuator 23"),
    ('kind = "set_stiffness"\np_antg_kpa = 280.0\n', "p_antg_kpa", "joint 0"),
])
def test_pressures_outside_the_window_are_refused_before_anything_moves(tmp_path, body, field, what):
    from nodes.arm.description import load_arm
    from nodes.mission.check import check_window

    arm = load_arm()
    f = tmp_path / "m.toml"
    f.write_text('name = "m"\n[[step]]\nkind = "wait"\nduration_s = 0.1\n[[step]]\n' + body)
    m = load_mission(f, n_joints=arm.n_joints)
    with pytest.raises(MissionError, match=rf"step\[2\]\.{field}.*{what} is outside its window"):
        check_window(m, arm)
    for name in ("inchworm-walk", "wearable-screw", "force-generation"):      # shipped ones pass
        check_window(load_mission(name, n_joints=arm.n_joints), arm)


def _follow(tmp_path, step: str, wand, t_max=30.0, lag=0.08, dt=1 / 120):
    """A follow_wand step on the runner, a tool with a first-order lag, ``wand(t)`` -> the wand
    point [m] or None (not seen)."""
    f = tmp_path / "follow.toml"
    f.write_text('name = "f"\n[[step]]\nkind = "follow_wand"\n' + step)
    r = MissionRunner(load_mission(f, n_joints=12), n_joints=12)
    home = np.array([0.0, 0.0, -0.83])
    r.start(0.0, home)
    t, p, trail = 0.0, home.copy(), []
    while not r.finished and t < t_max:
        w = wand(t)
        if w is not None:
            r.on_wand(t, w, True)
        out = r.tick(t)
        if out.tool_target_m is not None:
            trail.append((p.copy(), out.tool_target_m.copy()))
            p = p + dt / (lag + dt) * (out.tool_target_m - p)
        r.observe(t, p)
        t += dt
    return r, trail, home


def test_follow_wand_reports_the_lag_and_stops_where_the_tool_is_when_the_wand_is_lost(tmp_path):
    c = np.array([0.0, 0.0, -0.78])

    def wand(t):       # a 60 mm circle at 8 s a turn (47 mm/s), hidden from t = 12 s
        return None if t >= 12.0 else c + 0.06 * np.array([np.cos(0.785 * t), np.sin(0.785 * t), 0.0])

    r, trail, home = _follow(tmp_path, "duration_s = 0\noffset_m = [0.0, 0.0, 0.0]\n", wand)
    assert r.state == "done", r.message
    m = r.public_results()[-1]
    assert m["ended"] == "lost" and m["lost_at_s"] == pytest.approx(12.1, abs=0.02)
    assert m["lag_ms"] == pytest.approx(80.0, abs=10.0)     # the tool's 80 ms first-order lag
    assert m["rms_at_lag_mm"] < 1.0 < m["mean_mm"] < 6.0     # 47 mm/s x 80 ms = 3.8 mm
    assert m["wand_rate_hz"] == pytest.approx(120.0, rel=0.01)
    # lost: the last target is where the tool was (the next step's), the one before the wand's
    (p_lost, target), (_, target_before) = trail[-1], trail[-2]
    assert np.linalg.norm(target - p_lost) < 1e-9 and np.linalg.norm(target_before - p_lost) > 5e-4


def test_follow_wand_keeps_to_its_ball_and_speed_and_fails_without_a_wand(tmp_path):
    far = np.array([0.5, 0.0, -0.83])                       # 500 mm from home, a jump
    r, trail, home = _follow(tmp_path, "duration_s = 3\nradius_mm = 100\nmax_speed_mm_s = 100\n",
                             lambda t: far)
    assert r.state == "done"
    pts = np.array([x for _, x in trail])
    assert np.linalg.norm(pts - home, axis=1).max() <= 0.1 + 1e-9
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert steps.max() <= 0.1 / 120 + 1e-9                   # 100 mm/s at 120 Hz
    m = r.public_results()[-1]
    assert m["clamped_frac"] > 0.9 and m["ended"] == "duration"
    r, _, _ = _follow(tmp_path, "acquire_s = 1.0\n", lambda t: None)
    assert r.state == "failed" and "no wand" in r.message
    r, _, _ = _follow(tmp_path, 'on_lost = "fail"\n', lambda t: None if t > 2 else home + 0.01)
    assert r.state == "failed" and "lost" in r.message

"""The inchworm: the rig file's checks, the gait generator, the spikes' direction-dependent
friction (a leg dragged both ways), and the body on its legs walking and turning."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import mujoco  # noqa: F401  (its import probes the GL library in a subprocess: at collection)
import numpy as np
import pytest

from nodes.arm.inchworm import InchwormRig, load_inchworm
from nodes.errors import ConfigError
from nodes.inchworm.gait import Gait, bend_matrix

REPO = Path(__file__).resolve().parent.parent
RIG = REPO / "deploy" / "arms" / "inchworm.toml"


@pytest.fixture(scope="module")
def rig():
    return load_inchworm(RIG)


def _rig_with(tmp_path: Path, text: str, drop: str | None = None) -> Path:
    src = RIG.read_text()
    if drop is not None:
        assert drop in src
        src = src.replace(drop, "")
    p = tmp_path / "inchworm.toml"
    arm = (REPO / "deploy" / "arms" / "umarm.toml").as_posix()
    p.write_text(src.replace('arm = "umarm.toml"', f'arm = "{arm}"') + text)
    return p


@pytest.mark.parametrize("extra, drop, key", [
    ("", "mu_backward = 1.2", None),                          # a default is fine
    ("[[leg]]\npiece = 7\n", None, "leg[4].piece"),
    ("[[leg]]\npiece = 1\n", None, "leg[4].piece"),
    ('[gait.bad]\n[[gait.bad.keyframes]]\nat = 0.0\npitch_u = [0.1, 0.2]\n'
     '[[gait.bad.keyframes]]\nat = 0.5\n', None, "gait.bad.keyframes[0].pitch_u"),
    ('[gait.bad]\n[[gait.bad.keyframes]]\nat = 0.0\n[[gait.bad.keyframes]]\nat = 0.5\n'
     'pitch_u = [0, 0, 1.5, 0, 0, 0]\n', None, "gait.bad.keyframes[1].pitch_u[2]"),
    ('[gait.bad]\n[[gait.bad.keyframes]]\nat = 0.5\n[[gait.bad.keyframes]]\nat = 0.2\n', None,
     "gait.bad.keyframes"),
    ('[gait.bad]\n[[gait.bad.keyframes]]\nat = 0.0\n[[gait.bad.keyframes]]\nat = 0.5\n'
     'p_antg_kpa = [110, 110, 400]\n', None, "gait.bad.keyframes[1].p_antg_kpa[2]"),
])
def test_the_rig_file_is_checked_with_errors_naming_file_and_key(tmp_path, extra, drop, key):
    path = _rig_with(tmp_path, "\n" + extra, drop)
    if key is None:
        assert load_inchworm(path).spec.ground.mu_backward > 0
        return
    with pytest.raises(ConfigError) as e:
        load_inchworm(path)
    assert str(path) in str(e.value) and key in str(e.value)


def test_a_spike_that_grips_less_backward_than_forward_is_refused(tmp_path):
    path = _rig_with(tmp_path, "", None)
    path.write_text(path.read_text().replace("mu_backward = 1.2", "mu_backward = 0.1"))
    with pytest.raises(ConfigError, match="ground.mu_backward"):
        load_inchworm(path)


def test_a_pitch_bend_drives_only_the_hinges_across_the_spine(rig):
    B = bend_matrix(rig.arm)
    # top U-joints: hinge a about base x (the yaw axis on the floor), b about y (pitch)
    assert np.allclose(B[0], [0.0, 1.0]) and np.allclose(B[1], [-1.0, 0.0])
    # bottom U-joints (diagonal axes) share both at 1/sqrt(2)
    assert np.allclose(np.abs(B[2]), [math.sqrt(0.5)] * 2)
    assert np.allclose(np.linalg.norm(B, axis=1), 1.0)


def test_the_gait_interpolates_between_keyframes_and_stays_in_the_window(rig):
    g = Gait(rig.arm, rig.gait("crawl"), 2.0)
    u0, _ = g.outputs(0.0)
    u_peak, _ = g.outputs(0.66)                # keyframe at 0.33 of a 2 s cycle
    u_half, _ = g.outputs(0.33)
    assert np.allclose(u0, 0.0) and np.abs(u_peak).max() > 0.3
    assert np.allclose(u_half, 0.5 * u_peak)
    assert np.allclose(g.outputs(2.66)[0], u_peak)         # cyclic
    a = rig.arm.spec.actuation
    for t in np.linspace(0, 2, 41):
        sp = g.setpoints_kpa(float(t))
        assert sp.shape == (rig.arm.n_actuators,)
        assert np.all(sp >= a.p_min_kpa - 1e-9) and np.all(sp <= a.p_max_kpa + 1e-9)
    mirrored = Gait(rig.arm, rig.gait("turn"), 2.0, mirror=True)
    straight = Gait(rig.arm, rig.gait("turn"), 2.0)
    B = bend_matrix(rig.arm)
    t = 0.66 * 2.0                             # the turn's yaw keyframe
    # mirroring negates the yaw share of every hinge and keeps the pitch share
    proj_m = mirrored.outputs(t)[0] * B[:, 1]
    proj_s = straight.outputs(t)[0] * B[:, 1]
    assert np.any(np.abs(proj_s) > 0.05)
    assert not np.allclose(proj_m, proj_s)
    with pytest.raises(ValueError):
        Gait(rig.arm, rig.gait("forward"), 0.0)


def test_a_spike_dragged_backward_grips_harder_by_the_ratio_chosen(rig):
    from nodes.sim.inchworm import drag_test

    # MuJoCo's soft friction reaches the cone at ~20 mm/s of slip (slower, it is less: the
    # bench reports 5 mm/s too)
    r = drag_test(rig, load_n=5.0, speed_m_s=0.02)
    g = rig.spec.ground
    assert r["forward"]["speed_m_s"] == pytest.approx(0.02, rel=0.05)
    assert r["backward"]["speed_m_s"] == pytest.approx(-0.02, rel=0.05)
    assert r["forward"]["mu"] == pytest.approx(g.mu_forward, rel=0.05)
    assert r["backward"]["mu"] == pytest.approx(g.mu_backward, rel=0.05)
    assert r["ratio"] == pytest.approx(g.mu_backward / g.mu_forward, rel=0.08)


def test_the_switch_flips_only_under_a_stiffened_body(rig):
    from nodes.bench.inchworm import press_switch

    stiff = press_switch(rig, stiffened=True)
    relaxed = press_switch(rig, stiffened=False)
    assert stiff["flipped"] and not relaxed["flipped"], (stiff, relaxed)
    assert stiff["force_n"] > relaxed["force_n"]


def test_the_body_rests_on_its_four_tips_at_the_ride_height(rig):
    from nodes.bench.inchworm import _plant, _settle, _Tips
    from nodes.inchworm.gait import Gait

    plant = _plant(rig, trailer=True)
    _settle(plant, Gait(rig.arm, rig.gait("crawl"), 1.7))      # at the arm's co-contraction
    tips = _Tips(plant)
    p = tips.pos()
    assert tips.on_floor(p).all(), p[:, 2]
    base, _ = plant.base_pose_world()
    assert base[2] == pytest.approx(rig.ride_height_m, abs=0.015)
    p2 = (plant.run_for(1.0), tips.pos())[1]
    assert np.abs(p2 - p).max() < 0.002                      # at rest: nothing creeps


def test_the_forward_gait_walks_forward_and_the_turn_gait_turns_both_ways(rig):
    from nodes.bench.inchworm import run_gait

    crawl = run_gait(rig, rig.gait("crawl"), 1.7, 3, trailer=True)
    assert crawl["mm_per_cycle"] > 10.0, crawl
    # the same gait on spikes that grip alike both ways: the direction-dependence is the walk
    g = rig.spec.ground
    iso = InchwormRig(replace(rig.spec, ground=replace(g, mu_backward=g.mu_forward)), rig.arm, rig.path)
    flat = run_gait(iso, rig.gait("crawl"), 1.7, 3, trailer=True)
    assert flat["mm_per_cycle"] < crawl["mm_per_cycle"] - 5.0, flat   # measured 21.0 vs 32.3
    left = run_gait(rig, rig.gait("turn"), 1.7, 3, trailer=True)
    right = run_gait(rig, rig.gait("turn"), 1.7, 3, trailer=True, mirror=True)
    assert left["turn_deg_per_cycle"] > 1.0 and right["turn_deg_per_cycle"] < -1.0, (left, right)


# --- the mission steps: joints, pressures, gait, turn ------------------------------------------

def _runner_for(mission, rig, heading_rad=None):
    from nodes.mission.runner import MissionRunner

    def gaits(name, period_s, mirror):
        return Gait(rig.arm, rig.gait(name), period_s, mirror=mirror)
    r = MissionRunner(mission, n_joints=rig.arm.n_joints, gaits=gaits)
    r.heading_rad = heading_rad
    r.start(0.0, np.zeros(3))
    return r


def test_the_walk_mission_drives_the_controller_step_by_step(rig):
    from nodes.mission.mission import load_mission

    m = load_mission(REPO / "deploy" / "missions" / "inchworm-walk.toml", n_joints=12)
    r = _runner_for(m, rig)
    a = rig.arm.spec.actuation
    t, dt, seen = 0.0, 1 / 120, []
    while not r.finished and t < 60.0:
        out = r.tick(t)
        seen.append((t, r.status(t)["step_kind"], out.drive, out.drive_q_rad, out.drive_p_kpa))
        t += dt
    assert r.state == "done"
    kinds = [k for _, k, *_ in seen]
    gait = [(tt, p) for tt, k, d, _, p in seen if k == "gait"]
    assert all(d == "pressures" for _, k, d, _, _ in seen if k in ("gait", "turn"))
    assert gait[-1][0] - gait[0][0] == pytest.approx(4 * 1.7, abs=0.02)
    ps = np.array([p for _, p in gait])
    assert np.all(ps >= a.p_min_kpa - 1e-9) and np.all(ps <= a.p_max_kpa + 1e-9)
    assert np.ptp(ps, axis=0).max() > 100.0                    # it does move the valves
    assert all(d is None for _, k, d, _, _ in seen if k == "wait")
    joints = [q for _, k, d, q, _ in seen if k == "joints"]
    assert joints and all(np.allclose(q, 0.0) for q in joints)
    # right is left mirrored: the same setpoint stream, the yaw negated
    left = [p for _, k, _, _, p in seen if k == "turn"][:len(gait) // 4]
    g_l, g_r = Gait(rig.arm, rig.gait("turn"), 1.7), Gait(rig.arm, rig.gait("turn"), 1.7, mirror=True)
    assert np.allclose(left[0], g_l.setpoints_kpa(0.0))
    assert not np.allclose(g_l.setpoints_kpa(0.66 * 1.7), g_r.setpoints_kpa(0.66 * 1.7))
    assert kinds.index("turn") < len(kinds) - 1
    assert [x["kind"] for x in r.public_results()] == ["wait", "gait", "turn", "turn", "joints"]


def test_pressure_steps_ramp_from_the_step_before(tmp_path, rig):
    from nodes.mission.mission import load_mission

    f = tmp_path / "p.toml"
    f.write_text('name = "p"\n[[step]]\nkind = "pressures"\np_kpa = 50.0\nduration_s = 1.0\n'
                 '[[step]]\nkind = "pressures"\np_kpa = 150.0\nduration_s = 2.0\nramp_s = 1.0\n')
    r = _runner_for(load_mission(f, n_joints=12), rig)
    out = {round(t, 3): r.tick(t) for t in np.arange(0.0, 3.2, 0.05)}
    assert np.allclose(out[0.5].drive_p_kpa, 50.0)
    assert np.allclose(out[1.5].drive_p_kpa, 100.0, atol=3.0)      # half-way up the ramp
    assert np.allclose(out[2.5].drive_p_kpa, 150.0)
    assert out[3.15].drive is None and r.state == "done"


@pytest.mark.parametrize("text, key", [
    ('name = "g"\n[[step]]\nkind = "gait"\ngait = "forward"\n', "gait"),            # no rig
    (f'name = "g"\nrig = "{RIG.as_posix()}"\n[[step]]\nkind = "gait"\ngait = "moonwalk"\n', "gait"),
    ('name = "g"\n[[step]]\nkind = "joints"\nq_rad = [0.0, 0.1]\n', "q_rad"),
    ('name = "g"\n[[step]]\nkind = "pressures"\np_kpa = [10.0, 20.0]\n', "p_kpa"),
    ('name = "g"\n[[step]]\nkind = "turn"\ndirection = "up"\n', "direction"),
    (f'name = "g"\nrig = "{RIG.as_posix()}"\n[[step]]\nkind = "press"\nlever_xy_m = [0.3, 0.0]\n'
     'gait = "pogo"\n', "gait"),
    (f'name = "g"\nrig = "{RIG.as_posix()}"\n[[step]]\nkind = "press"\nlever_xy_m = [0.3, 0.0]\n'
     'yaw_u_max = 2.0\n', "yaw_u_max"),
    (f'name = "g"\nrig = "{RIG.as_posix()}"\n[[step]]\nkind = "approach"\ngoal_xy_m = [0.3, 0.0]\n'
     'look_gait = "pogo"\nlook_s = 1.0\n', "look_gait"),
])
def test_bad_drive_steps_are_refused_naming_the_step_and_field(tmp_path, text, key):
    from nodes.mission.mission import MissionError, load_mission

    f = tmp_path / "g.toml"
    f.write_text(text)
    with pytest.raises(MissionError) as e:
        load_mission(f, n_joints=12)
    assert f"step[1].{key}" in str(e.value) and str(f) in str(e.value), str(e.value)


WALK = """name = "walk"
rig = "{rig}"
[[step]]
kind = "wait"
duration_s = 3.0
[[step]]
kind = "gait"
gait = "crawl"
cycles = 3
[[step]]
kind = "joints"
q_rad = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
duration_s = 2.0
"""


@pytest.mark.slow
def test_the_nodes_walk_the_simulated_inchworm_through_a_mission(tmp_path, rig):
    """The real processes: sim (on its legs), bridge on the pty, estimator on the encoders,
    controller, IK, mission -- the gait's setpoints through cmd/drive, the controller and the
    bus; the body's advance from the simulator's truth."""
    import threading
    import time

    from nodes.bench.simstack import SimStack
    from schemas import MissionStatus, SimTruth

    mission = tmp_path / "walk.toml"
    mission.write_text(WALK.format(rig=RIG.as_posix()))
    over = {"nodes": {"sim": {"params": {"rig": RIG.as_posix()}},
                      "controller": {"params": {"mount_rpy_rad": list(rig.mount.rpy_rad)}},
                      "mission": {"params": {"mission": str(mission), "autostart": True,
                                             "start_timeout_s": 60.0}}}}
    stack = SimStack(over, robot="inchworm", source="hall",
                     only=["sim", "bridge", "estimator", "controller", "ik", "mission"])
    lock = threading.Lock()
    truth: list[tuple[float, np.ndarray, np.ndarray]] = []
    steps: list[tuple[float, str, str]] = []

    def on_truth(m: SimTruth) -> None:
        if m.p_base_world_m is not None:
            with lock:
                truth.append((time.monotonic(), np.array(m.p_base_world_m), np.array(m.p_set_kpa)))

    def on_mission(m: MissionStatus) -> None:
        with lock:
            steps.append((time.monotonic(), m.state, m.step_kind))

    with stack:
        subs = [stack.subscribe(SimTruth, on_truth), stack.subscribe(MissionStatus, on_mission)]
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            with lock:
                if any(st in ("done", "failed", "aborted") for _, st, _ in steps):
                    break
            time.sleep(0.2)
        del subs
    with lock:
        final = [st for _, st, _ in steps][-1] if steps else None
        gait_t = [t for t, st, k in steps if k == "gait"]
        rows = list(truth)
    assert final == "done", (final, stack.log_path.read_text()[-3000:])
    assert gait_t, "no gait step seen"
    before = [p for t, p, _ in rows if t <= gait_t[0]]
    after = [p for t, p, _ in rows if t >= gait_t[-1]]
    advance_mm = (after[0][0] - before[-1][0]) * 1000.0
    print(f"\n[inchworm walk] base advanced {advance_mm:.1f} mm in 3 crawl cycles of 1.7 s")
    assert advance_mm > 30.0, advance_mm          # the in-process bench: ~30 mm a cycle
    a = rig.arm.spec.actuation
    p_set = np.array([s for _, _, s in rows])
    assert p_set.min() >= 0.0 and p_set.max() <= a.p_max_kpa + 1e-6


TURN = """name = "turn-lab"
rig = "{rig}"
[[step]]
kind = "wait"
duration_s = 2.0
[[step]]
kind = "turn"
direction = "left"
angle_deg = 6.0
cycles = 6
"""


def _lab_stack(rig, mission: Path, robot: str, sim_params: dict):
    """The inchworm under (emulated) mocap through the real processes: the simulator on its
    legs streaming Motive, the estimator publishing state/base, the mission autostarted."""
    from nodes.bench.simstack import SimStack

    over = {"nodes": {"sim": {"params": sim_params},
                      "estimator": {"params": {"publish_base": True}},
                      "controller": {"params": {"mount_rpy_rad": list(rig.mount.rpy_rad)}},
                      "mission": {"params": {"mission": str(mission), "autostart": True,
                                             "start_timeout_s": 60.0}}}}
    return SimStack(over, robot=robot, only=["sim", "bridge", "estimator", "controller", "ik", "mission"])


@pytest.mark.slow
def test_in_the_lab_mocap_gives_the_heading_and_a_turn_by_an_angle_ends_on_it(tmp_path, rig):
    """The inchworm under motion capture (no IMU): the estimator publishes state/base from the
    base body (source mocap, with the position on the floor), the mission's turn step turns by
    an angle on that heading and stops; the simulator's truth says how far the body turned."""
    import json
    import threading
    import time

    from nodes.arm.rotations import matrix_from_quat_wxyz
    from nodes.mission.node import spine_heading_rad
    from schemas import BaseState, MissionStatus, SimTruth

    mission = tmp_path / "turn.toml"
    mission.write_text(TURN.format(rig=RIG.as_posix()))
    stack = _lab_stack(rig, mission, "wormlab", {"rig": RIG.as_posix()})
    lock = threading.Lock()
    truth: list[tuple[float, np.ndarray, np.ndarray]] = []
    base: list[tuple[float, BaseState]] = []
    steps: list[str] = []
    kinds: list[tuple[float, str]] = []

    def on_truth(m: SimTruth) -> None:
        if m.p_base_world_m is not None:
            with lock:
                truth.append((time.monotonic(), np.array(m.p_base_world_m), np.array(m.q_base_world_wxyz)))

    with stack:
        subs = [stack.subscribe(SimTruth, on_truth),
                stack.subscribe(BaseState, lambda m: base.append((time.monotonic(), m))),
                stack.subscribe(MissionStatus, lambda m: steps.append(m.state)),
                stack.subscribe(MissionStatus, lambda m: kinds.append((time.monotonic(), m.step_kind)))]
        stack.wait_for(lambda: any(st in ("done", "failed", "aborted") for st in steps), 90,
                       "the mission's end")
        time.sleep(0.3)
        del subs
    results = sorted((stack.tmp / "results").glob("turn-lab-*.json"))
    doc = json.loads(results[-1].read_text())
    assert doc["state"] == "done", (doc, stack.log_path.read_text()[-3000:])
    turn = doc["steps"][-1]
    assert turn["kind"] == "turn" and turn["turned_deg"] >= 6.0, turn
    ok = [(t, m) for t, m in base if m.health == "ok"]
    assert ok and all(m.source == "mocap" and m.p_world_m is not None for _, m in ok)
    # the mocap base pose is the truth's: within mm and a degree while the body stands (the
    # wait's last second), a few more while the gait swings it
    with lock:
        rows = list(truth)
    t_true = np.array([r[0] for r in rows])

    def errors(samples):
        """Median position [mm] and heading [deg] differences (medians: a sample matched by
        arrival can be tens of ms off under load, while the gait swings the base)."""
        mm, deg = [], []
        for t_b, m_b in samples:
            _, p_true, q_true = rows[int(np.argmin(np.abs(t_true - t_b)))]
            mm.append(float(np.linalg.norm(m_b.p_world_m - p_true)) * 1e3)
            d = spine_heading_rad(matrix_from_quat_wxyz(m_b.q_world_base_wxyz)) - spine_heading_rad(
                matrix_from_quat_wxyz(q_true))
            deg.append(abs(math.degrees(math.remainder(d, 2 * math.pi))))
        return float(np.median(mm)), float(np.median(deg))

    t_turn = next(t for t, k in kinds if k == "turn")           # the last second of the wait before
    still = errors([(t, m) for t, m in ok if t_turn - 1.0 <= t < t_turn])
    moving = errors([(t, m) for t, m in ok if t >= t_turn][::10])
    print(f"\n[inchworm lab] mocap vs truth (medians) standing {still[0]:.1f} mm {still[1]:.2f} deg, "
          f"walking {moving[0]:.1f} mm {moving[1]:.2f} deg")
    # a frame or axis mix-up would be centimetres and tens of degrees off (standing: 0.4-2 mm and
    # 0.05-0.13 deg alone; 3.5 mm and 1.07 deg once in CI, the body still settling under load)
    assert still[0] < 6.0 and still[1] < 2.0, still
    assert moving[0] < 8.0 and moving[1] < 2.5, moving
    # the turn as the truth saw it over the step itself (the body settles on after it ends)
    t_end = next(t for t, k in kinds if t > t_turn and k != "turn")

    def heading_deg(t: float, which: str) -> float:
        """The truth's or the mocap's heading, the median over the 0.2 s before t [deg]."""
        if which == "truth":
            qs = [q for t_r, _, q in rows if t - 0.2 <= t_r <= t]
        else:
            qs = [m.q_world_base_wxyz for t_b, m in ok if t - 0.2 <= t_b <= t]
        assert qs, (which, t)
        return math.degrees(float(np.median([spine_heading_rad(matrix_from_quat_wxyz(q)) for q in qs])))

    turned_true = heading_deg(t_end, "truth") - heading_deg(t_turn, "truth")
    turned_mocap = heading_deg(t_end, "mocap") - heading_deg(t_turn, "mocap")
    print(f"[inchworm lab] the step: turned {turn['turned_deg']:.1f} deg by its own count, "
          f"{turned_mocap:.1f} by mocap, {turned_true:.1f} true")
    # It turned left. Not "by the angle": the step stops on the instantaneous heading, mid-swing,
    # and the body settles short of it (3.5-3.9 deg true after a 6 deg step in CI, 6.1 here
    # alone; docs/inchworm.md). The mocap heading itself is checked against the truth above.
    assert turned_true >= 1.5, turned_true


def test_a_turn_by_an_angle_ends_on_the_heading_and_fails_without_one(tmp_path, rig):
    from nodes.mission.mission import load_mission

    f = tmp_path / "t.toml"
    f.write_text(f'name = "t"\nrig = "{RIG.as_posix()}"\n[[step]]\nkind = "turn"\ndirection = "right"\n'
                 'angle_deg = 10.0\ncycles = 5\n')
    m = load_mission(f, n_joints=12)
    r = _runner_for(m, rig, heading_rad=0.3)
    t = 0.0
    while not r.finished and t < 20.0:
        r.heading_rad = 0.3 - math.radians(4.0) * t / 1.7       # 4 deg a cycle to the right
        r.tick(t)
        t += 0.01
    assert r.state == "done", r.message
    res = r.public_results()[-1]
    assert res["turned_deg"] == pytest.approx(-10.0, abs=0.1)
    assert t == pytest.approx(10.0 / 4.0 * 1.7, abs=0.05)          # before the 5 cycles' 8.5 s
    r2 = _runner_for(m, rig)                                        # no heading: refused
    r2.tick(0.0)
    assert r2.state == "failed" and "heading" in r2.message
    r3 = _runner_for(m, rig, heading_rad=0.0)                       # too slow: the cycles run out
    t = 0.0
    while not r3.finished and t < 20.0:
        r3.heading_rad = -math.radians(1.0) * t / 1.7
        r3.tick(t)
        t += 0.01
    assert r3.state == "failed" and "of 10.0" in r3.message, r3.message


def test_the_feedforward_on_the_floor_pulls_across_the_spine(rig):
    from nodes.controller.feedforward import GravityFeedforward

    hanging = GravityFeedforward(rig.arm)
    floor = GravityFeedforward(rig.arm, mount_rpy_rad=rig.mount.rpy_rad)
    g = rig.arm.spec.gravity_m_s2
    assert np.allclose(hanging.g_base_fixed, [0.0, 0.0, -g])            # along the hanging spine
    assert np.allclose(floor.g_base_fixed, [-g, 0.0, 0.0], atol=1e-6)   # base +x is up on the floor


def test_the_approach_step_picks_each_cycle_from_where_the_head_is(tmp_path, rig):
    """A scripted body (each gait's stride and turn, as the bench measured them): the approach
    turns towards a goal off to the left, strides, crawls the last part, and ends within its
    tolerances; a body that cannot turn misses it sideways; no floor pose fails at once."""
    from nodes.inchworm.navigate import ApproachParams, approach_move
    from nodes.mission.mission import load_mission

    f = tmp_path / "a.toml"
    f.write_text(f'name = "a"\nrig = "{RIG.as_posix()}"\n[[step]]\nkind = "approach"\n'
                 'goal_xy_m = [0.45, 0.06]\nlateral_tol_mm = 20.0\n')
    m = load_mission(f, n_joints=12)
    stride = {"forward": (0.165, 0.0), "crawl": (0.030, 0.0), "left": (0.080, 4.8), "right": (0.023, -2.1)}

    from nodes.mission.runner import MissionRunner

    def walk(turns: bool):
        def gaits(name, period_s, mirror):
            return Gait(rig.arm, rig.gait(name), period_s, mirror=mirror)

        r = MissionRunner(m, n_joints=rig.arm.n_joints, gaits=gaits)
        body = {"xy": np.zeros(2), "h": 0.0}
        r.head_pose = lambda: (body["xy"].copy(), body["h"])
        r.start(0.0, np.zeros(3))
        t, last_moves = 0.0, 0
        while not r.finished and t < 80.0:
            r.tick(t)
            ex = r._exec
            moves = getattr(ex, "moves", [])
            if len(moves) > last_moves and moves[-1] in stride:     # a cycle chosen: it happens
                last_moves = len(moves)
                d, dh = stride[moves[-1]] if turns or moves[-1] in ("forward", "crawl") else (0.03, 0.0)
                body["h"] += math.radians(dh)
                body["xy"] += d * np.array([math.cos(body["h"]), math.sin(body["h"])])
            t += 0.01
        return r

    r = walk(turns=True)
    res = r.public_results()[-1]
    assert r.state == "done", (r.message, res)
    assert res["moves"][0] == "left" and "forward" in res["moves"] and res["moves"][-1] == "arrived", res
    assert abs(res["along_mm"]) <= 12.0 and abs(res["lateral_mm"]) <= 20.0, res
    r = walk(turns=False)                       # turning does not turn: it misses sideways
    assert r.state == "failed" and "missed" in r.message, r.message
    r2 = _runner_for(m, rig)
    r2.tick(0.0)
    assert r2.state == "failed" and "state/base with a position" in r2.message
    assert approach_move(np.zeros(2), 0.0, np.array([-0.1, 0.0]), ApproachParams()) == "overshot"


def test_the_steered_press_turns_the_first_segment_towards_the_lever_and_holds_without_a_pose(rig):
    """The press's yaw: towards the lever's side, on the first segment's hinges only, no wind-up
    at its limit, held where it is without a head pose; the gait held at its last keyframe."""
    from nodes.inchworm.press import PressParams, SteeredPress, lateral_error_m

    arm = rig.arm
    gait = Gait(arm, rig.gait("press-stiffened"), 5.0)
    p = PressParams(k_p_per_m=8.0, k_i_per_m_s=20.0, aim_s=1.0)
    sp = SteeredPress(arm, gait, p)
    plain = gait.setpoints_kpa(0.0)
    left = sp.update(0.0, 0.02, 0.01)                  # the lever 20 mm to the head's left
    assert sp.yaw_u == pytest.approx(8.0 * 0.02 + 20.0 * 0.02 * 0.01) and sp.yaw_u > 0
    moved = np.flatnonzero(~np.isclose(left, plain))
    steer = {a for j, jt in enumerate(arm.joints) if j // 2 in p.steer_ujoints for a in (jt.act0, jt.act1)}
    assert moved.size and set(moved) <= steer, (moved, steer)   # the first segment's VEMAs only
    # the same as a gait keyframe yawing those U-joints by yaw_u: the gaits' sign (+: the chain
    # ahead turns left)
    from nodes.arm.inchworm import GaitSpec, KeyframeSpec

    k0 = rig.gait("press-stiffened").keyframes[0]
    yaw = [sp.yaw_u if j in p.steer_ujoints else 0.0 for j in range(6)]
    ref = Gait(arm, GaitSpec(keyframes=(KeyframeSpec(at=0.0, yaw_u=tuple(yaw), p_antg_kpa=k0.p_antg_kpa),)),
               5.0)
    assert np.allclose(left, ref.setpoints_kpa(0.0)), (left, ref.setpoints_kpa(0.0))
    # far off: the yaw saturates and the integral stops growing
    for _ in range(500):
        sp.update(0.5, -1.0, 0.01)
    assert sp.yaw_u == -1.0 and abs(sp.integral_m_s) < 0.2, sp.integral_m_s
    # no pose: the yaw holds
    y = sp.yaw_u
    sp.update(0.6, math.nan, 0.01)
    assert sp.yaw_u == y
    # the gait's clock starts after aim_s and stops at its last keyframe (no cycling back down)
    sp0 = SteeredPress(arm, gait, p)
    assert np.allclose(sp0.update(0.9, 0.0, 0.01), plain)
    top = sp0.update(1.0 + 0.9 * 5.0, 0.0, 0.01)
    assert np.allclose(sp0.update(1.0 + 20.0, 0.0, 0.01), top)
    assert lateral_error_m(np.zeros(2), math.pi / 2, np.array([-0.01, 0.3])) == pytest.approx(0.01)
    with pytest.raises(ValueError, match="steer_ujoints"):
        SteeredPress(arm, gait, PressParams(steer_ujoints=(9,)))


PRESS = """name = "p"
rig = "{rig}"
[[step]]
kind = "approach"
goal_xy_m = [0.3, 0.0]
look_gait = "press-stiffened"
look_s = 1.0
[[step]]
kind = "press"
lever_xy_m = [0.3, 0.03]
"""


def test_the_press_step_steers_a_scripted_head_under_the_lever(tmp_path, rig):
    """A scripted head that swings left with the first segment's yaw (60 mm per unit, lagging
    0.2 s): the press step brings it towards a lever 30 mm to its left while the rise runs, its
    setpoints stay in the window; the approach before it holds the stiffened pose for look_s
    before each look; no floor pose fails the press at once."""
    from nodes.mission.mission import load_mission

    f = tmp_path / "p.toml"
    f.write_text(PRESS.format(rig=RIG.as_posix()))
    m = load_mission(f, n_joints=12)
    r = _runner_for(m, rig)
    body = {"xy": np.array([0.0, 0.0]), "yaw": 0.0}
    r.head_pose = lambda: (body["xy"].copy(), 0.0)
    look = Gait(rig.arm, rig.gait("press-stiffened"), 1.0).setpoints_kpa(0.0)
    a = rig.arm.spec.actuation
    t, looks, seen = 0.0, 0, []
    while not r.finished and t < 40.0:
        out = r.tick(t)
        ex = r._exec
        approaching = getattr(ex, "kind", "") == "approach"
        if approaching and out.drive_p_kpa is not None and np.allclose(out.drive_p_kpa, look):
            looks += 1
        if getattr(ex, "kind", "") == "approach" and len(ex.moves) == 1 and ex.moves[0] == "forward" and \
                ex.t_look is None and not seen:
            seen.append(t)                      # the first stride starts after one look
        if getattr(ex, "kind", "") == "approach" and ex.moves and ex.moves[-1] == "forward" and \
                ex.t_look is None and t - ex.t_cycle > 1.6 and body["xy"][0] < 0.29:
            body["xy"][0] = 0.295                # the stride lands the head just short of the goal
        if getattr(ex, "kind", "") == "press":
            y = getattr(ex, "press", None)
            if y is not None:
                body["yaw"] += (y.yaw_u - body["yaw"]) * 0.01 / 0.2
                body["xy"][1] = 0.06 * body["yaw"]
            assert out.drive == "pressures"
            assert a.p_min_kpa - 1e-9 <= out.drive_p_kpa.min() and out.drive_p_kpa.max() <= a.p_max_kpa + 1e-9
        t += 0.01
    res = r.public_results()
    assert r.state == "done", (r.message, res)
    assert seen and seen[0] == pytest.approx(1.0, abs=0.02), seen          # look_s before the first look
    assert looks >= 190, looks                                              # two looks of 1 s at 100 Hz
    press = res[-1]
    assert press["kind"] == "press" and press["lateral_start_mm"] == pytest.approx(30.0, abs=0.5), press
    # the scripted head has no friction holding it where a kick left it: this is the loop's own
    # time constant (~2 s at the default gains), 30 mm down to a few in the 4.5 s
    assert abs(press["lateral_end_mm"]) < 6.0 and press["ticks_without_pose"] == 0, press
    # without a floor pose the press fails at once, saying what it needs
    f2 = tmp_path / "p2.toml"
    f2.write_text(f'name = "p2"\nrig = "{RIG.as_posix()}"\n[[step]]\nkind = "press"\n'
                  'lever_xy_m = [0.3, 0.0]\n')
    r2 = _runner_for(load_mission(f2, n_joints=12), rig)
    r2.tick(0.0)
    assert r2.state == "failed" and "state/base with a position" in r2.message, r2.message


def test_after_the_crawl_the_steered_press_flips_the_switch(rig):
    """The whole experiment on the plant (the bench's): crawl to a lever 0.45 m ahead and 50 mm
    to the right, the head read after holding the stiffened pose; the head arrives 24 mm off
    the lever's line, and the press steered under it with the rear stiffened flips it. (The
    same press open loop met nothing: docs/inchworm.md.)"""
    from nodes.bench.inchworm import switch_mission

    r = switch_mission(rig, stiffened=True, steered=True, tip_offset_m=(0.45, -0.05, 0.05))
    assert r["arrived"] and abs(r["lateral_mm"]) > 10.0, r       # arrived off the lever's line
    assert r["flipped"] and r["force_n"] >= rig.spec.switch.threshold_n, r
    assert abs(r["lateral_mm_trace"][-1]) < 5.0, r


SWITCH_LAB = """name = "switch-lab"
rig = "{rig}"
[[step]]
kind = "approach"
goal_xy_m = [{gx}, {gy}]
along_tol_mm = 16.0
lateral_tol_mm = 80.0
bearing_tol_deg = 15.0
no_turn_within_mm = 100.0
look_gait = "press-stiffened"
look_s = 1.0
[[step]]
kind = "press"
lever_xy_m = [{gx}, {gy}]
"""


@pytest.mark.slow
def test_in_the_lab_the_inchworm_crawls_to_the_switch_and_flips_it(tmp_path, rig):
    """The paper's switch experiment through the real processes under (emulated) mocap: the
    lever 0.12 m ahead and 30 mm to the left (crawls only: a long stride swings the head 60-80
    mm across, past the approach's 80 mm); the mission's approach reads the head from
    state/base between cycles after holding the stiffened pose, its press steers the first
    segment under the lever; the simulator's lever angle (sim/truth switch_rad) says whether
    it flipped."""
    import json
    import threading
    import time

    from nodes.sim.inchworm import head_start_world
    from schemas import MissionStatus, SimTruth

    text = RIG.read_text().replace('arm = "umarm.toml"', f'arm = "{(RIG.parent / "umarm.toml").as_posix()}"')
    off = (0.12, 0.03, 0.05)
    text = text.replace("tip_offset_m = [-0.01, 0.0, 0.05]", f"tip_offset_m = [{off[0]}, {off[1]}, {off[2]}]")
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(text)
    placed = load_inchworm(rig_file)
    assert placed.spec.switch.tip_offset_m == off
    goal = head_start_world(rig.arm, placed) + np.array(off) + np.array([0.01, 0.0, -0.05])
    mission = tmp_path / "switch.toml"
    mission.write_text(SWITCH_LAB.format(rig=rig_file.as_posix(), gx=round(goal[0], 4), gy=round(goal[1], 4)))
    stack = _lab_stack(rig, mission, "wormsw", {"rig": rig_file.as_posix(), "rig_switch": True})
    lock = threading.Lock()
    lever: list[float] = []
    steps: list[str] = []

    def on_truth(m: SimTruth) -> None:
        if m.switch_rad is not None:
            with lock:
                lever.append(m.switch_rad)

    with stack:
        subs = [stack.subscribe(SimTruth, on_truth),
                stack.subscribe(MissionStatus, lambda m: steps.append(m.state))]
        stack.wait_for(lambda: any(st in ("done", "failed", "aborted") for st in steps), 120,
                       "the mission's end")
        time.sleep(0.3)
        del subs
    doc = json.loads(sorted((stack.tmp / "results").glob("switch-lab-*.json"))[-1].read_text())
    assert doc["state"] == "done", (doc, stack.log_path.read_text()[-3000:])
    approach, press = doc["steps"]
    with lock:
        peak = max(lever)
    print(f"\n[inchworm lab switch] approach {approach['moves']} ended {approach['along_mm']} mm short, "
          f"{approach['lateral_mm']} mm to the side; press from {press['lateral_start_mm']} to "
          f"{press['lateral_end_mm']} mm; lever peak {peak:.3f} rad")
    assert approach["moves"][-1] == "arrived", approach
    assert abs(press["lateral_end_mm"]) < 8.0, (press, approach)
    assert press["ticks_without_pose"] < 10, press
    assert peak >= placed.spec.switch.flip_rad, (peak, doc)

"""Untethered operation in the running system: the power node over the simulator's I2C board,
the mission winding down on critical air (finish the waypoint, stow, E-stop), and a shutdown
mid-mission that still leaves its results, marked aborted."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from nodes.bench.simstack import SimStack
from nodes.mission.results import read_stream
from schemas import BatteryState, BusStatus, MissionStatus, TankState

REPO = Path(__file__).resolve().parent.parent
NODES = ["sim", "bridge", "estimator", "controller", "ik", "mission", "power"]

TOUR = """
name = "tour"
loop = true
[[step]]
kind = "set_stiffness"
p_antg_kpa = 110.0
[[step]]
kind = "waypoint_tour"
interval_s = 2.0
loops = 1
tolerance_mm = 5.0
waypoint_offsets_m = [[0.1, 0.0, 0.02], [0.0, 0.1, 0.02], [-0.1, 0.0, 0.02], [0.0, -0.1, 0.02]]
"""


@pytest.mark.slow
def test_critical_air_winds_the_mission_down_to_the_stow_pose_and_stops(tmp_path):
    mission = tmp_path / "tour.toml"
    mission.write_text(TOUR)
    # ~25 g of usable air: the tour uses ~0.5 g/s, so the critical alarm (30 s left) comes
    # about 20 s in, with air still left for the wind-down
    over = {"nodes": {"sim": {"params": {"plant": {"tank_start_kpa": 2200.0}}},
                      "mission": {"params": {"mission": str(mission), "autostart": True,
                                             "stow_offset_m": [0.0, 0.0, 0.0]}}}}
    seen: dict[str, list] = {"tank": [], "battery": [], "status": [], "bus": []}
    with SimStack(over, robot="unt", only=NODES) as s:
        s.subscribe(TankState, seen["tank"].append)
        s.subscribe(BatteryState, seen["battery"].append)
        s.subscribe(MissionStatus, seen["status"].append)
        s.subscribe(BusStatus, seen["bus"].append)
        s.wait_for(lambda: any(m.state == "running" for m in seen["status"]), 60, "the mission running")
        s.wait_for(lambda: seen["status"] and seen["status"][-1].state == "aborted", 120,
                   "the mission winding down")
        s.wait_for(lambda: seen["bus"] and seen["bus"][-1].estop, 10, "the E-stop after the stow")
        time.sleep(1.0)
        log = s.log_path.read_text()
    final = seen["status"][-1]
    assert "air critical" in final.message and "stowed" in final.message, final
    # before the end the operator was told: time left, waypoints left, the level
    lefts = [m for m in seen["status"] if m.air_remaining_s is not None]
    assert lefts and lefts[0].waypoints_left == pytest.approx(lefts[0].air_remaining_s / 2.0)
    assert any(m.supply_level == "critical" for m in seen["status"])
    tank = [m for m in seen["tank"] if m.remaining_s is not None]
    assert tank and all(m.source == "i2c" and m.health_tank == "ok" for m in tank)
    assert tank[-1].p_tank_kpa > 300.0, "stopped with air left in the tank"
    assert seen["battery"] and seen["battery"][-1].health == "ok" and 11.0 < seen["battery"][-1].v_v < 12.7
    # the wind-down is on disk: the finished steps, the stow, how it ended
    results = list((s.tmp / "results").glob("tour-*.json"))
    assert len(results) == 1, results
    doc = json.loads(results[0].read_text())
    assert doc["state"] == "aborted" and doc["wound_down"] == "air critical" and doc["stowed"] is True
    assert doc["steps"][-1]["kind"] == "stow" and doc["steps"][-1]["reached"] is True
    assert "E-stop engaged after the stow" in log


@pytest.mark.slow
def test_sigterm_to_umarm_up_mid_mission_leaves_an_aborted_results_file(tmp_path):
    mission = tmp_path / "tour.toml"
    mission.write_text(TOUR.replace("loop = true", "loop = true\n"))
    over = {"nodes": {"mission": {"params": {"mission": str(mission), "autostart": True}}}}
    stack = SimStack(over, robot="sigt", only=NODES)           # its profile only: `umarm up` runs it
    results = stack.tmp / "results"
    up = subprocess.Popen([sys.executable, "-m", "nodes.cli", "up", str(stack.profile_path)], cwd=REPO,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 90
        streams: list[Path] = []
        while time.monotonic() < deadline:
            streams = list(results.glob("tour-*.jsonl"))
            if streams and len(read_stream(streams[0])["steps"]) >= 3:
                break
            assert up.poll() is None, up.stdout.read()
            time.sleep(0.5)
        else:
            pytest.fail("the mission did not finish 3 steps in 90 s")
        up.send_signal(signal.SIGTERM)
        out, _ = up.communicate(timeout=30)
    finally:
        if up.poll() is None:
            up.kill()
    stream = read_stream(streams[0])
    summary = list(results.glob("tour-*.json"))
    assert len(summary) == 1, out
    doc = json.loads(summary[0].read_text())
    assert doc["state"] == "aborted" and "shutdown" in doc["message"], doc
    assert doc["steps_finished"] >= 3 and doc["steps_finished"] == len(stream["steps"])
    assert [x["kind"] for x in doc["steps"][:2]] == ["set_stiffness", "waypoint_tour"]
    assert stream["end"]["state"] == "aborted"
    assert "results in" in out


@pytest.mark.slow
def test_without_a_tank_sensor_the_air_is_dead_reckoned_close_to_the_plants(tmp_path):
    from schemas import SimTruth

    mission = tmp_path / "tour.toml"
    mission.write_text(TOUR)
    over = {"nodes": {"power": {"params": {"tank_source": "none", "battery_source": "none"}},
                      "mission": {"params": {"mission": str(mission), "autostart": True}}}}
    tank: list = []
    truth: list = []
    with SimStack(over, robot="dr", only=NODES) as s:
        s.subscribe(TankState, tank.append)
        s.subscribe(SimTruth, truth.append)
        s.wait_for(lambda: len([m for m in tank if m.remaining_s is not None]) > 5, 90,
                   "a reckoned time left")
        # the reckoning's error is a rate's (the valves' fills it counts against the plant's),
        # ~15 % from 3 s on to 17 % at 15 s (2026-12-24): a longer run only moves it towards the bound
        time.sleep(6.0)
        t_end = tank[-1]
        used_true_g = truth[-1].air_used_g
    assert t_end.source == "none" and t_end.p_tank_kpa is None and t_end.health_tank == "absent"
    used_g = (tank[0].usable_kg - t_end.usable_kg) * 1e3
    print(f"\n[dead reckoning] reckoned {used_g:.1f} g, the plant used {used_true_g:.1f} g")
    # started with the mission's first fills and the stiffness: both count from the start
    assert used_true_g > 5.0
    assert used_g == pytest.approx(used_true_g, rel=0.2), (used_g, used_true_g)
    assert t_end.usable_sigma_kg > tank[0].usable_sigma_kg       # the uncertainty grows

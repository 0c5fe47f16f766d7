"""Field deployment on two hosts: network namespaces joined by a veth pair, mutual TLS between
the hosts' routers, the link cut (``ip link set ... down``) and restored mid-mission.

- wearable: the simulated arm and every node that closes the loop on the onboard host, the
  laptop commanding the mission. The cut is seen onboard within 1 s; the mission pauses; the
  arm holds (simulator truth); commands the laptop sends during the cut never act; the laptop
  sees state again after the return and ``umarm mission resume`` finishes the mission.
- lab (the default split: the loop on the laptop, the bridge onboard): the cut stops the
  commands at the bridge, which holds after t_hold_s and vents after t_safe_s, timed; the
  vented arm does not re-inflate when the link returns until an operator resets.
- access control with real certificates; node listeners unreachable from the other host.
- ``umarm estop`` with the bridge dead, the router dead, the link cut, and alive.

These need root for ``ip netns``: CI runs as root; elsewhere they fail saying so.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO
from netns import Observer, TwoHosts, wait_until

from nodes.arm.description import load_arm
from nodes.bench.link_faults import field_profile, make_certs
from nodes.bridge.protocol import PSI_KPA, Setpoint, Stop, parse_line
from nodes.certs import init_ca, issue

pytestmark = [pytest.mark.slow, pytest.mark.netns]
ARM = load_arm(REPO / "deploy" / "arms" / "umarm.toml")

CUT_MISSION = """
name = "cut"
[[step]]
kind = "set_stiffness"
p_antg_kpa = 110.0
[[step]]
kind = "move_to"
offset_m = [0.08, 0.0, 0.02]
tolerance_mm = 5.0
settle_s = 0.3
timeout_s = 8.0
[[step]]
kind = "wait"
duration_s = {wait_s}
[[step]]
kind = "move_to"
offset_m = [0.0, 0.0, 0.0]
tolerance_mm = 10.0
settle_s = 0.3
timeout_s = 15.0
"""
# The moves' tolerances are the arm's hunting (2-7 mm at 110 kPa on the Hall encoders): at 3 mm
# each move ran to its 15 s timeout, half of these tests' time, and precision is not what they
# test (a move that times out goes on to the next step). Each test cuts the link some time into
# the wait (``wait_s``) and leaves the wait step time to pause in even when the detection is as
# slow as its 5 s bound.


def certs(tmp: Path, hosts: TwoHosts) -> Path:
    d = make_certs(tmp, hosts)
    issue(d, "umarm-viewer", kind="person")
    issue(d, "umarm-stranger", kind="person")
    other = tmp / "other-ca"
    init_ca(other, name="someone else")
    issue(other, "umarm-laptop", kind="host", ips=[hosts.ip["laptop"]])
    return d


def overlay(tmp: Path, base: str, hosts: TwoHosts, tls: Path, extra: str = "", viz: bool = False) -> Path:
    """The field profile with this test's addresses, certificates and files. The stop
    sequence's exhaust wait is 0.3 s, not the lab's 3 s, as in every simulated stack of the
    tests (a simulated arm has no air to let out, and each onboard exit waits for it)."""
    return field_profile(tmp, hosts, tls, base=base, viz=viz, extra=f'''[nodes.mission.params]
results_dir = "{tmp / "results"}"
[nodes.bridge.params.safety]
stop_delays_s = [0.2, 0.3]
''' + extra)


def wire(tmp: Path) -> list[tuple[float, object]]:
    out = []
    try:
        lines = (tmp / "wire.log").read_text().splitlines()
    except FileNotFoundError:
        return out
    for ln in lines:
        t, _, raw = ln.partition(" ")
        out.append((float(t), parse_line(raw.encode("ascii", "backslashreplace"))))
    return out


def assert_wire_safe(records, t0: float, t1: float) -> None:
    """Between t0 and t1 every setpoint on the wire is inside its actuator's window, and no
    stop line came."""
    idx = {int(a): i for i, a in enumerate(ARM.addresses)}
    n = 0
    for t, ln in records:
        if not t0 <= t <= t1:
            continue
        assert not isinstance(ln, Stop), f"a stop line at {t - t0:.2f} s"
        if isinstance(ln, Setpoint) and ln.address in idx:
            i = idx[ln.address]
            p = ln.centipsi / 100.0 * PSI_KPA
            assert ARM.p_min_kpa[i] - 0.01 <= p <= ARM.p_max_kpa[i] + 0.01, (ln, p)
            n += 1
    assert n > 100, "the check saw the wire"


def up(hosts: TwoHosts, host: str, profile: Path, tmp: Path, *only: str):
    args = ["up", str(profile), "--host", host] + (["--only", *only] if only else [])
    return hosts.umarm(host, *args, log=tmp / f"up-{host}.log")


def linked(obs: Observer, peer: str, alive: bool = True):
    for m in reversed(obs.messages("LinkStatus")):
        if peer in m["peers"]:
            return bool(m["alive"][m["peers"].index(peer)]) == alive and (m if alive else m)
    return None


def mission_state(obs: Observer) -> dict | None:
    ms = obs.messages("MissionStatus")
    return ms[-1] if ms else None


def injector(hosts: TwoHosts, tmp: Path, profile: Path, host: str):
    """``nodes.bench.inject`` on ``host``: commands that must never act if sent during a cut."""
    return hosts.start(host, [sys.executable, "-m", "nodes.bench.inject", "--profile", str(profile),
                              "--host", host, "--kpa", str(INJECTED_KPA)], log=tmp / f"inject-{host}.log")


def last_new_value(records, before: float) -> float:
    """When the last setpoint line that changed an actuator's value arrived, before ``before``
    (hold repeats the last values on the wire, so only a change dates a command)."""
    applied: dict[int, int] = {}
    t_last = -1.0
    for t, ln in records:
        if t < before and isinstance(ln, Setpoint) and applied.get(ln.address) != ln.centipsi:
            applied[ln.address] = ln.centipsi
            t_last = t
    return t_last


def bus_in(obs: Observer, mode: str | None, after: float) -> list[dict]:
    """bus/status samples received after ``after`` (in ``mode``, unless None)."""
    return [m for m in obs.messages("BusStatus") if m["_rx"] > after and (mode is None or m["mode"] == mode)]


def health(obs: Observer, node: str) -> dict | None:
    hs = [m for m in obs.messages("Health") if m["node"] == node]
    return hs[-1] if hs else None


def test_wearable_link_cut_mid_mission(tmp_path):
    with TwoHosts() as hosts:
        tls = certs(tmp_path, hosts)
        prof = overlay(tmp_path, "wearable-sim.toml", hosts, tls)
        (tmp_path / "cut.toml").write_text(CUT_MISSION.format(wait_s=10.0))
        up(hosts, "onboard", prof, tmp_path)
        up(hosts, "laptop", prof, tmp_path)
        on = Observer(hosts, "onboard", prof, ["sim/truth", "link/*", "mission/status", "health/*",
                                               "bus/status"], tmp_path / "onboard.jsonl")
        lap = Observer(hosts, "laptop", prof, ["state/joints", "mission/status", "link/*"],
                       tmp_path / "laptop.jsonl")
        wait_until(lambda: linked(on, "laptop") and linked(lap, "onboard"), 60, "the hosts linked")
        wait_until(lambda: lap.messages("JointState") and mission_state(lap), 60,
                   "state and mission status on the laptop")
        time.sleep(2.0)                                  # the loop settles at rest
        r = hosts.cli("laptop", "mission", "start", str(tmp_path / "cut.toml"), "--profile", str(prof),
                      "--host", "laptop", "--timeout", "5")
        assert r.returncode == 0, r.stdout + r.stderr
        assert "confirmed" in r.stdout
        t_start = time.time()
        wait_until(lambda: (mission_state(on) or {}).get("step_kind") == "wait", 40,
                   "the mission's wait step")
        time.sleep(3.0)          # the move ended within 5 mm: the arm comes to rest before the hold

        t_cut = hosts.cut()
        inj = injector(hosts, tmp_path, prof, "laptop")   # everything it sends is sent during the cut
        det = wait_until(lambda: linked(on, "laptop", alive=False), 5, "the onboard side seeing the cut")
        t_det = det["_rx"]
        paused = wait_until(lambda: (m := mission_state(on)) and m["state"] == "paused" and m, 5,
                            "the mission pausing")
        time.sleep(6.0)                                  # the arm holds, the laptop shouts into the void
        hosts.stop(inj)
        t_res = hosts.restore()
        back = wait_until(lambda: [m for m in lap.messages("JointState") if m["_rx"] > t_res], 10,
                          "state on the laptop again")
        t_back = back[0]["_rx"]
        time.sleep(3.0)                                  # anything queued in the cut arrives now
        st = mission_state(on)
        assert st["state"] == "paused", f"a command sent during the cut acted: {st}"

        # the arm held: the tool's drift over 5 s after the pause, from the simulator's truth (a
        # vented or unpowered arm falls tens of mm within a second)
        truth = [(m["_rx"], np.array(m["p_tool_m"])) for m in on.messages("SimTruth")]
        t0 = paused["_rx"]
        first = np.array([p for t, p in truth if t0 <= t <= t0 + 1.0])
        last = np.array([p for t, p in truth if t0 + 4.0 <= t <= t0 + 5.0])
        window = np.array([p for t, p in truth if t0 <= t <= t0 + 5.0])
        drift_mm = float(np.linalg.norm(last.mean(0) - first.mean(0)) * 1e3)
        wander_mm = float(np.max(np.linalg.norm(window - first.mean(0), axis=1)) * 1e3)

        r = hosts.cli("laptop", "mission", "resume", "--profile", str(prof), "--host", "laptop")
        assert r.returncode == 0, r.stdout + r.stderr
        done = wait_until(lambda: (m := mission_state(on)) and m["state"] in ("done", "aborted", "failed")
                          and m, 60, "the mission finishing")
        assert done["state"] == "done", done
        records = wire(tmp_path)
        assert_wire_safe(records, t_start, done["_rx"])
        stale = {n: (health(on, n) or {}).get("stale_dropped", 0)
                 for n in ("bridge", "controller", "mission")}
        report = {"detect_s": round(t_det - t_cut, 3), "laptop_state_back_s": round(t_back - t_res, 3),
                  "drift_5s_mm": round(drift_mm, 2), "wander_5s_mm": round(wander_mm, 2),
                  "stale_dropped": stale}
        print("\n[wearable cut] " + json.dumps(report))
        (tmp_path / "report.json").write_text(json.dumps(report))
        # The lease is 0.8 s and alone this sees the cut in 0.6-0.8 s (8 runs); under CPU load
        # (two busy loops beside it, or the full suite on 2 cores) it was 2.0-4.25 s in 4 of ~14
        # runs, cause not found (docs/safety.md, "Link-loss detection under load"). The mission
        # pausing late is not the arm's safety on this profile (the loop is onboard: it holds);
        # 5 s catches a detection that stopped working, the lab split test keeps the bridge's
        # 0.2 s / 1 s.
        assert t_det - t_cut <= 5.0, report
        assert t_back - t_res <= 3.0, report
        # held, not sagging: a vented or unpowered arm falls tens of mm. The bound is the arm's
        # hunting at p_antg 110 kPa (±2-7 mm on the Hall encoders' 1 mrad noise; the drift of the
        # hunting's mean over 5 s read 0.1-2.1 mm, and 4.1 once with the loop composed): the
        # precision itself is the control-loop issue's.
        assert drift_mm <= 6.0, report
        assert_no_injected(records, t_cut)


INJECTED_KPA = 123.45          # on every actuator at once: nothing a controller would send


def assert_no_injected(records, t_from: float) -> None:
    """The injector's command (24 equal setpoints of INJECTED_KPA) never reached the wire."""
    want = round(INJECTED_KPA / PSI_KPA * 100)
    run = 0
    for t, ln in records:
        if t < t_from or not isinstance(ln, Setpoint):
            continue
        run = run + 1 if abs(ln.centipsi - want) <= 1 else 0
        assert run < 6, f"the injected {INJECTED_KPA} kPa reached the wire at {t - t_from:.2f} s"


def probe(hosts: TwoHosts, host: str, tls: Path | None, cn: str | None, *, ca: Path | None = None) -> dict:
    """``tests/acl_probe.py`` from ``host`` against the onboard router with certificate ``cn``."""
    args = [sys.executable, str(REPO / "tests" / "acl_probe.py"), "--endpoint",
            f"tls/{hosts.ip['onboard']}:7448", "--robot", "umarm"]
    if tls is not None:
        args += ["--ca", str(ca or tls / "ca.pem")]
        if cn:
            args += ["--cert", str(tls / f"{cn}.pem"), "--key", str(tls / f"{cn}-key.pem")]
    r = hosts.run(host, args, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_access_control_with_real_certificates(tmp_path):
    """No certificate, or one from another CA: refused at the TLS handshake. The viewer's
    certificate receives state, but its commands (cmd/pressures, safety/estop, mission/cmd,
    ik/solve) have no effect; a certificate of our CA that the profile does not list gets
    nothing at all; the laptop's (a host of the profile) may command. The probe's messages
    claim to come from the laptop, with fresh stamps, so only the access control stands in the
    way. And no node's listener, nor the router's loopback port, is reachable from the laptop."""
    with TwoHosts() as hosts:
        tls = certs(tmp_path, hosts)
        prof = overlay(tmp_path, "wearable-sim.toml", hosts, tls)
        up(hosts, "onboard", prof, tmp_path)
        up(hosts, "laptop", prof, tmp_path)
        on = Observer(hosts, "onboard", prof, ["bus/status", "mission/status", "health/*", "link/*"],
                      tmp_path / "onboard.jsonl")
        wait_until(lambda: linked(on, "laptop"), 60, "the hosts linked")
        wait_until(lambda: health(on, "ik") and health(on, "bridge") and mission_state(on), 60,
                   "the onboard nodes")
        time.sleep(1.0)
        t0 = time.time()
        # at once: each refused one waits out its connect timeout
        other = tmp_path / "other-ca"
        with ThreadPoolExecutor(5) as pool:
            jobs = [pool.submit(probe, hosts, "laptop", tls, None),
                    pool.submit(probe, hosts, "laptop", tls, "umarm-laptop", ca=other / "ca.pem"),
                    pool.submit(probe, hosts, "laptop", other, "umarm-laptop", ca=tls / "ca.pem"),
                    pool.submit(probe, hosts, "laptop", tls, "umarm-viewer"),
                    pool.submit(probe, hosts, "laptop", tls, "umarm-stranger")]
            refused_none, refused_other, other_cert, viewer, stranger = (j.result() for j in jobs)
        time.sleep(1.0)
        t_viewer_done = time.time()
        statuses = [m for m in on.messages("BusStatus") if m["_rx"] > t0]
        missions = [m for m in on.messages("MissionStatus") if m["_rx"] > t0]
        result = {"no_cert": refused_none, "other_ca_trust": refused_other, "other_ca_cert": other_cert,
                  "viewer": viewer, "stranger": stranger}
        print("\n[acl] " + json.dumps(result))
        assert not refused_none["opened"] and not other_cert["opened"] and not refused_other["opened"], result
        assert viewer["opened"] and viewer["joints_seen"] > 20, result          # it watches
        assert viewer["ik_replies"] == 0, result                                 # its query never arrives
        assert stranger["opened"] and stranger["joints_seen"] == 0 and stranger["ik_replies"] == 0, result
        assert statuses and not any(m["estop"] for m in statuses), "a viewer's E-stop acted"
        assert not any(m["state"] == "running" for m in missions), "a viewer started a mission"
        assert_no_injected(wire(tmp_path), t0)
        # the operator's (here: the laptop host's) certificate may command: its E-stop acts
        laptop = probe(hosts, "laptop", tls, "umarm-laptop")
        assert laptop["opened"] and laptop["ik_replies"] == 1, laptop
        wait_until(lambda: any(m["estop"] for m in on.messages("BusStatus") if m["_rx"] > t_viewer_done), 5,
                   "the laptop's E-stop acting")
        # nodes listen on loopback only: nothing of the onboard host but the TLS port answers
        ss = hosts.run("onboard", ["ss", "-ltnH"]).stdout.split()
        ports = sorted({int(w.rsplit(":", 1)[1]) for w in ss if w.startswith("127.0.0.1:")})
        assert 7447 in ports and len(ports) > 3, ss
        for port in ports:
            assert not hosts.reachable("laptop", hosts.ip["onboard"], port), f"port {port} reachable"
        assert hosts.reachable("laptop", hosts.ip["onboard"], 7448)
        # umarm doctor on each host: the other one reachable, the clock offset measured
        for h in ("laptop", "onboard"):
            r = hosts.cli(h, "doctor", "--profile", str(prof), "--host", h)
            print(f"\n[doctor {h}]\n{r.stdout}")
            assert r.returncode == 0, r.stdout + r.stderr
            assert "PASS  clock of" in r.stdout and "from ours" in r.stdout, r.stdout


def test_estop_is_confirmed_or_fails_loudly(tmp_path):
    """``umarm estop`` from the laptop: acknowledged by the bridge (and the stop sequence on the
    wire); with the bridge hung, the link cut, or the laptop's router down: exit 1, a clear
    message, at once."""
    with TwoHosts() as hosts:
        tls = certs(tmp_path, hosts)
        prof = overlay(tmp_path, "wearable-sim.toml", hosts, tls)
        up(hosts, "onboard", prof, tmp_path)
        lap_up = up(hosts, "laptop", prof, tmp_path)
        on = Observer(hosts, "onboard", prof, ["bus/status", "health/*", "link/*"],
                      tmp_path / "onboard.jsonl")
        wait_until(lambda: linked(on, "laptop") and health(on, "bridge"), 60, "the hosts linked")
        time.sleep(1.5)                            # the laptop's clock offset is measured

        def estop(*extra: str) -> tuple[subprocess.CompletedProcess, float]:
            t = time.monotonic()
            r = hosts.cli("laptop", "estop", "--profile", str(prof), "--host", "laptop", *extra)
            return r, time.monotonic() - t

        timings = {}
        t_engage = time.time()
        r, timings["alive_engage_s"] = estop()
        assert r.returncode == 0 and "confirmed by the bridge" in r.stdout, r.stdout + r.stderr
        wait_until(lambda: any(isinstance(ln, Stop) and ln.step == "bb0" and t > t_engage - 0.5
                               for t, ln in wire(tmp_path)), 5, "bb0 on the wire")
        r, timings["alive_reset_s"] = estop("--reset")
        assert r.returncode == 0, r.stdout + r.stderr

        bridge_pid = health(on, "bridge")["pid"]
        os.kill(bridge_pid, signal.SIGSTOP)        # a hung bridge: alive, silent
        try:
            r, timings["bridge_hung_s"] = estop()
        finally:
            os.kill(bridge_pid, signal.SIGCONT)
        assert r.returncode == 1 and "E-STOP NOT CONFIRMED" in r.stderr and "physical E-stop" in r.stderr

        hosts.cut()
        time.sleep(1.5)
        r, timings["link_cut_s"] = estop()
        hosts.restore()
        assert r.returncode == 1 and "E-STOP NOT CONFIRMED" in r.stderr

        hosts.stop(lap_up)                         # the laptop's router and nodes gone
        r, timings["router_dead_s"] = estop()
        assert r.returncode == 1 and "NOT SENT" in r.stderr and "cannot reach the router" in r.stderr
        print("\n[estop] " + json.dumps({k: round(v, 2) for k, v in timings.items()}))
        for k in ("bridge_hung_s", "link_cut_s", "router_dead_s"):
            # the command's whole run, Python's start-up (~0.5 s here) included
            assert timings[k] < 2.0, timings


def test_lab_default_split_link_cut(tmp_path):
    """The lab's default split (the loop on the laptop, the bridge onboard). A 3 s cut stops the
    commands at the bridge: hold after t_hold_s, the stop sequence (vent) after t_safe_s, timed
    from the last command the bridge got; the laptop's mission pauses. After the return the
    vented arm stays vented (rearm = reset) until an operator resets, then resume finishes the
    mission. A 0.5 s cut (shorter than the lease: the transport survives, the queued commands
    arrive in a burst) has the commands older than cmd/pressures' 0.25 s limit dropped, counted."""
    with TwoHosts() as hosts:
        tls = certs(tmp_path, hosts)
        prof = overlay(tmp_path, "lab-sim.toml", hosts, tls)
        (tmp_path / "cut.toml").write_text(CUT_MISSION.format(wait_s=7.0))
        up(hosts, "onboard", prof, tmp_path)
        up(hosts, "laptop", prof, tmp_path)
        on = Observer(hosts, "onboard", prof, ["bus/status", "health/*", "link/*"],
                      tmp_path / "onboard.jsonl")
        lap = Observer(hosts, "laptop", prof, ["mission/status", "link/*", "control/status", "sim/truth"],
                       tmp_path / "laptop.jsonl")
        wait_until(lambda: linked(on, "laptop") and linked(lap, "onboard"), 60, "the hosts linked")
        wait_until(lambda: mission_state(lap) and bus_in(on, "run", 0.0), 60,
                   "the loop running across the link")
        time.sleep(2.0)
        r = hosts.cli("laptop", "mission", "start", str(tmp_path / "cut.toml"), "--profile", str(prof),
                      "--host", "laptop", "--timeout", "5")
        assert r.returncode == 0, r.stdout + r.stderr
        wait_until(lambda: (mission_state(lap) or {}).get("step_kind") == "wait", 40, "the wait step")
        time.sleep(1.5)

        t_cut = hosts.cut()
        wait_until(lambda: (m := mission_state(lap)) and m["state"] == "paused", 5,
                   "the laptop's mission pausing")
        time.sleep(3.0)
        t_res = hosts.restore()
        wait_until(lambda: linked(on, "laptop") and bus_in(on, None, t_res + 0.5), 10, "the link back")
        time.sleep(2.0)
        records = wire(tmp_path)
        bb0 = min(t for t, ln in records if isinstance(ln, Stop) and ln.step == "bb0" and t > t_cut)
        t_last = last_new_value(records, bb0)        # the last line of the last command that got through
        modes = [(m["_rx"], m["mode"]) for m in on.messages("BusStatus") if m["_rx"] > t_cut - 0.1]
        t_hold = min(t for t, mode in modes if mode == "hold")
        t_safe = min(t for t, mode in modes if mode == "safe")
        after = [ln for t, ln in records if t > bb0 + 3.5 and isinstance(ln, Setpoint)]
        still_safe = all(mode == "safe" for t, mode in modes if t_res + 0.5 < t)
        # From the cut (the last command the bridge accepted came just before it; its lines
        # reach the wire up to ~0.1 s later, queued behind the others on a busy bus).
        report = {"hold_after_cut_s": round(t_hold - t_cut, 3), "safe_after_cut_s": round(t_safe - t_cut, 3),
                  "vent_bb0_after_cut_s": round(bb0 - t_cut, 3),
                  "last_new_value_on_wire_after_cut_s": round(t_last - t_cut, 3),
                  "setpoints_after_return": len(after), "safe_after_return": still_safe}
        assert after == [] and still_safe, report        # it did not re-inflate by itself
        assert 0.15 <= t_hold - t_cut <= 0.3, report
        assert 0.95 <= bb0 - t_cut <= 1.15, report

        r = hosts.cli("laptop", "estop", "--reset", "--profile", str(prof), "--host", "laptop")
        assert r.returncode == 0, r.stdout + r.stderr
        r = hosts.cli("laptop", "mission", "resume", "--profile", str(prof), "--host", "laptop")
        assert r.returncode == 0, r.stdout + r.stderr
        wait_until(lambda: bus_in(on, "run", time.time() - 0.5), 10, "run again after the reset")
        time.sleep(2.0)
        stale0 = stale1 = (health(on, "bridge") or {}).get("stale_dropped", 0)
        # A cut shorter than the lease delivers what the laptop queued -- when its queue kept
        # it: the controller's express publisher drops at the sender once the link's queue is
        # full, and then nothing late arrives to drop (0 in one CI run of ~8). Up to three cuts,
        # until one delivers late commands for the bridge to drop.
        for _ in range(3):
            hosts.cut()
            time.sleep(0.5)
            hosts.restore()
            time.sleep(2.5)
            stale1 = (health(on, "bridge") or {}).get("stale_dropped", 0)
            if stale1 > stale0:
                break
        done = wait_until(lambda: (m := mission_state(lap)) and m["state"] in ("done", "aborted", "failed")
                          and m, 60, "the mission finishing")
        report.update(burst_dropped_0_5s_cut=stale1 - stale0, mission=done["state"])
        print("\n[lab cut] " + json.dumps(report))
        assert done["state"] == "done", report
        assert stale1 - stale0 > 0, report


def _bytes_by_group(counts: dict, seconds: float) -> dict[str, float]:
    groups: dict[str, float] = {}
    for k, (_, nbytes) in counts.items():
        rel = k.split("/", 2)[2] if k.count("/") >= 2 else k
        g = rel.split("/")[0] if not rel.startswith(("state/", "cmd/")) else "/".join(rel.split("/")[:2])
        groups[g] = groups.get(g, 0.0) + nbytes / seconds
    return {g: round(v) for g, v in sorted(groups.items())}


def test_watching_over_the_link(tmp_path):
    """What crosses the link for watching, per key group [bytes/s], with the wearable profile's
    downsampling and with it off (the viewer at full rate); the laptop's viewer draws the arm
    from the downsampled stream (its recording read back)."""
    from viz.recording import check_recording

    results = {}
    for label, extra in (("downsampled", ""), ("full_rate", FULL_RATE)):
        d = tmp_path / label
        d.mkdir()
        with TwoHosts() as hosts:
            tls = certs(d, hosts)
            prof = overlay(d, "wearable-sim.toml", hosts, tls, extra=extra, viz=True)
            rrd = d / "laptop.rrd"
            up(hosts, "onboard", prof, d)
            hosts.umarm("laptop", "up", str(prof), "--host", "laptop", log=d / "up-laptop.log",
                        env={"UMARM_VIZ_ARGS": f"--headless --save {rrd}"})
            on = Observer(hosts, "onboard", prof, ["link/*"], d / "onboard.jsonl")
            wait_until(lambda o=on: linked(o, "laptop"), 60, "the hosts linked")
            time.sleep(3.0)
            out = d / "bytes.jsonl"
            cnt = Observer(hosts, "laptop", prof, ["**"], out, extra=["--count-bytes", "5"])
            cnt.proc.wait(60)
            counts = json.loads(out.read_text().splitlines()[-1])
            results[label] = _bytes_by_group(counts["keys"], counts["seconds"])
            results[label]["total"] = sum(results[label].values())
        if label == "downsampled":
            chk = check_recording(rrd)
            assert chk.ok, chk.summary()
            results["viewer_rows"] = chk.groups
    print("\n[watching] " + json.dumps(results))
    assert results["downsampled"]["total"] < 0.6 * results["full_rate"]["total"], results
    assert results["downsampled"]["state/joints"] < 0.3 * results["full_rate"]["state/joints"], results


FULL_RATE = """
[hosts.onboard.downsample]
"state/joints" = 1000.0
"state/ee" = 1000.0
"mocap/frame" = 1000.0
"control/status" = 1000.0
"bus/status" = 1000.0
"sim/truth" = 1000.0
"""

"""``umarm bench inchworm``: the inchworm's gaits, turning, the trailer's drag, slip, the
switch press with and without stiffening, and the spikes' friction, on the simulated plant.

The plant runs in this process (MuJoCo, the VEMA pneumatics and the air supply of
``nodes/sim/plant.py``), its setpoints written by the gait generator at ``--rate-hz`` as the
bridge would write them: the gaits are open loop (pressure keyframes), so no estimator or
controller is in this loop. What the nodes add to it -- the bus, the bridge's clamp and lease
-- is measured by the bus and fault benches, not here.

Numbers:
- ``mm_per_cycle``: the pieces' centroid's advance along the heading it started with, median
  over cycles (the first cycle, from rest, left out);
- ``turn_deg_per_cycle``: the spine's heading (base piece to end plate) change per cycle;
- ``slip_mm``: how far a tip slides backward while on the floor, per leg and cycle (the
  stance legs should not move at all; every millimetre here is lost stride);
- the switch: the largest contact force between the head's bumper and the lever, whether the
  lever passed its flip angle, and how high the leg between segments 2 and 3 (piece 2) rose.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from ..arm.inchworm import GaitSpec, InchwormRig, load_inchworm
from ..config import deploy_dir
from ..sim.inchworm import spikes

PAPER_CYCLE_S = 1.7
PAPER_MM_PER_CYCLE = 93.0
CONTACT_MM = 0.5              # a tip this close to the floor (over its radius) is on it
# lightboxes for the approach: the lever's tip from the head's start (ahead, left, up) [m]
APPROACH_STARTS_M = ((0.30, 0.03, 0.05), (0.45, -0.05, 0.05), (0.60, 0.0, 0.05))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", default=None, help="the rig file (default: deploy/arms/inchworm.toml)")
    p.add_argument("--gait", default="forward")
    p.add_argument("--turn-gait", default="turn")
    p.add_argument("--cycles", type=int, default=8)
    p.add_argument("--also", nargs="*", default=["crawl"], help="other gaits, at the paper's cycle")
    p.add_argument("--periods", type=float, nargs="*", default=[1.7, 1.2, 2.5],
                   help="cycle periods [s] to try; the paper's 1.7 s first")
    p.add_argument("--rate-hz", type=float, default=100.0, help="how often the setpoints change")
    p.add_argument("--no-switch", action="store_true")
    p.add_argument("--quiet", action="store_true")


def _plant(rig: InchwormRig, *, trailer: bool, switch: bool = False):
    from ..sim.params import SimParams
    from ..sim.plant import Plant

    return Plant(rig.arm, SimParams(), rig=rig, trailer=trailer, switch=switch)


def _heading(pos: np.ndarray) -> float:
    """Spine heading [rad]: base piece to end plate, in the floor plane."""
    v = pos[-1, :2] - pos[0, :2]
    return math.atan2(v[1], v[0])


class _Tips:
    def __init__(self, plant) -> None:
        m = plant.model
        self.plant = plant
        self.ids = [m.geom(tip).id for tip, _, _ in spikes(plant.rig)]
        self.r = np.array([lg.tip_radius_m for lg in plant.rig.spec.leg for _ in (0, 1)])
        self.piece = [lg.piece for lg in plant.rig.spec.leg for _ in (0, 1)]

    def pos(self) -> np.ndarray:
        self.plant.kinematics()
        return self.plant.data.geom_xpos[self.ids].copy()

    def on_floor(self, p: np.ndarray) -> np.ndarray:
        return p[:, 2] < self.r + CONTACT_MM / 1000.0


def _settle(plant, gait, settle_s: float = 1.5) -> None:
    sp = gait.setpoints_kpa(0.0)
    plant.reset(p_kpa=sp, setpoints_kpa=sp)
    plant.run_for(settle_s)


def run_gait(rig: InchwormRig, gait_spec: GaitSpec, period_s: float, cycles: int, *, trailer: bool,
             mirror: bool = False, rate_hz: float = 100.0) -> dict:
    from ..inchworm.gait import Gait

    plant = _plant(rig, trailer=trailer)
    gait = Gait(rig.arm, gait_spec, period_s, mirror=mirror)
    _settle(plant, gait)
    tips = _Tips(plant)
    every = max(1, int(round(1.0 / (rate_hz * plant.params.tick_s))))
    n = int(round(period_s / plant.params.tick_s))
    pos, _ = plant.piece_poses_world()
    h0 = _heading(pos)
    fwd = np.array([math.cos(h0), math.sin(h0)])
    centroids, headings = [pos[:, :2].mean(axis=0)], [h0]
    slip = np.zeros(len(tips.ids))
    prev = tips.pos()
    t = 0.0
    for _ in range(cycles):
        for k in range(0, n, every):
            plant.set_setpoints_kpa(gait.setpoints_kpa(t + k * plant.params.tick_s))
            plant.step(min(every, n - k))
            p = tips.pos()
            stance = tips.on_floor(p) & tips.on_floor(prev)
            back = -((p[:, :2] - prev[:, :2]) @ fwd)
            slip += np.where(stance & (back > 0), back, 0.0)
            prev = p
        t += period_s
        pos, _ = plant.piece_poses_world()
        centroids.append(pos[:, :2].mean(axis=0))
        headings.append(_heading(pos))
    c = np.array(centroids)
    adv = np.diff(c, axis=0) @ fwd * 1000.0
    turn = np.degrees(np.diff(np.unwrap(headings)))
    use = slice(1, None) if cycles > 2 else slice(None)
    mm = float(np.median(adv[use]))
    return {"cycle_s": period_s, "mm_per_cycle": round(mm, 1), "mm_per_s": round(mm / period_s, 1),
            "trailer": trailer, "slip_mm": round(float(slip.sum() * 1000.0 / (cycles * len(tips.ids))), 2),
            "turn_deg_per_cycle": round(float(np.median(turn[use])), 2), "cycles": cycles,
            "mirror": mirror, "per_cycle_mm": [round(float(a), 1) for a in adv]}


def press_switch(rig: InchwormRig, *, stiffened: bool, period_s: float = 5.0, run_s: float = 3.5,
                 rate_hz: float = 100.0) -> dict:
    """The rig's press gait (``press-stiffened`` / ``press-relaxed``: the first segment raised
    under the lever by 0.3 of the period, held to 0.9) for ``run_s``, the lever over the head's
    start."""
    from ..inchworm.gait import Gait

    spec = rig.gait("press-stiffened" if stiffened else "press-relaxed")
    plant = _plant(rig, trailer=rig.spec.trailer.enabled, switch=True)
    _settle(plant, Gait(rig.arm, spec, period_s))
    return _press(plant, rig, spec, period_s=period_s, run_s=run_s, rate_hz=rate_hz)


def _press(plant, rig: InchwormRig, spec: GaitSpec, *, period_s: float, run_s: float,
           rate_hz: float, steer=None) -> dict:
    """Run a press gait on ``plant`` where it stands; the bumper-lever force, the lever, the legs."""
    import mujoco

    from ..inchworm.gait import Gait

    gait = Gait(rig.arm, spec, period_s)
    rear = spec.keyframes[0].p_antg_kpa[0] if spec.keyframes[0].p_antg_kpa else None
    tips = _Tips(plant)
    m, d = plant.model, plant.data
    bumper, lever = m.geom("bumper").id, m.geom("lever").id
    lever_q = m.joint("lever").qposadr[0]
    rear_leg = [i for i, k in enumerate(tips.piece) if k == rig.arm.n_segments - 1]
    z0 = tips.pos()[:, 2].copy()
    every = max(1, int(round(1.0 / (rate_hz * plant.params.tick_s))))
    f6 = np.zeros(6)
    f_max, angle_max, lift = 0.0, 0.0, np.zeros(len(tips.ids))
    n = int(round(run_s / plant.params.tick_s))
    dt = every * plant.params.tick_s
    lat = []
    for k in range(0, n, every):
        if steer is None:
            plant.set_setpoints_kpa(gait.setpoints_kpa(k * plant.params.tick_s))
        else:
            e = steer[1]()
            lat.append(e)
            plant.set_setpoints_kpa(steer[0].update(k * plant.params.tick_s, e, dt))
        plant.step(every)
        for i in range(d.ncon):
            c = d.contact[i]
            if {c.geom1, c.geom2} == {bumper, lever}:
                mujoco.mj_contactForce(m, d, i, f6)
                f_max = max(f_max, abs(float(f6[0])))
        angle_max = max(angle_max, float(d.qpos[lever_q]))
        lift = np.maximum(lift, tips.pos()[:, 2] - z0)
    return {"force_n": round(f_max, 2), "flipped": bool(angle_max >= rig.spec.switch.flip_rad),
            "lever_rad": round(angle_max, 3),
            "rear_leg_lift_mm": round(float(lift[rear_leg].max() * 1000.0), 1) if rear_leg else None,
            "leg_lift_mm": [round(float(x * 1000.0), 1) for x in lift],
            "rear_p_antg_kpa": None if rear is None else round(rear, 1),
            **({} if steer is None else {
                "lateral_mm_trace": [round(x * 1e3, 1) for x in lat[:: max(1, len(lat) // 20)]],
                "yaw_u": round(steer[0].yaw_u, 3)})}


def _head(plant) -> tuple[np.ndarray, float]:
    """The head (the tool point: the bumper) on the floor [m, world] and the spine's heading."""
    pos, _ = plant.piece_poses_world()
    return plant.tool_pose_world()[0], _heading(pos)


def _cycle(plant, gait, rate_hz: float) -> None:
    every = max(1, int(round(1.0 / (rate_hz * plant.params.tick_s))))
    n = int(round(gait.period_s / plant.params.tick_s))
    for k in range(0, n, every):
        plant.set_setpoints_kpa(gait.setpoints_kpa(k * plant.params.tick_s))
        plant.step(min(every, n - k))


# The switch approach: stop within 16 mm along (the crawl's ~30 mm stride fits the 32 mm
# window) and within 80 mm across (the long stride alone swings the head 60 mm to a side); turn
# only when the bearing is off by more than a turn's ~5 deg, and not within 0.1 m (a turning
# cycle advances ~80 mm too).
LOOK_S = 1.0       # the stiffened pose held before each look (the mission's look_s)
SWITCH_APPROACH = {"along_tol_m": 0.016, "lateral_tol_m": 0.08, "bearing_tol_rad": math.radians(15.0),
                   "crawl_within_m": 0.2, "no_turn_within_m": 0.1}


def switch_mission(rig: InchwormRig, *, stiffened: bool, tip_offset_m=(0.30, 0.03, 0.05),
                   period_s: float = PAPER_CYCLE_S, press_period_s: float = 5.0,
                   rate_hz: float = 100.0, steered: bool = True, look_s: float = LOOK_S) -> dict:
    """The paper's switch experiment whole: the lightbox ``tip_offset_m`` from the head's start
    (ahead, to the left, up); crawl up to it a cycle at a time (nodes/inchworm/navigate.py, the
    head's pose read between cycles as mocap would, after ``look_s`` holding the stiffened
    pose: the mission's ``look_gait``), then the press gait -- ``steered``: the first segment
    steered under the lever on the head's position every tick (nodes/inchworm/press.py, the
    mission's ``press`` step), else open loop. Also how far the head moved while it rose."""
    from dataclasses import replace

    from ..inchworm.gait import Gait
    from ..inchworm.navigate import ApproachParams, approach_move, head_error
    from ..inchworm.press import PressParams, SteeredPress, lateral_error_m
    from ..sim.inchworm import head_start_world

    sw = replace(rig.spec.switch, enabled=True, tip_offset_m=tuple(tip_offset_m))
    r2 = replace(rig, spec=replace(rig.spec, switch=sw))
    plant = _plant(r2, trailer=rig.spec.trailer.enabled, switch=True)
    arm = rig.arm
    gaits = {"forward": Gait(arm, rig.gait("forward"), period_s),
             "crawl": Gait(arm, rig.gait("crawl"), period_s), "left": Gait(arm, rig.gait("turn"), period_s),
             "right": Gait(arm, rig.gait("turn"), period_s, mirror=True)}
    look = Gait(arm, rig.gait("press-stiffened"), 1.0)
    _settle(plant, gaits["crawl"])
    # where the head must stand for the press: as in the press bench, 1 cm ahead of the lever's
    # tip and 5 cm under it
    goal = head_start_world(arm, r2) + np.asarray(sw.tip_offset_m) + np.array([0.01, 0.0, -0.05])
    moves: list[str] = []
    while len(moves) < 30:
        if look_s > 0:
            _hold(plant, look.setpoints_kpa(0.0), look_s)
        head, h = _head(plant)
        mv = approach_move(head[:2], h, goal[:2], ApproachParams(**SWITCH_APPROACH))
        moves.append(mv)
        if mv in ("arrived", "missed", "overshot"):
            break
        _cycle(plant, gaits[mv], rate_hz)
    head, h = _head(plant)
    along, lateral = head_error(head[:2], h, goal[:2])
    spec = rig.gait("press-stiffened" if stiffened else "press-relaxed")
    steer, aim_s = None, 0.0
    if steered:
        sp = SteeredPress(arm, Gait(arm, spec, press_period_s), PressParams())
        steer, aim_s = (sp, lambda: lateral_error_m(_head(plant)[0][:2], h, goal[:2])), sp.p.aim_s
    out = _press(plant, r2, spec, period_s=press_period_s, run_s=0.7 * press_period_s + aim_s,
                 rate_hz=rate_hz, steer=steer)
    top, _ = _head(plant)
    along1, lateral1 = head_error(top[:2], h, goal[:2])
    return {"start_tip_offset_m": list(tip_offset_m), "moves": moves, "cycles": len(moves) - 1,
            "arrived": moves[-1] == "arrived", "along_mm": round(along * 1e3, 1),
            "lateral_mm": round(lateral * 1e3, 1), "stiffened": stiffened, "steered": steered,
            "look_s": look_s,
            "raised_head_moved_mm": [round((along - along1) * 1e3, 1), round((lateral - lateral1) * 1e3, 1)],
            **out}


def _hold(plant, p_kpa: np.ndarray, s: float) -> None:
    plant.set_setpoints_kpa(p_kpa)
    plant.step(int(round(s / plant.params.tick_s)))


def run(args: argparse.Namespace) -> dict:
    from ..sim.inchworm import drag_test

    say = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    rig = load_inchworm(args.rig or deploy_dir() / "arms" / "inchworm.toml")
    fwd = rig.gait(args.gait)
    gaits = []
    for period in args.periods:
        for trailer in (True, False):
            r = run_gait(rig, fwd, period, args.cycles, trailer=trailer, rate_hz=args.rate_hz)
            say(f"[inchworm] {args.gait} {period} s, trailer {trailer}: {r['mm_per_cycle']} mm/cycle, "
                f"{r['mm_per_s']} mm/s, slip {r['slip_mm']} mm")
            gaits.append({"gait": args.gait, **r})
    for name in args.also:
        r = run_gait(rig, rig.gait(name), PAPER_CYCLE_S, args.cycles, trailer=True, rate_hz=args.rate_hz)
        say(f"[inchworm] {name} {PAPER_CYCLE_S} s, trailer True: {r['mm_per_cycle']} mm/cycle")
        gaits.append({"gait": name, **r})
    with_t = [g for g in gaits if g["trailer"] and g["gait"] == args.gait]
    best = max(with_t, key=lambda g: g["mm_per_s"])
    out: dict = {"gaits": gaits, "paper": {"cycle_s": PAPER_CYCLE_S, "mm_per_cycle": PAPER_MM_PER_CYCLE},
                 "best": {"cycle_s": best["cycle_s"], "mm_per_s": best["mm_per_s"]}}
    if args.turn_gait in rig.spec.gait:
        turns = {}
        for side, mirror in (("left", False), ("right", True)):
            r = run_gait(rig, rig.gait(args.turn_gait), PAPER_CYCLE_S, args.cycles, trailer=True,
                         mirror=mirror, rate_hz=args.rate_hz)
            say(f"[inchworm] turn {side}: {r['turn_deg_per_cycle']} deg/cycle, {r['mm_per_cycle']} mm/cycle")
            turns[side] = r
        out["turn_deg_per_cycle"] = turns["left"]["turn_deg_per_cycle"]
        out["turns"] = turns
    else:
        out["turn_deg_per_cycle"] = None
        out["not_run"] = {"turn": f"the rig has no gait {args.turn_gait!r}"}
    if not args.no_switch:
        out["switch"] = {}
        for name, stiff in (("stiffened", True), ("relaxed", False)):
            r = press_switch(rig, stiffened=stiff, rate_hz=args.rate_hz)
            say(f"[inchworm] switch {name}: {r['force_n']} N, flipped {r['flipped']}, "
                f"rear leg lift {r['rear_leg_lift_mm']} mm")
            out["switch"][name] = r
        out["switch"]["threshold_n"] = rig.spec.switch.threshold_n
        # the whole experiment: crawl up to a lightbox placed ahead, then press (stiffened)
        # (the press steered under the lever, stiffened and relaxed, and open loop stiffened)
        out["switch_after_approach"] = []
        for off in APPROACH_STARTS_M:
            for stiff, steered in ((True, True), (True, False), (False, True)):
                r = switch_mission(rig, stiffened=stiff, steered=steered, tip_offset_m=off,
                                   rate_hz=args.rate_hz)
                say(f"[inchworm] lever at {off} m: {r['moves']}, head {r['along_mm']} mm short, "
                    f"{r['lateral_mm']} mm to its left; press ({'stiffened' if stiff else 'relaxed'}, "
                    f"{'steered' if steered else 'open loop'}) {r['force_n']} N, flipped {r['flipped']}")
                out["switch_after_approach"].append(r)
    out["friction"] = drag_test(rig)
    out["friction_slow"] = drag_test(rig, speed_m_s=0.005)      # MuJoCo's soft friction, below its cone
    say(f"[inchworm] spike friction: {out['friction']}")
    return out

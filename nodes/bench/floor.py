"""``umarm bench floor``: what sets the step's steady-state floor, on the in-process harness.

The control bench's step at 0 kg / 110 kPa / gain 1 settles to ~2 mm RMS against the
simulator's truth (the paper: 0.85 mm on the real arm). This bench takes the loop apart on
simulated time (``nodes/bench/harness.py``: the real plant, pneumatics, bus model, Motive frames,
estimator, controller and IK), one case per VEMA valve band, chamber leak and mocap noise:

- ``closed``: the step as the control bench runs it (0.25 m, ``--step-s`` after it); steady RMS
  over the last second, against the truth and from the measured tool (the paper's metric);
- ``frozen``: the same system, then the controller's last setpoints held (the bus keeps
  refreshing them) for ``--frozen-s``: the tool's motion (std about its mean) with no control
  action at all. What moves it is the VEMAs themselves: each chamber leaks
  (``SimParams.leak_kg_s_pa``, fitted to the paper's endurance) until it is one band below its
  setpoint, then its valve refills it to the setpoint, so every chamber saw-tooths by the band
  on its own clock, and the pair differences -- the joint torques -- with them.

Medians over ``--seeds`` seeds per case. ``--protocol``:

- ``rest`` (the default, the 2026-12-24 table): 3 s at rest, then one step;
- ``bench``: as ``umarm bench control`` steps: hold home until the tool is within 3 mm (at most
  8 s), step, and again, ``--steps`` times in one system; ``closed`` is then the median of its
  steps. Integrator changes can read differently under the two (docs/control.md).

``--bands``, ``--leak`` and ``--noise`` replace the default cases by their product (``--noise``:
``default`` 0.2 mm and 1 mrad, ``no-orientation`` 0.2 mm only, ``none``).

JSON: ``{"protocol", "cases": [{"valve_band_kpa", "leak", "mocap_noise_m",
"mocap_noise_orientation_rad", "closed_steady_mm", "closed_steady_measured_mm",
"frozen_std_mm", "runs": [...]}]}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from ..arm.description import load_arm
from ..sim.params import SimParams
from .common import at_least_one, spread_mm
from .control import STEP_OFFSET_M, step_metrics
from .harness import Harness, HarnessParams

# (valve band kPa, leak on, mocap position noise m, orientation noise rad): the default, then one
# assumption off at a time
CASES = ((2.0, True, 0.0002, 0.001), (2.0, True, 0.0, 0.0), (2.0, False, 0.0002, 0.001),
         (2.0, False, 0.0, 0.0), (1.0, True, 0.0002, 0.001), (0.5, True, 0.0002, 0.001))
NOISE = {"default": (0.0002, 0.001), "no-orientation": (0.0002, 0.0), "none": (0.0, 0.0)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int, default=3, help="seeds per case (medians)")
    p.add_argument("--step-s", type=float, default=8.0, help="time after the step [s]")
    p.add_argument("--frozen-s", type=float, default=4.0, help="setpoints held for this long [s]")
    p.add_argument("--p-antg", type=float, default=110.0, help="co-contraction [kPa]")
    p.add_argument("--protocol", choices=["rest", "bench"], default="rest",
                   help="rest: 3 s at rest, one step; bench: as umarm bench control (home within "
                        "3 mm, step, --steps times)")
    p.add_argument("--steps", type=at_least_one, default=3, help="steps per system with --protocol bench")
    p.add_argument("--bands", type=float, nargs="+", default=None, help="VEMA bands [kPa]")
    p.add_argument("--leak", choices=["on", "off"], nargs="+", default=None)
    p.add_argument("--noise", choices=sorted(NOISE), nargs="+", default=None,
                   help="emulated Motive noise")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def one_run(band_kpa: float, leak: bool, noise_m: float, noise_rad: float, seed: int, *,
            p_antg_kpa: float = 110.0, step_s: float = 8.0, frozen_s: float = 4.0,
            protocol: str = "rest", steps: int = 3) -> dict:
    """One case, one seed: the closed-loop step (or ``steps`` of them, ``protocol`` "bench"), then
    the setpoints frozen. ``"steps"``: each step's figures; the run's are their medians."""
    arm = load_arm()
    base = SimParams()
    sim = dataclasses.replace(base, payload_kg=0.0, deadband_kpa=band_kpa,
                              leak_kg_s_pa=base.leak_kg_s_pa if leak else 0.0)
    hp = HarnessParams(seed=seed, noise_position_m=noise_m, noise_orientation_rad=noise_rad)
    h = Harness(arm, sim=sim, hp=hp, p_antg_kpa=p_antg_kpa)
    dist = float(np.linalg.norm(STEP_OFFSET_M))

    def step(target: np.ndarray) -> tuple[float | None, float, float]:
        rec = h.run(step_s, target=lambda t: target)
        t = np.asarray(rec.t) - rec.t[0]
        settle, steady = step_metrics(t, np.linalg.norm(np.asarray(rec.p_true) - target, axis=1), dist)
        _, steady_meas = step_metrics(t, np.linalg.norm(np.asarray(rec.p_meas) - target, axis=1), dist)
        return settle, steady, steady_meas

    if protocol == "rest":
        h.run(3.0)                                        # settle at rest
        target = h.plant.tool_position_m() + STEP_OFFSET_M
        each = [step(target)]
    else:
        h.run(0.5)                                        # the chain's first frames
        home = h.plant.tool_position_m().copy()
        target = home + STEP_OFFSET_M
        each = []
        for _ in range(steps):
            h.hold_until_within(home, 0.003, 8.0)
            each.append(step(target))
    h.hold_pressures(h.ctl.p_kpa)                          # the controller now only repeats itself
    h.run(0.5, target=lambda t: target)                   # the last correction lands
    rec = h.run(frozen_s, target=lambda t: target)
    frozen_std = spread_mm(rec.p_true)
    settled = [e[0] for e in each if e[0] is not None]
    return {"seed": seed, "settle_s": float(np.median(settled)) if settled else None,
            "closed_steady_mm": float(np.median([e[1] for e in each])),
            "closed_steady_measured_mm": float(np.median([e[2] for e in each])),
            "frozen_std_mm": frozen_std,
            "steps": [{"settle_s": a, "steady_mm": b, "steady_measured_mm": c} for a, b, c in each]}


def cases(args: argparse.Namespace) -> list[tuple[float, bool, float, float]]:
    """The default cases, or the product of ``--bands``, ``--leak`` and ``--noise``."""
    if args.bands is None and args.leak is None and args.noise is None:
        return list(CASES)
    return [(b, lk == "on", *NOISE[n]) for b in (args.bands or [2.0]) for lk in (args.leak or ["on"])
            for n in (args.noise or ["default"])]


def run(args: argparse.Namespace) -> dict:
    say = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    rows = []
    for band, leak, noise, noise_rad in cases(args):
        runs = [one_run(band, leak, noise, noise_rad, s, p_antg_kpa=args.p_antg, step_s=args.step_s,
                        frozen_s=args.frozen_s, protocol=args.protocol, steps=args.steps)
                for s in range(args.seeds)]
        # every step counts, as in the bench's rows (the rest protocol: one per run)
        closed = [st["steady_mm"] for r in runs for st in r["steps"]]
        closed_meas = [st["steady_measured_mm"] for r in runs for st in r["steps"]]
        row = {"valve_band_kpa": band, "leak": leak, "mocap_noise_m": noise,
               "mocap_noise_orientation_rad": noise_rad,
               "closed_steady_mm": float(np.median(closed)),
               "closed_steady_measured_mm": float(np.median(closed_meas)),
               "frozen_std_mm": float(np.median([r["frozen_std_mm"] for r in runs])), "runs": runs}
        say(f"band {band} kPa, leak {'on' if leak else 'off'}, noise {noise * 1e3:.1f} mm / "
            f"{noise_rad * 1e3:.1f} mrad: closed {row['closed_steady_mm']:.2f} mm (mocap "
            f"{row['closed_steady_measured_mm']:.2f}), frozen {row['frozen_std_mm']:.2f} mm")
        rows.append(row)
    return {"protocol": args.protocol, "steps": args.steps if args.protocol == "bench" else 1,
            "p_antg_kpa": args.p_antg, "step_s": args.step_s, "frozen_s": args.frozen_s,
            "seeds": args.seeds, "cases": rows}

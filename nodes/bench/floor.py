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

Medians over ``--seeds`` seeds per case. JSON: ``{"cases": [{"valve_band_kpa", "leak",
"mocap_noise_m", "closed_steady_mm", "closed_steady_measured_mm", "frozen_std_mm",
"runs": [...]}]}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from ..arm.description import load_arm
from ..sim.params import SimParams
from .control import STEP_OFFSET_M, step_metrics
from .harness import Harness, HarnessParams

# (valve band kPa, leak on, mocap position noise m): the default, then one assumption off at a time
CASES = ((2.0, True, 0.0002), (2.0, True, 0.0), (2.0, False, 0.0002), (2.0, False, 0.0),
         (1.0, True, 0.0002), (0.5, True, 0.0002))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int, default=3, help="seeds per case (medians)")
    p.add_argument("--step-s", type=float, default=8.0, help="time after the step [s]")
    p.add_argument("--frozen-s", type=float, default=4.0, help="setpoints held for this long [s]")
    p.add_argument("--p-antg", type=float, default=110.0, help="co-contraction [kPa]")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def one_run(band_kpa: float, leak: bool, noise_m: float, seed: int, *, p_antg_kpa: float = 110.0,
            step_s: float = 8.0, frozen_s: float = 4.0) -> dict:
    """One case, one seed: the closed-loop step, then the setpoints frozen."""
    arm = load_arm()
    base = SimParams()
    sim = dataclasses.replace(base, payload_kg=0.0, deadband_kpa=band_kpa,
                              leak_kg_s_pa=base.leak_kg_s_pa if leak else 0.0)
    hp = HarnessParams(seed=seed, noise_position_m=noise_m, noise_orientation_rad=5.0 * noise_m)
    h = Harness(arm, sim=sim, hp=hp, p_antg_kpa=p_antg_kpa)
    h.run(3.0)                                            # settle at rest
    target = h.plant.tool_position_m() + STEP_OFFSET_M
    rec = h.run(step_s, target=lambda t: target)
    t = np.asarray(rec.t) - rec.t[0]
    dist = float(np.linalg.norm(STEP_OFFSET_M))
    settle, steady = step_metrics(t, np.linalg.norm(np.asarray(rec.p_true) - target, axis=1), dist)
    _, steady_meas = step_metrics(t, np.linalg.norm(np.asarray(rec.p_meas) - target, axis=1), dist)
    held = h.ctl.p_kpa.copy()
    h.ctl.on_state = lambda *a, **k: held                  # the controller now only repeats itself
    h.run(0.5, target=lambda t: target)                   # the last correction lands
    rec = h.run(frozen_s, target=lambda t: target)
    p = np.asarray(rec.p_true)
    frozen_std = float(np.sqrt(np.sum(p.var(axis=0)))) * 1e3
    return {"seed": seed, "settle_s": settle, "closed_steady_mm": steady,
            "closed_steady_measured_mm": steady_meas, "frozen_std_mm": frozen_std}


def run(args: argparse.Namespace) -> dict:
    say = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    cases = []
    for band, leak, noise in CASES:
        runs = [one_run(band, leak, noise, s, p_antg_kpa=args.p_antg, step_s=args.step_s,
                        frozen_s=args.frozen_s) for s in range(args.seeds)]
        row = {"valve_band_kpa": band, "leak": leak, "mocap_noise_m": noise,
               **{k: float(np.median([r[k] for r in runs]))
                  for k in ("closed_steady_mm", "closed_steady_measured_mm", "frozen_std_mm")},
               "runs": runs}
        say(f"band {band} kPa, leak {'on' if leak else 'off'}, noise {noise * 1e3:.1f} mm: closed "
            f"{row['closed_steady_mm']:.2f} mm (mocap {row['closed_steady_measured_mm']:.2f}), "
            f"frozen {row['frozen_std_mm']:.2f} mm")
        cases.append(row)
    return {"p_antg_kpa": args.p_antg, "step_s": args.step_s, "frozen_s": args.frozen_s,
            "seeds": args.seeds, "cases": cases}

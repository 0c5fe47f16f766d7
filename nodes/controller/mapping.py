"""Controller output to antagonistic pair pressures (the paper's eq. 1, and the lab's mapping A).

Eq. 1: ``p_A = p_antg + k_p u``, ``p_B = p_antg - k_p u``, both clipped to [p_min, p_max];
A is the joint's ``act0`` (the one a positive output inflates). ``p_antg`` sets the joint's
stiffness: raising both sides together co-contracts the pair.

Mapping A of the lab code reaches the limits exactly at |u| = 1 on both sides:
``act0 = p0 + u (p_max - p0)``, ``act1 = p0 - u (p0 - p_min)`` for u > 0, mirrored for u < 0.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from .pid import clip


def pair_pressures_kpa(u: np.ndarray, p_antg_kpa: np.ndarray, k_p_kpa: np.ndarray | float,
                       p_min_kpa: np.ndarray | float, p_max_kpa: np.ndarray | float,
                       mode: Literal["paper", "lab"] = "paper") -> tuple[np.ndarray, np.ndarray]:
    """(p_act0, p_act1) per joint for outputs ``u`` in [-1, 1]."""
    u = clip(u, -1.0, 1.0)
    if mode == "paper":
        p_a = p_antg_kpa + k_p_kpa * u
        p_b = p_antg_kpa - k_p_kpa * u
    else:
        up = u > 0
        p_a = np.where(up, p_antg_kpa + u * (p_max_kpa - p_antg_kpa),
                       p_antg_kpa + u * (p_antg_kpa - p_min_kpa))
        p_b = np.where(up, p_antg_kpa - u * (p_antg_kpa - p_min_kpa),
                       p_antg_kpa - u * (p_max_kpa - p_antg_kpa))
    return clip(p_a, p_min_kpa, p_max_kpa), clip(p_b, p_min_kpa, p_max_kpa)


def actuator_pressures_kpa(u: np.ndarray, pairs: np.ndarray, n_actuators: int,
                           p_antg_kpa: np.ndarray, k_p_kpa: np.ndarray | float,
                           p_min_kpa: np.ndarray, p_max_kpa: np.ndarray,
                           mode: Literal["paper", "lab"] = "paper") -> np.ndarray:
    """All actuator setpoints from the joint outputs. ``pairs`` is (n_joints, 2) (act0, act1).

    ``p_min_kpa``/``p_max_kpa`` are per actuator; the per-joint window is taken from act0.
    """
    lo = np.maximum(p_min_kpa[pairs[:, 0]], p_min_kpa[pairs[:, 1]])
    hi = np.minimum(p_max_kpa[pairs[:, 0]], p_max_kpa[pairs[:, 1]])
    p_a, p_b = pair_pressures_kpa(u, p_antg_kpa, k_p_kpa, lo, hi, mode)
    out = np.empty(n_actuators)
    out[pairs[:, 0]] = p_a
    out[pairs[:, 1]] = p_b
    return out

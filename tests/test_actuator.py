"""The McKibben model: the lab's formula, never pushing, slack, inverses and derivatives."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nodes.arm import actuator as act

# segment 1 of the lab arm (hardware-facts section 1)
B, N, LBASE, FIT = 0.1304, 0.688, 0.1736, 0.0664
LMIN = B / math.sqrt(3.0)


def lab_force_n(p_pa, length_m, b=B, n=N):
    """The lab's form, negative when pulling."""
    return p_pa * (b**2 - 3.0 * length_m**2) / (4.0 * math.pi * n**2)


def test_tension_is_the_lab_formula_negated():
    """At the zero-pose active length and 15 psi the tension is minus the lab's force."""
    length = LBASE - FIT
    p_kpa = 103.4
    expected = -lab_force_n(p_kpa * 1e3, length)
    assert expected > 0
    assert act.tension_n(p_kpa, length, B, N) == pytest.approx(expected, rel=1e-12)


@settings(max_examples=300, deadline=None)
@given(p=st.floats(-100.0, 500.0), frac=st.floats(0.3, 1.3))
def test_never_pushes(p, frac):
    """Tension >= 0 for any pressure and length; 0 at or below full contraction or p <= 0."""
    length = frac * B
    f = act.tension_n(p, length, B, N)
    assert f >= 0.0
    if length <= LMIN or p <= 0.0:
        assert f == 0.0
    elif p > 1e-300:
        assert f > 0.0          # (a subnormal pressure, 5e-324 kPa, underflows to 0 N)


def test_slack_below_contracted_length_and_volume_held():
    lengths = np.linspace(0.5 * LMIN, LMIN, 7)
    assert np.all(act.tension_n(200.0, lengths, B, N) == 0.0)
    v = act.chamber_volume_m3(lengths, B, N)
    assert np.allclose(v, act.max_chamber_volume_m3(B, N))


def test_tension_is_virtual_work_of_the_volume():
    """F = -p dV/dL over the working range (the force and volume formulas agree)."""
    lengths = np.linspace(LMIN * 1.01, B * 0.99, 50)
    h = 1e-7
    dv = (act.chamber_volume_m3(lengths + h, B, N) - act.chamber_volume_m3(lengths - h, B, N)) / (2 * h)
    p_kpa = 150.0
    assert np.allclose(act.tension_n(p_kpa, lengths, B, N), -p_kpa * 1e3 * dv, rtol=1e-6)


def test_volume_grows_with_contraction():
    lengths = np.linspace(LMIN, B, 200)
    v = act.chamber_volume_m3(lengths, B, N)
    assert np.all(np.diff(v) < 0)
    assert v[-1] == pytest.approx(0.0, abs=1e-15)
    # a base-segment VEMA at its zero-pose length holds about 0.1 L
    assert act.chamber_volume_m3(LBASE - FIT, B, N) == pytest.approx(1.0e-4, rel=0.05)


@settings(max_examples=200, deadline=None)
@given(p=st.floats(0.1, 400.0), frac=st.floats(0.6, 1.2))
def test_pressure_for_tension_inverts_tension(p, frac):
    length = frac * B
    f = act.tension_n(p, length, B, N)
    back = act.pressure_for_tension_kpa(f, length, B, N)
    if length > LMIN * (1 + 1e-9):
        assert back == pytest.approx(p, rel=1e-9)
    else:
        assert f == 0.0 and back == 0.0


def test_pressure_for_tension_edge_cases():
    assert act.pressure_for_tension_kpa(10.0, 0.9 * LMIN, B, N) == math.inf
    assert act.pressure_for_tension_kpa(0.0, 0.1, B, N) == 0.0
    assert act.pressure_for_tension_kpa(-5.0, 0.1, B, N) == 0.0
    out = act.pressure_for_tension_kpa(np.array([10.0, 10.0]), np.array([0.9 * LMIN, 0.11]), B, N)
    assert out.shape == (2,) and out[0] == math.inf and np.isfinite(out[1])


def test_dtension_dlength_matches_finite_difference():
    lengths = np.linspace(LMIN * 1.02, B * 1.1, 40)
    h = 1e-7
    fd = (act.tension_n(120.0, lengths + h, B, N) - act.tension_n(120.0, lengths - h, B, N)) / (2 * h)
    assert np.allclose(act.dtension_dlength_n_m(120.0, lengths, B, N), fd, rtol=1e-5)
    assert act.dtension_dlength_n_m(120.0, 0.9 * LMIN, B, N) == 0.0


def test_arrays_of_the_arm(arm):
    mk = act.actuator_arrays(arm)
    n = arm.n_actuators
    for name in ("fibre_length_m", "turns", "active_length0_m", "anchor_distance0_m"):
        a = getattr(mk, name)
        assert a.shape == (n,) and not a.flags.writeable
    for a in arm.actuators:
        assert mk.anchor_distance0_m[a.index] == pytest.approx(np.linalg.norm(a.anchor_b_m - a.anchor_a_m))
        assert mk.active_length0_m[a.index] == pytest.approx(a.mckibben.length_base_m - a.mckibben.fitting_m)
    assert np.allclose(mk.active_length_m(mk.anchor_distance0_m), mk.active_length0_m)
    # every actuator is taut and pulling at q = 0
    assert np.all(mk.active_length0_m > mk.contracted_length_m)
    assert np.all(mk.tension_n(50.0, mk.active_length0_m) > 0)


def test_anchor_distances_at_zero_pose_batched(arm):
    mk = act.actuator_arrays(arm)
    frames = np.broadcast_to(arm.link_frames0, (2, 3) + arm.link_frames0.shape)
    d = act.anchor_distances_m(arm, frames)
    assert d.shape == (2, 3, arm.n_actuators)
    assert np.allclose(d, mk.anchor_distance0_m)

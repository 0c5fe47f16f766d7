"""The compliance model (Cx = J Cq Jᵀ), its statics, the stiffness planner and the
set_compliance mission step; the model against the simulator's force probe."""

import math

import mujoco  # noqa: F401  (imported here: the plant's import of it spawns a subprocess)
import numpy as np
import pytest

from nodes.arm.compliance import (
    ComplianceModel,
    joint_stiffness_nm_rad,
    pair_pressures_for_equilibrium,
    task_compliance_m_n,
)
from nodes.arm.description import load_arm
from nodes.arm.statics import ArmStatics
from nodes.arm.stiffness_plan import ComplianceGoal, StiffnessProblem, plan_stiffness, tangent_directions
from nodes.controller.feedforward import GravityFeedforward

ARM = load_arm()
RNG_SEED = 7


def _q(seed: int, scale: float = 0.15) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-scale, scale, ARM.n_joints)


def test_statics_moment_arms_are_the_derivatives_of_the_anchor_distances():
    # the first-order path takes the triple products, not the anchors' velocities
    st = ArmStatics(ARM)
    for seed in (2, 3):
        q = _q(seed, 0.4)
        post = st.posture(q)
        h = 1e-6
        fd = np.array([(st.posture(q + h * e).anchor_distance_m - st.posture(q - h * e).anchor_distance_m)
                       / (2 * h) for e in np.eye(ARM.n_joints)])
        assert np.allclose(post.dd_dq_m, fd, atol=1e-9), np.abs(post.dd_dq_m - fd).max()
        assert np.abs(post.dd_dq_m).max() > 1e-3


def test_statics_second_order_terms_are_the_derivatives_of_the_first():
    st = ArmStatics(ARM)
    q = _q(1)
    post = st.posture(q, second_order=True)
    h = 1e-6
    for k in (0, 5, 11):
        e = np.zeros(ARM.n_joints)
        e[k] = h
        a, b = st.posture(q + e), st.posture(q - e)
        assert np.allclose((a.dd_dq_m - b.dd_dq_m) / (2 * h), post.d2d_dq2_m[:, k, :], atol=1e-8)
        assert np.allclose(-(a.tau_grav_nm - b.tau_grav_nm) / (2 * h), post.K_grav_nm_rad[:, k], atol=1e-6)


def test_joint_stiffness_is_minus_the_derivative_of_the_feedforwards_torques():
    """The model and the feedforward share one geometry: K_q is exactly -d(tau_act + tau_g)/dq of
    the feedforward's own M C p and tau_g, at fixed pressures."""
    m, ff = ComplianceModel(ARM), GravityFeedforward(ARM)
    q = _q(2)
    p = np.random.default_rng(3).uniform(20, 200, ARM.n_actuators)
    K = joint_stiffness_nm_rad(m.posture(q), p)
    h, Kn = 1e-6, np.zeros_like(K)
    for k in range(ARM.n_joints):
        e = np.zeros(ARM.n_joints)
        e[k] = h
        (MCa, ga, _), (MCb, gb, _) = ff.terms(q + e), ff.terms(q - e)
        Kn[:, k] = -((MCa @ p + ga) - (MCb @ p + gb)) / (2 * h)
    assert np.allclose(K, Kn, atol=1e-5 * np.abs(K).max())
    assert np.allclose(K, K.T)
    assert np.linalg.eigvalsh(K)[0] > 0          # a hanging arm at these pressures is stable


def test_co_contraction_stiffens_and_the_spine_is_rigid():
    m = ComplianceModel(ARM)
    post = m.posture(np.zeros(ARM.n_joints))
    soft = task_compliance_m_n(post, np.full(ARM.n_actuators, 40.0))
    stiff = task_compliance_m_n(post, np.full(ARM.n_actuators, 200.0))
    assert stiff[0, 0] < 0.5 * soft[0, 0]
    lam = np.linalg.eigvalsh(soft)
    assert lam[0] < 1e-3 * lam[1]                # along the hanging spine: geometry, not air
    with pytest.raises(ValueError, match="dead volume"):
        task_compliance_m_n(post, np.full(ARM.n_actuators, 40.0), "closed")
    with pytest.raises(ValueError, match="regulated"):
        task_compliance_m_n(post, np.full(ARM.n_actuators, 40.0), "sealed")


def test_equilibrium_pressures_balance_gravity():
    m = ComplianceModel(ARM)
    q = _q(4)
    post = m.posture(q)
    p, delta = pair_pressures_for_equilibrium(post, ARM.pairs, np.full(ARM.n_joints, 120.0))
    assert np.allclose(post.MC_nm_kpa @ p + post.tau_grav_nm, 0.0, atol=1e-9)
    assert np.allclose(p[ARM.pairs[:, 0]] + p[ARM.pairs[:, 1]], 240.0)
    assert np.all(np.abs(delta) > 0)


# --- the planner ------------------------------------------------------------------------------------

def test_planner_gradient_matches_finite_differences():
    m = ComplianceModel(ARM)
    q = _q(5)
    post = m.posture(q)
    rng = np.random.default_rng(6)
    for goal in (ComplianceGoal("soft", (1.0, 0.3, 0.0), 3.0), ComplianceGoal("stiff", (0.2, 1.0, 0.1), 2.0),
                 ComplianceGoal("target", target_m_n=tuple(map(tuple, np.diag([0.03, 0.015, 1e-4]))))):
        prob = StiffnessProblem(post, ARM.pairs, ARM.p_min_kpa, ARM.p_max_kpa, goal,
                                a_ref_kpa=np.full(ARM.n_joints, 100.0))
        a = rng.uniform(60, 200, ARM.n_joints)
        r, J = prob.residuals(a)
        h = 1e-4
        for j in (0, 3, 7):
            e = np.zeros(ARM.n_joints)
            e[j] = h
            num = (prob.residuals(a + e, jacobian=False) - prob.residuals(a - e, jacobian=False)) / (2 * h)
            assert np.allclose(num, J[:, j], atol=1e-6, rtol=1e-4), (goal.mode, j)


@pytest.mark.parametrize("mode", ["soft", "stiff"])
def test_planner_meets_a_reachable_ratio_within_the_window(mode):
    m = ComplianceModel(ARM)
    rng = np.random.default_rng(RNG_SEED)
    for i in range(6):
        q = _q(10 + i)
        d = rng.normal(size=3)
        d[2] *= 0.2
        plan = plan_stiffness(m, q, ComplianceGoal(mode, tuple(d), 2.5))
        assert plan.ratio_achieved == pytest.approx(2.5, rel=0.03)
        assert plan.feasible
        post = m.posture(q)
        # what the plan claims is what the model says of its pressures, which hold the posture
        assert np.allclose(task_compliance_m_n(post, plan.p_kpa), plan.Cx_m_n, rtol=1e-6, atol=1e-12)
        assert np.allclose(post.MC_nm_kpa @ plan.p_kpa + post.tau_grav_nm, 0.0, atol=1e-6)
        lo = np.maximum(ARM.p_min_kpa[ARM.pairs[:, 0]], ARM.p_min_kpa[ARM.pairs[:, 1]])
        assert np.all(plan.p_antg_kpa >= lo)


def test_planner_reports_an_unreachable_ratio_honestly():
    m = ComplianceModel(ARM)
    plan = plan_stiffness(m, _q(20), ComplianceGoal("soft", (1.0, 0.0, 0.0), 1000.0))
    assert 1.5 < plan.ratio_achieved < 100.0
    assert plan.feasible


def test_goals_are_checked():
    with pytest.raises(ValueError, match="direction"):
        ComplianceGoal("soft", (0.0, 0.0, 0.0), 2.0)
    with pytest.raises(ValueError, match="direction"):
        ComplianceGoal("soft", (math.nan, 0.0, 1.0), 2.0)
    with pytest.raises(ValueError, match=">= 1"):
        ComplianceGoal("stiff", (1.0, 0.0, 0.0), 0.5)
    with pytest.raises(ValueError, match="positive-definite"):
        ComplianceGoal("target", target_m_n=((1.0, 0, 0), (0, -1.0, 0), (0, 0, 1.0)))
    J = ComplianceModel(ARM).posture(np.zeros(ARM.n_joints)).J_m_rad
    with pytest.raises(ValueError, match="spine"):
        tangent_directions(J, (0.0, 0.05, 1.0))


# --- the mission step -----------------------------------------------------------------------------

def _mission(tmp_path, body: str):
    from nodes.mission.mission import load_mission

    f = tmp_path / "m.toml"
    f.write_text('name = "m"\n' + body)
    return load_mission(f, n_joints=ARM.n_joints)


def test_set_compliance_step_is_validated(tmp_path):
    from nodes.mission.mission import MissionError

    with pytest.raises(MissionError, match=r"step\[1\].*exactly one"):
        _mission(tmp_path, '[[step]]\nkind = "set_compliance"\nsoft = [1.0, 0, 0]\nstiff = [0, 1.0, 0]\n')
    with pytest.raises(MissionError, match=r"step\[1\].*exactly one"):
        _mission(tmp_path, '[[step]]\nkind = "set_compliance"\n')
    with pytest.raises(MissionError, match=r"step\[1\]\.soft.*non-zero"):
        _mission(tmp_path, '[[step]]\nkind = "set_compliance"\nsoft = [0.0, 0, 0]\n')
    with pytest.raises(MissionError, match=r"step\[1\]\.ratio"):
        _mission(tmp_path, '[[step]]\nkind = "set_compliance"\nsoft = [1.0, 0, 0]\nratio = 0.5\n')
    with pytest.raises(MissionError, match=r"step\[1\]\.compliance_m_n"):
        _mission(tmp_path, '[[step]]\nkind = "set_compliance"\n'
                 'compliance_m_n = [[1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]]\n')


def test_set_compliance_step_plans_at_the_measured_posture(tmp_path):
    from nodes.mission.runner import MissionRunner

    m = _mission(tmp_path, '[[step]]\nkind = "set_compliance"\nstiff = [0.0, 1.0, 0.0]\nratio = 2.0\n'
                 'settle_s = 0.2\n[[step]]\nkind = "wait"\nduration_s = 0.1\n')
    model = ComplianceModel(ARM)
    seen = []

    def planner(q, goal, a0, a_min):
        seen.append(q.copy())
        assert a_min == 40.0                        # the step's default floor
        return plan_stiffness(model, q, goal, p_antg0_kpa=a0, p_antg_min_kpa=a_min)

    r = MissionRunner(m, n_joints=ARM.n_joints, planner=planner)
    q = _q(30, 0.1)
    r.q_rad = q
    out = r.start(0.0, np.zeros(3))
    assert out.stiffness_kpa is not None and out.stiffness_kpa.shape == (ARM.n_joints,)
    assert np.array_equal(seen[0], q)
    t = 0.0
    while not r.finished and t < 5.0:
        t += 0.05
        r.tick(t)
    assert r.state == "done", r.message
    rec = r.public_results()[0]
    assert rec["ratio_achieved"] == pytest.approx(2.0, rel=0.03)
    assert min(rec["p_antg_kpa"]) >= 40.0 - 1e-6
    assert rec["plan_ms"] > 0


def test_set_compliance_step_fails_without_a_posture(tmp_path):
    from nodes.mission.runner import MissionRunner

    m = _mission(tmp_path, '[[step]]\nkind = "set_compliance"\nsoft = [1.0, 0.0, 0.0]\n')
    r = MissionRunner(m, n_joints=ARM.n_joints, planner=lambda q, g, a0, a_min: None)
    r.start(0.0, np.zeros(3))
    r.tick(0.1)
    assert r.state == "failed" and "state/joints" in r.message


# --- against the simulator's probe -----------------------------------------------------------------

def test_model_predicts_the_plants_compliance():
    """One random posture: the tangent-plane principal compliances against the probe, closed
    chambers (no leak: the valves never reopen) within 2 %, regulated (the default plant)
    within 15 % (the chambers wander inside the valves' 2 kPa band)."""
    from nodes.bench.compliance import _random_pressures, measured_compliance_m_n
    from nodes.sim.params import SimParams
    from nodes.sim.plant import Plant

    rng = np.random.default_rng(3)
    p = _random_pressures(ARM, rng)
    for leak, mode, tol in ((False, "closed", 0.02), (True, "regulated", 0.15)):
        sim = SimParams() if leak else SimParams(leak_kg_s_pa=0.0)
        plant = Plant(ARM, sim)
        model = ComplianceModel(ARM, dead_volume_m3=sim.dead_volume_m3, p_atm_kpa=sim.p_atm_kpa)
        plant.reset(p_kpa=p)
        plant.run_for(3.0)
        Cx = task_compliance_m_n(model.posture(plant.q_rad()), p, mode)
        lam, V = np.linalg.eigh(Cx)
        for k in (1, 2):
            meas = measured_compliance_m_n(plant, V[:, k], float(np.clip(0.005 / lam[k], 0.2, 5.0)),
                                           settle_s=1.5, mean_s=2.0 if leak else 0.2)
            assert meas == pytest.approx(lam[k], rel=tol), (mode, k)

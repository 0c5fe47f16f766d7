"""A model-based joint observer: the joints predicted from the commanded outputs, corrected by
the measured angles (a steady-state Kalman filter), in place of the low-pass filters.

The low-pass filters trade lag for smoothing: at the loop's frequencies their lag costs what
their smoothing gains (docs/control.md). A model that knows what the controller commanded
predicts the arm's answer, so the measurement only has to correct the prediction's error, and
the velocity is the model's, not a noisy difference. The model, linear about the rest posture
(q = 0) at the joints' co-contraction:

    M ddq = B ue - K q - C dq + d           [N m]
    due/dt = (u - ue) / valve_lag_s          (the valves and chambers follow the command late)
    dd/dt = w                                (a torque bias: gravity and the co-contraction's
                                              offset, the payload, the linearisation's error)

``M`` the arm's mass matrix (from the arm description, as the simulator's), ``K`` the compliance
model's joint stiffness (nodes/arm/compliance.py), ``B`` the torque per unit of controller
output (the paper's mapping: ``p_A = p_antg + k_p u``, ``p_B = p_antg - k_p u``), ``C`` the
braids' and hinges' damping (the simulator's model of it). What it leaves out goes into the
process noise: each valve's saw-tooth through its band (the accel noise) and the slow bias (the
bias noise). State
x = (q, dq, ue, d), 4 n. The gain is the stationary one at the frame period, solved once per
co-contraction; a step ``k`` frames late predicts ``k`` times. Pure numpy in the loop: one
(4n, 4n) product per predicted frame and one (4n, n) per correction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..arm.description import ArmDescription
from ..config import positive


@dataclass(frozen=True)
class ObserverParams:
    """``[nodes.controller.params.observer]``. Angles [rad], times [s], torques [N m]."""

    enabled: bool = False
    # the estimator's frame period, the filter's step: 120 Hz Motive
    frame_dt_s: float = field(default=1.0 / 120.0, metadata={"check": positive})
    # per-joint noise of the measured angles (docs/estimator.md: ~1-1.5 mrad from Motive)
    q_noise_rad: float = field(default=1.5e-3, metadata={"check": positive})
    # unmodelled joint acceleration (white, spectral density^0.5) [rad/s^2/sqrt(Hz)]
    accel_noise: float = field(default=3.0, metadata={"check": positive})
    # the torque bias's random walk [N m/sqrt(s)]
    bias_noise: float = field(default=0.5, metadata={"check": positive})
    # the damping the model assumes: the braids' friction (tension x (1 + c dL/dt), so a damping
    # c F on each actuator's line [s/m]) and the hinges' own [N m s/rad]; the simulator's values
    braid_damping_s_m: float = field(default=1.5, metadata={"check": positive})
    joint_damping_nm_s: float = field(default=0.02, metadata={"check": positive})
    valve_lag_s: float = field(default=0.03, metadata={"check": positive})


def mass_matrix(arm: ArmDescription, payload_kg: float | None = None) -> np.ndarray:
    """The arm's joint-space mass matrix at q = 0 [kg m^2], from the same description as the
    simulator's (nodes/arm/mjcf.py)."""
    import mujoco

    from ..arm.mjcf import build_spec

    model = build_spec(arm, mount=True, payload_kg=payload_kg, tendons=False, visual=False).compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    n = arm.n_joints
    return full[:n, :n]


def discrete_model(M: np.ndarray, K: np.ndarray, C: np.ndarray, B: np.ndarray, lag_s: float,
                   dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(Ad, Bd) of the state (q, dq, ue, d) with input u, zero-order hold over ``dt_s``."""
    from scipy.linalg import expm

    n = M.shape[0]
    Minv = np.linalg.inv(M)
    A = np.zeros((4 * n, 4 * n))
    eye = np.eye(n)
    A[:n, n:2 * n] = eye
    A[n:2 * n, :n] = -Minv @ K
    A[n:2 * n, n:2 * n] = -Minv @ C
    A[n:2 * n, 2 * n:3 * n] = Minv @ B
    A[n:2 * n, 3 * n:] = Minv
    A[2 * n:3 * n, 2 * n:3 * n] = -eye / lag_s
    Bc = np.zeros((4 * n, n))
    Bc[2 * n:3 * n] = eye / lag_s
    aug = np.zeros((5 * n, 5 * n))
    aug[:4 * n, :4 * n] = A
    aug[:4 * n, 4 * n:] = Bc
    E = expm(aug * dt_s)
    return E[:4 * n, :4 * n], E[:4 * n, 4 * n:]


def stationary_gain(Ad: np.ndarray, n: int, p: ObserverParams, M: np.ndarray) -> np.ndarray:
    """The stationary Kalman gain (4n, n) for measuring q, as a correction of the prediction."""
    from scipy.linalg import solve_discrete_are

    dt = p.frame_dt_s
    Q = np.zeros((4 * n, 4 * n))
    Q[n:2 * n, n:2 * n] = np.eye(n) * p.accel_noise ** 2 * dt
    Q[3 * n:, 3 * n:] = np.eye(n) * p.bias_noise ** 2 * dt
    # a little on every state keeps the Riccati equation well posed
    Q += np.eye(4 * n) * 1e-12
    H = np.zeros((n, 4 * n))
    H[:, :n] = np.eye(n)
    R = np.eye(n) * p.q_noise_rad ** 2
    P = solve_discrete_are(Ad.T, H.T, Q, R)
    S = H @ P @ H.T + R
    return P @ H.T @ np.linalg.inv(S)


class JointObserver:
    """The observer of one arm: :meth:`start` at a measured state, then :meth:`update` per frame
    with the output that was in force since the last one."""

    def __init__(self, arm: ArmDescription, params: ObserverParams, M: np.ndarray,
                 stiffness_damping, torque_per_u_nm: np.ndarray) -> None:
        """``stiffness_damping(p_antg_kpa per joint) -> (K, C)``, each (n, n) [N m/rad],
        [N m s/rad]; ``torque_per_u_nm`` (n, n) B."""
        self.p = params
        self.n = arm.n_joints
        self.M = M
        self.B = torque_per_u_nm
        self.model_fn = stiffness_damping
        self.x = np.zeros(4 * self.n)
        self.started = False
        self.set_stiffness(np.array(arm.p_antg_kpa, dtype=float))

    def set_stiffness(self, p_antg_kpa: np.ndarray) -> None:
        """A new co-contraction: a new K, so a new model and gain; the bias keeps the
        equilibrium where it was."""
        K, C = self.model_fn(p_antg_kpa)
        if self.started:
            n = self.n
            self.x[3 * n:] += (K - self.K) @ self.x[:n]
        self.K = K
        self.Ad, self.Bd = discrete_model(self.M, K, C, self.B, self.p.valve_lag_s, self.p.frame_dt_s)
        self.L = stationary_gain(self.Ad, self.n, self.p, self.M)

    def start(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, u: np.ndarray) -> None:
        """At rest in equilibrium with output ``u``: the bias is what holds ``q`` there."""
        n = self.n
        q = np.asarray(q_rad, dtype=float)
        self.x[:n] = q
        self.x[n:2 * n] = dq_rad_s
        self.x[2 * n:3 * n] = u
        self.x[3 * n:] = self.K @ q - self.B @ u
        self.started = True

    def update(self, q_rad: np.ndarray, valid: np.ndarray | None, u_applied: np.ndarray,
               dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Predict over ``dt_s`` with ``u_applied``, correct with the valid joints' angles
        (None: all valid); the estimated (q, dq)."""
        n = self.n
        k = max(1, int(round(dt_s / self.p.frame_dt_s))) if dt_s > 0 else 0
        bu = self.Bd @ u_applied
        for _ in range(k):
            self.x = self.Ad @ self.x + bu
        innov = np.asarray(q_rad, dtype=float) - self.x[:n]
        if valid is not None:
            innov = np.where(valid, innov, 0.0)
        self.x += self.L @ innov
        return self.x[:n].copy(), self.x[n:2 * n].copy()


def build_observer(arm: ArmDescription, params: ObserverParams, *, payload_kg: float | None = None,
                   mount_rpy_rad=None) -> JointObserver:
    """The observer from the arm description, with the profile's payload and mount (the
    feedforward's): M, and K and B at the rest posture."""
    from ..arm.actuator import tension_per_kpa_n
    from ..arm.compliance import ComplianceModel, joint_stiffness_nm_rad

    cm = ComplianceModel(arm, payload_kg=payload_kg, mount_rpy_rad=mount_rpy_rad)
    q0 = np.zeros(arm.n_joints)
    post = cm.posture(q0)
    st = cm.statics.posture(q0)
    g = st.dd_dq_m                                                        # (n, na)
    c = tension_per_kpa_n(cm.mck.active_length_m(st.anchor_distance_m), cm.mck.fibre_length_m,
                          cm.mck.turns)                                   # [N/kPa]
    pairs = arm.pairs
    k_p = np.broadcast_to(np.asarray(arm.spec.actuation.k_p_kpa, dtype=float), (arm.n_joints,))
    B = (post.MC_nm_kpa[:, pairs[:, 0]] - post.MC_nm_kpa[:, pairs[:, 1]]) * k_p[None, :]

    def K_C(p_antg_kpa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p_kpa = np.zeros(arm.n_actuators)
        p_kpa[pairs[:, 0]] = p_antg_kpa
        p_kpa[pairs[:, 1]] = p_antg_kpa
        C = (params.braid_damping_s_m * (g * (c * p_kpa)[None, :]) @ g.T
             + params.joint_damping_nm_s * np.eye(arm.n_joints))
        return joint_stiffness_nm_rad(post, p_kpa), C

    return JointObserver(arm, params, mass_matrix(arm, payload_kg), K_C, B)

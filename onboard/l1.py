"""L1 adaptation on the base wrench and the joint servos (paper section "L1 Online Adaptation").

A state predictor runs the nominal model with the current disturbance estimate; the
prediction error drives a piecewise-constant adaptation law; low-pass filters set the
bandwidth. Two corrections to the paper's equations (derived in tests/test_l1.py):

- units: -(e^{A dt} - I)^-1 A e^{A dt} (x_hat - x) is an acceleration; the wrench estimate is
  M times it (the joint estimate is beta times it);
- sign: with the estimate entering the predictor as "+ sigma", it converges to +tau_ext, so
  the compensated command is tau* = tau_mpc - tau_hat and theta* = theta_cmd - d_hat (adding
  it, as printed, doubles the disturbance).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from flyinghand.onboard.controller import Controller, ControlOutput, Reference
from flyinghand.onboard.estimator import StateEstimate
from flyinghand.shared.kinematics import arm_mass_moment
from flyinghand.shared.rotations import Array, cross3
from flyinghand.shared.vehicle import GRAVITY, VehicleParams


@dataclass(frozen=True)
class L1Config:
    a_v: float = -5.0
    """Predictor gain on linear velocity (1/s, Hurwitz)."""
    a_w: float = -10.0
    """Predictor gain on angular velocity (1/s)."""
    a_theta: float = -3.0
    """Predictor gain on joint angles (1/s)."""
    force_cutoff: float = 20.0
    """Force filter cutoff (rad/s)."""
    torque_cutoffs: tuple[float, float] = (5.0, 15.0)
    """Two cascaded first-order torque filters (rad/s)."""
    joint_cutoff: float = 1.0
    """Joint filter cutoff (rad/s). The servos lag their first-order model (link dynamics,
    backlash); at 10 rad/s the joint loop fought the MPC and diverged, at 1-2 rad/s it removes
    the sag and offsets."""
    max_force: float = 20.0
    """Clamp of the force estimate (N): a runaway estimate must not fly the vehicle."""
    max_torque: float = 6.0
    max_joint: float = 0.2
    actuator_lag: bool = True
    """Run the predictor on the wrench as the rotors deliver it (first-order lag with the
    rotor time constant, identified on a thrust stand). Without it the predictor blames the
    lag on a disturbance and the force loop oscillates at ~5 Hz and grows."""
    base: bool = True
    """Adapt on the base wrench."""
    joints: bool = True
    """Adapt on the joint servos."""


def _gain(a: float, dt: float) -> float:
    """-(e^{a dt} - 1)^-1 a e^{a dt}: the piecewise-constant adaptation gain (1/s)."""
    e = np.exp(a * dt)
    return -a * e / (e - 1.0)


def pushback(force_W: Array, axis: Array) -> float:
    """An external force's component pointing back along ``axis`` (N; > 0: it pushes a tool
    on that axis back towards the vehicle)."""
    return -float(force_W @ axis)


def _lpf(y: Array, u: Array, cutoff: float, dt: float) -> Array:
    return y + (1.0 - np.exp(-cutoff * dt)) * (u - y)


@dataclass
class L1State:
    v_hat: Array = field(default_factory=lambda: np.zeros(3))
    w_hat: Array = field(default_factory=lambda: np.zeros(3))
    theta_hat: Array = field(default_factory=lambda: np.zeros(4))
    force_W: Array = field(default_factory=lambda: np.zeros(3))
    """Filtered force estimate, world frame (N)."""
    torque_B: Array = field(default_factory=lambda: np.zeros(3))
    torque_stage1: Array = field(default_factory=lambda: np.zeros(3))
    d_theta: Array = field(default_factory=lambda: np.zeros(4))
    """Filtered joint disturbance estimate (rad)."""
    wrench_delivered: Array | None = None
    """The predictor's model of the wrench the rotors produce (body frame)."""


class L1Adaptation:
    def __init__(self, params: VehicleParams, config: L1Config = L1Config()) -> None:
        self.params = params
        self.config = config
        self.m = params.total_mass
        self.J = np.diag(params.base.inertia_diag)
        self.J_inv = np.linalg.inv(self.J)
        self.beta = np.array(params.arm.servo_time_constant)
        self.s = L1State()
        self.pushback_cap: tuple[Array, float] | None = None
        """(tool axis, N): the largest force the estimate may hold pointing back along the
        axis, while a contact is latched (``onboard/contact.py``); None: no cap."""

    def reset(self, est: StateEstimate) -> None:
        self.s = L1State(
            v_hat=est.base_lin_vel.copy(), w_hat=est.base_ang_vel.copy(), theta_hat=est.theta.copy()
        )

    def adapt(self, est: StateEstimate, dt: float) -> None:
        """Update the estimates from the prediction error at this measurement."""
        c, s = self.config, self.s
        if c.base:
            sig_f = self.m * _gain(c.a_v, dt) * (s.v_hat - est.base_lin_vel)
            sig_t = self.J @ (_gain(c.a_w, dt) * (s.w_hat - est.base_ang_vel))
            s.force_W = np.clip(
                _lpf(s.force_W, sig_f, c.force_cutoff, dt), -c.max_force, c.max_force
            )
            if self.pushback_cap is not None:
                axis, most = self.pushback_cap
                push = pushback(s.force_W, axis)
                if push > most:
                    s.force_W = s.force_W + (push - most) * axis
            s.torque_stage1 = _lpf(s.torque_stage1, sig_t, c.torque_cutoffs[0], dt)
            s.torque_B = np.clip(
                _lpf(s.torque_B, s.torque_stage1, c.torque_cutoffs[1], dt),
                -c.max_torque,
                c.max_torque,
            )
        if c.joints:
            sig_d = self.beta * _gain(c.a_theta, dt) * (s.theta_hat - est.theta)
            s.d_theta = np.clip(
                _lpf(s.d_theta, sig_d, c.joint_cutoff, dt), -c.max_joint, c.max_joint
            )

    def compensate(self, wrench_B: Array, theta_cmd: Array, R: Array) -> tuple[Array, Array]:
        """tau* = tau - tau_hat, theta* = theta_cmd - d_hat (the corrected sign)."""
        s = self.s
        force = wrench_B[:3] - R.T @ s.force_W
        torque = wrench_B[3:] - s.torque_B
        return np.concatenate([force, torque]), theta_cmd - s.d_theta

    def predict(self, est: StateEstimate, wrench_B: Array, theta_cmd: Array, dt: float) -> None:
        """Advance the predictor one period under the applied (compensated) commands."""
        c, s = self.config, self.s
        if c.actuator_lag:
            if s.wrench_delivered is None:
                s.wrench_delivered = wrench_B.copy()
            tau = self.params.rotors.time_constant
            s.wrench_delivered = _lpf(s.wrench_delivered, wrench_B, 1.0 / tau, dt)
            wrench_B = s.wrench_delivered
        R = est.base_R
        g_B = R.T @ np.array([0.0, 0.0, -GRAVITY])
        a = (R @ wrench_B[:3] + s.force_W) / self.m - np.array([0.0, 0.0, GRAVITY])
        s.v_hat = s.v_hat + dt * (a + c.a_v * (s.v_hat - est.base_lin_vel))
        w = est.base_ang_vel
        tau_arm = cross3(arm_mass_moment(self.params.arm, est.theta), g_B)
        alpha = self.J_inv @ (wrench_B[3:] + tau_arm + s.torque_B - cross3(w, self.J @ w))
        s.w_hat = s.w_hat + dt * (alpha + c.a_w * (s.w_hat - w))
        th_dot = (theta_cmd + s.d_theta - s.theta_hat) / self.beta
        s.theta_hat = s.theta_hat + dt * (th_dot + c.a_theta * (s.theta_hat - est.theta))


MIN_DT = 0.002
"""Shortest interval (s) between measurements the adaptation law is run on."""


class L1Controller(Controller):
    """Wraps a controller with L1 adaptation: the paper's "full" controller around the MPC."""

    def __init__(self, inner: Controller, l1: L1Adaptation) -> None:
        self.inner = inner
        self.l1 = l1
        self.name = f"{inner.name}+l1"
        self._initialised = False

    def reset(self, estimate: StateEstimate) -> None:
        self.inner.reset(estimate)
        self.l1.reset(estimate)
        self._initialised = True

    def compute(self, estimate: StateEstimate, reference: Reference, dt: float) -> ControlOutput:
        if not self._initialised:
            self.reset(estimate)
        # The law assumes a sampling period: catch-up ticks microseconds apart (realtime, after
        # a stall) carry no new information and would make its gain ~1/dt explode.
        adapt = dt >= MIN_DT
        if adapt:
            self.l1.adapt(estimate, dt)
        out = self.inner.compute(estimate, reference, dt)
        wrench, theta_cmd = self.l1.compensate(out.wrench, out.theta_cmd, estimate.base_R)
        self.l1.predict(estimate, wrench, theta_cmd, max(dt, 0.0))
        s = self.l1.s
        return ControlOutput(
            wrench=wrench,
            theta_cmd=theta_cmd,
            predicted_ee=out.predicted_ee,
            status=out.status,
            l1_wrench=np.concatenate([estimate.base_R.T @ s.force_W, s.torque_B]),
            l1_joint=s.d_theta.copy(),
            lin_ms=out.lin_ms,
            qp_ms=out.qp_ms,
            iterations=out.iterations,
        )

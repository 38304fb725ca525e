"""The paper's "w.o. MPC" baseline: cascaded PID on the base plus arm inverse kinematics.

The base is flown level (yaw from the EE target) to the pose that puts the EE on target with
the arm at theta_ref; the arm's IK, solved from the *measured* base pose, takes up whatever
base error remains. Arm reactions and model mismatch are left to the integrators. It is a
real controller and the ablation baseline of Experiment I.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from flyinghand.onboard.controller import Controller, ControlOutput, Reference
from flyinghand.onboard.estimator import StateEstimate
from flyinghand.onboard.ik import solve_ik
from flyinghand.shared.kinematics import arm_fk
from flyinghand.shared.rotations import Array, cross3, rot_z, rotation_error, yaw_of
from flyinghand.shared.vehicle import GRAVITY, VehicleParams


@dataclass(frozen=True)
class PIDGains:
    kp_pos: tuple[float, float, float] = (2.6, 2.6, 2.6)
    """Position -> velocity (1/s)."""
    kp_vel: tuple[float, float, float] = (5.0, 5.0, 5.0)
    """Velocity error -> acceleration (1/s)."""
    ki_vel: tuple[float, float, float] = (3.0, 3.0, 3.0)
    """Integral of velocity error -> acceleration (1/s^2)."""
    max_vel: float = 1.5
    max_acc: float = 6.0
    kp_att: tuple[float, float, float] = (10.0, 10.0, 5.0)
    """Attitude error -> body rate (1/s)."""
    kp_rate: tuple[float, float, float] = (30.0, 30.0, 12.0)
    """Rate error -> angular acceleration (1/s)."""
    ki_rate: tuple[float, float, float] = (30.0, 30.0, 6.0)
    max_rate: float = 2.5
    integral_limit_acc: float = 4.0
    integral_limit_ang: float = 30.0
    ki_ee: float = 1.5
    """Integral of the EE position error (FK of measured joints) fed into the IK target (1/s):
    takes out servo sag and backlash offsets the IK cannot see."""
    integral_limit_ee: float = 0.05
    arm_correction_limit: float = 0.12
    """The arm only corrects the base's error: the IK target stays within this distance of
    where theta_ref would put the EE (m). Without it, IK slings the arm at far targets and the
    reaction throws the base."""


class BaselineController(Controller):
    name = "baseline"

    def __init__(self, params: VehicleParams, gains: PIDGains = PIDGains()) -> None:
        self.params = params
        self.gains = gains
        self.mass = params.total_mass
        self.J = np.diag(params.base.inertia_diag)
        self._i_vel = np.zeros(3)
        self._i_rate = np.zeros(3)
        self._i_ee = np.zeros(3)

    def reset(self, estimate: StateEstimate) -> None:
        self._i_vel[:] = 0
        self._i_rate[:] = 0
        self._i_ee[:] = 0

    def base_reference(self, reference: Reference) -> tuple[Array, Array]:
        """Level base pose (p, R) that places the EE on target with the arm at theta_ref."""
        R_B = rot_z(yaw_of(reference.ee_R))
        p_EB = arm_fk(self.params.arm, reference.theta_ref)[:3, 3]
        return reference.ee_pos - R_B @ p_EB, R_B

    def compute(self, estimate: StateEstimate, reference: Reference, dt: float) -> ControlOutput:
        g = self.gains
        p_ref, R_ref = self.base_reference(reference)
        # Translation: position P -> velocity PI -> force in W -> body frame.
        v_des = np.clip(np.array(g.kp_pos) * (p_ref - estimate.base_pos), -g.max_vel, g.max_vel)
        e_v = v_des - estimate.base_lin_vel
        self._i_vel = np.clip(
            self._i_vel + np.array(g.ki_vel) * e_v * dt, -g.integral_limit_acc, g.integral_limit_acc
        )
        a_des = np.clip(np.array(g.kp_vel) * e_v + self._i_vel, -g.max_acc, g.max_acc)
        f_W = self.mass * (a_des + np.array([0.0, 0.0, GRAVITY]))
        R = estimate.base_R
        force_B = R.T @ f_W
        # Rotation: attitude P -> rate PI -> torque with the gyroscopic term.
        e_R = rotation_error(R, R_ref)
        w_des = np.clip(-np.array(g.kp_att) * e_R, -g.max_rate, g.max_rate)
        w = estimate.base_ang_vel
        e_w = w_des - w
        self._i_rate = np.clip(
            self._i_rate + np.array(g.ki_rate) * e_w * dt,
            -g.integral_limit_ang,
            g.integral_limit_ang,
        )
        alpha = np.array(g.kp_rate) * e_w + self._i_rate
        torque_B = self.J @ alpha + cross3(w, self.J @ w)
        # Arm: IK from the measured base pose to the EE target.
        T_WB = np.eye(4)
        T_WB[:3, :3], T_WB[:3, 3] = R, estimate.base_pos
        T_WE = np.eye(4)
        self._i_ee = np.clip(
            self._i_ee + g.ki_ee * (reference.ee_pos - estimate.ee_pos) * dt,
            -g.integral_limit_ee,
            g.integral_limit_ee,
        )
        T_WE[:3, :3], T_WE[:3, 3] = reference.ee_R, reference.ee_pos + self._i_ee
        T_BE = np.linalg.solve(T_WB, T_WE)
        p_nominal = arm_fk(self.params.arm, reference.theta_ref)[:3, 3]
        offset = T_BE[:3, 3] - p_nominal
        dist = float(np.linalg.norm(offset))
        if dist > g.arm_correction_limit:
            T_BE[:3, 3] = p_nominal + offset * (g.arm_correction_limit / dist)
        # Solved from theta_ref each tick, not warm-started from the last solution: near the
        # straight (stowed) arm a target has an elbow-up and an elbow-down solution a few tenths
        # of a radian apart, and a warm start that slipped onto the other one followed it to the
        # joint limits while theta_ref unfolded (the EE 0.9 m off, the base thrown).
        theta_cmd = solve_ik(
            self.params.arm, T_BE, reference.theta_ref, theta_ref=reference.theta_ref, iterations=3
        )
        return ControlOutput(
            wrench=np.concatenate([force_B, torque_B]),
            theta_cmd=theta_cmd,
            predicted_ee=reference.ee_pos[None, :].copy(),
        )

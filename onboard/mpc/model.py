"""The MPC's nominal model in casadi: fully-actuated rigid body + DH arm kinematics + servo lag.

State x (17) = [p_B (3, W), q_B (4, w x y z), v_B (3, W), omega_B (3, B), theta (4)];
input u (10) = [f_B (3), tau_B (3): the body wrench; theta_cmd (4)]. The EE pose follows
from x by FK, so EE position and orientation are outputs rather than states (equivalent to
the paper's [p_E, R_E, v, theta] state, without a rotation-matrix state to keep on SO(3)).

Dynamics (paper eqs. uav_dyn, arm_dyn): m p'' = R f_B - m g e_z (m includes the arm);
J w' = tau + c(theta) x (R' g) - w x J w, with c the arm's mass moment (its static weight
moment about the base origin; its dynamic reaction is left to L1); beta theta' = theta_cmd -
theta.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from flyinghand.shared.kinematics import base_to_arm, tool_rotation
from flyinghand.shared.vehicle import GRAVITY, VehicleParams

NX, NU = 17, 10
IDX_P, IDX_Q, IDX_V, IDX_W, IDX_TH = (
    slice(0, 3),
    slice(3, 7),
    slice(7, 10),
    slice(10, 13),
    slice(13, 17),
)
IDX_F, IDX_TAU, IDX_THC = slice(0, 3), slice(3, 6), slice(6, 10)


def quat_to_rot(q: ca.SX) -> ca.SX:
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def _dh(theta: ca.SX, d: float, a: float, alpha: float) -> ca.SX:
    ct, st = ca.cos(theta), ca.sin(theta)
    ca_, sa = np.cos(alpha), np.sin(alpha)
    return ca.vertcat(
        ca.horzcat(ct, -st * ca_, st * sa, a * ct),
        ca.horzcat(st, ct * ca_, -ct * sa, a * st),
        ca.horzcat(0, sa, ca_, d),
        ca.horzcat(0, 0, 0, 1),
    )


def arm_points(params: VehicleParams, theta: ca.SX) -> tuple[list[ca.SX], ca.SX]:
    """Body-frame positions of the arm's joints 2..4 origins and the EE, and R_E^B."""
    arm = params.arm
    T = ca.SX(base_to_arm(arm))
    points = []
    for i in range(arm.n_joints):
        T = T @ _dh(theta[i], arm.dh_d[i], arm.dh_a[i], arm.dh_alpha[i])
        points.append(T[:3, 3])
    R_BE = T[:3, :3] @ ca.SX(tool_rotation(arm))
    return points, R_BE


def arm_mass_moment(params: VehicleParams, theta: ca.SX) -> ca.SX:
    """casadi twin of shared.kinematics.arm_mass_moment (kg m, body frame)."""
    arm = params.arm
    T = ca.SX(base_to_arm(arm))
    origins = [T[:3, 3]]
    for i in range(arm.n_joints):
        T = T @ _dh(theta[i], arm.dh_d[i], arm.dh_a[i], arm.dh_alpha[i])
        origins.append(T[:3, 3])
    total = ca.SX.zeros(3)
    for i, m in enumerate(arm.link_mass):
        total += m * 0.5 * (origins[i] + origins[i + 1])
    return total


def dynamics(params: VehicleParams, x: ca.SX, u: ca.SX) -> ca.SX:
    m = params.total_mass
    J = np.diag(params.base.inertia_diag)
    J_inv = np.linalg.inv(J)
    beta = np.array(params.arm.servo_time_constant)
    q, v, w, th = x[IDX_Q], x[IDX_V], x[IDX_W], x[IDX_TH]
    R = quat_to_rot(q)
    f, tau, th_cmd = u[IDX_F], u[IDX_TAU], u[IDX_THC]
    qw, qv = q[0], q[1:4]
    q_dot = 0.5 * ca.vertcat(-ca.dot(qv, w), qw * w + ca.cross(qv, w))
    v_dot = R @ f / m - ca.vertcat(0, 0, GRAVITY)
    # The arm's weight acts at its centre of mass, off the base origin (quasi-static; the
    # arm's dynamic reaction is a disturbance for L1).
    tau_arm = ca.cross(arm_mass_moment(params, th), R.T @ ca.vertcat(0, 0, -GRAVITY))
    w_dot = ca.SX(J_inv) @ (tau + tau_arm - ca.cross(w, ca.SX(J) @ w))
    th_dot = (th_cmd - th) / ca.SX(beta)
    return ca.vertcat(v, q_dot, v_dot, w_dot, th_dot)


def rk4(params: VehicleParams, x: ca.SX, u: ca.SX, dt: float) -> ca.SX:
    k1 = dynamics(params, x, u)
    k2 = dynamics(params, x + dt / 2 * k1, u)
    k3 = dynamics(params, x + dt / 2 * k2, u)
    k4 = dynamics(params, x + dt * k3, u)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def ee_pose(params: VehicleParams, x: ca.SX) -> tuple[ca.SX, ca.SX, list[ca.SX]]:
    """p_E (3), R_E (3x3) in W, and the arm points in W."""
    R = quat_to_rot(x[IDX_Q])
    pts, R_BE = arm_points(params, x[IDX_TH])
    world = [x[IDX_P] + R @ p for p in pts]
    return world[-1], R @ R_BE, world

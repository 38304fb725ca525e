"""Arm forward kinematics by the DH convention, and the EE pose in the world (paper eq. arm_kin).

T_E^W = T_B^W . T_D^B . T_E^D(theta), with T_E^D the product of the four DH transforms and a
fixed tool rotation (see ``tool_rotation``).
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
from flyinghand.shared.rotations import Array
from flyinghand.shared.vehicle import ArmParams


def dh_transform(theta: float, d: float, a: float, alpha: float) -> Array:
    """T_i^{i-1} = Rz(theta) Tz(d) Tx(a) Rx(alpha), standard DH."""
    # Written out: the flight loop needs the chain twice a tick (MPC hover wrench, L1), and
    # composing it from rotation matrices cost 0.25 ms each time.
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


@cache
def _base_to_arm(arm: ArmParams) -> Array:
    T = np.eye(4)
    T[:3, :3] = np.array(arm.R_BD)
    T[:3, 3] = arm.p_D
    T.flags.writeable = False  # shared by every caller
    return T


def base_to_arm(arm: ArmParams) -> Array:
    """T_D^B: the fixed arm mount."""
    return _base_to_arm(arm).copy()


def dh_chain(arm: ArmParams, theta: Array) -> list[Array]:
    """Frames 0..4 of the DH chain in D (frame 0 is D itself)."""
    frames = [np.eye(4)]
    for i in range(arm.n_joints):
        frames.append(
            frames[-1] @ dh_transform(float(theta[i]), arm.dh_d[i], arm.dh_a[i], arm.dh_alpha[i])
        )
    return frames


@cache
def _tool_rotation(arm: ArmParams) -> Array:
    R_B4 = np.array(arm.R_BD) @ dh_chain(arm, np.array(arm.theta_default))[-1][:3, :3]
    return R_B4.T


def tool_rotation(arm: ArmParams) -> Array:
    """R_E^4: makes the EE frame world aligned at theta_default with a level base."""
    return _tool_rotation(arm).copy()


def arm_fk(arm: ArmParams, theta: Array) -> Array:
    """T_E^B: EE pose in the body frame for joint angles theta (4,)."""
    T = _base_to_arm(arm) @ dh_chain(arm, theta)[-1]
    T[:3, :3] = T[:3, :3] @ _tool_rotation(arm)
    return T


def ee_pose_world(arm: ArmParams, base_pos: Array, base_R: Array, theta: Array) -> Array:
    """T_E^W from the base pose and joint angles."""
    T_WB = np.eye(4)
    T_WB[:3, :3] = base_R
    T_WB[:3, 3] = base_pos
    return T_WB @ arm_fk(arm, theta)


def arm_jacobian(arm: ArmParams, theta: Array) -> Array:
    """Geometric Jacobian (6, 4) of the EE in the body frame: rows [linear; angular]."""
    T_BD = _base_to_arm(arm)
    frames = [T_BD @ F for F in dh_chain(arm, theta)]
    p_E = frames[-1][:3, 3]
    J = np.zeros((6, arm.n_joints))
    for i in range(arm.n_joints):
        z = frames[i][:3, 2]
        J[:3, i] = np.cross(z, p_E - frames[i][:3, 3])
        J[3:, i] = z
    return J


def arm_mass_moment(arm: ArmParams, theta: Array) -> Array:
    """Sum of m_i c_i over the links (kg m, body frame): the arm's first mass moment.

    Each link's mass sits at the middle of the segment between consecutive DH origins, as in
    the MJCF (a capsule from one joint to the next). Gravity on the arm then exerts
    cross(moment, R^T g_W) about the base origin.
    """
    T_BD = _base_to_arm(arm)
    origins = (T_BD @ np.array(dh_chain(arm, theta)))[:, :3, 3]  # (5, 3)
    return np.asarray(arm.link_mass) @ (0.5 * (origins[:-1] + origins[1:]))

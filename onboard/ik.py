"""Arm inverse kinematics by damped least squares, within joint limits.

A 4-DoF arm cannot reach every 6-D EE pose from a fixed base: position is weighted above
orientation, and a small pull towards theta_ref resolves what the task leaves free.
"""

from __future__ import annotations

import numpy as np
from flyinghand.shared.kinematics import arm_fk, arm_jacobian
from flyinghand.shared.rotations import Array, log_so3
from flyinghand.shared.vehicle import ArmParams


def solve_ik(
    arm: ArmParams,
    T_target_B: Array,
    theta0: Array,
    *,
    theta_ref: Array | None = None,
    iterations: int = 8,
    rot_weight: float = 0.3,
    damping: float = 1e-3,
    posture_weight: float = 1e-3,
    tol: float = 1e-6,
) -> Array:
    """Joint angles that put the EE at ``T_target_B`` (4x4, in the body frame)."""
    lo, hi = np.array(arm.theta_min), np.array(arm.theta_max)
    theta = np.clip(np.asarray(theta0, dtype=float), lo, hi)
    ref = theta if theta_ref is None else np.asarray(theta_ref, dtype=float)
    W = np.diag([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight])
    for _ in range(iterations):
        T = arm_fk(arm, theta)
        err = np.concatenate(
            [T_target_B[:3, 3] - T[:3, 3], log_so3(T_target_B[:3, :3] @ T[:3, :3].T)]
        )
        if float(err[:3] @ err[:3]) < tol**2 and float(err[3:] @ err[3:]) < tol:
            break
        J = arm_jacobian(arm, theta)
        H = J.T @ W @ J + (damping + posture_weight) * np.eye(arm.n_joints)
        g = J.T @ W @ err + posture_weight * (ref - theta)
        theta = np.clip(theta + np.linalg.solve(H, g), lo, hi)
    return theta

"""State estimate: the measurement plus the EE pose by forward kinematics (nominal model)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from flyinghand.onboard.backend import Measurement
from flyinghand.shared.kinematics import ee_pose_world
from flyinghand.shared.rotations import Array, quat_to_matrix
from flyinghand.shared.vehicle import VehicleParams


@dataclass(frozen=True)
class StateEstimate:
    stamp: float
    base_pos: Array
    """(3,) in W."""
    base_R: Array
    """(3, 3) R_B^W."""
    base_lin_vel: Array
    """(3,) in W."""
    base_ang_vel: Array
    """(3,) in B."""
    theta: Array
    """(4,)."""
    gripper: float
    ee_pos: Array
    """(3,) p_E in W, by FK."""
    ee_R: Array
    """(3, 3) R_E^W, by FK."""
    battery_v: float = math.nan
    """Flight battery voltage (V), as measured; NaN: not measured."""
    battery_charge: float = math.nan
    """Remaining charge 0..1; NaN: unknown."""


class EstimateError(ValueError):
    """A measurement that cannot be turned into a state estimate (e.g. non-finite)."""


def estimate_state(params: VehicleParams, m: Measurement) -> StateEstimate:
    for name in ("base_pos", "base_quat", "base_lin_vel", "base_ang_vel", "theta"):
        v = getattr(m, name)
        if not np.all(np.isfinite(v)):
            raise EstimateError(f"measurement {name} is not finite: {np.asarray(v).tolist()}")
    if not 0.5 < float(np.linalg.norm(m.base_quat)) < 1.5:
        raise EstimateError(f"measurement base_quat is not a rotation: {m.base_quat.tolist()}")
    R = quat_to_matrix(m.base_quat)
    T = ee_pose_world(params.arm, m.base_pos, R, m.theta)
    return StateEstimate(
        stamp=m.stamp,
        base_pos=np.asarray(m.base_pos, float),
        base_R=R,
        base_lin_vel=np.asarray(m.base_lin_vel, float),
        base_ang_vel=np.asarray(m.base_ang_vel, float),
        theta=np.asarray(m.theta, float),
        gripper=m.gripper,
        ee_pos=T[:3, 3].copy(),
        ee_R=T[:3, :3].copy(),
        battery_v=float(m.battery_v),
        battery_charge=float(m.battery_charge),
    )

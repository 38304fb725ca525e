"""What a policy observes and commands: the paper's EE space, or its joint-space baseline.

**EE space** (the paper's method): state = the measured EE pose, action = the commanded EE
target, both ``[x, y, z, 6-D rotation, gripper]`` (``features``).

**Joint space** (the paper's Table II baseline: "the EE pose in the observation and action
space is replaced by the drone base pose and full manipulator joint angles"): state and action
are the whole-body configuration ``[base x, y, z, base 6-D rotation, theta1..4, gripper]``
(14 numbers). The demos command EE targets, so the configuration that realises a target is
read from the flight itself: the action at row t is the measured configuration at row
t + L, L being the command-to-response lag fitted on the dataset (``command_lag_rows``), and
the gripper column is the commanded gripper. In flight the action goes back through forward
kinematics (``shared.kinematics.ee_pose_world``) to an EE target, and flies through the same
seam and onboard stack as every pilot: the whole-body MPC splits it between base and arm as it
does for any target. So the two spaces differ in what the network learns, not in how a target
is flown.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from flyinghand.groundstation.autopilot.errors import PolicyError
from flyinghand.groundstation.autopilot.features import (
    ACTION_GROUPS,
    COLUMNS,
    from_policy,
    quat_to_6d,
    rot6d_to_matrix,
    to_policy,
)
from flyinghand.shared.kinematics import ee_pose_world
from flyinghand.shared.pilot import Observation
from flyinghand.shared.pose import EEPose
from flyinghand.shared.rotations import matrix_to_quat
from flyinghand.shared.vehicle import ArmParams

MAX_LAG_ROWS = 25
"""The command lag searched: up to 0.5 s at the dataset's 50 Hz."""


@dataclass(frozen=True)
class Space:
    name: str
    columns: tuple[str, ...]
    """The policy vector's columns (state and action alike)."""
    groups: dict[str, slice]
    """Its parts, for losses per part (``model.l1_by_group``); their first three letters
    label the training progress bar, so they differ there."""
    raw_dim: int
    """Numbers in the raw state a pilot observes (``raw_state``)."""

    @property
    def dim(self) -> int:
        return len(self.columns)

    def raw_state(self, obs: Observation) -> np.ndarray:
        """What flight observes, raw: EE ``[pos, quat, gripper]`` (8) or the configuration
        ``[base pos, base quat, theta, gripper]`` (12)."""
        if self.name == "ee":
            return obs.ee.row()
        if obs.base_pos is None or obs.base_R is None or obs.theta is None:
            raise PolicyError("a joint-space policy needs the base pose and joint angles")
        return np.concatenate(
            [obs.base_pos, matrix_to_quat(obs.base_R), obs.theta, [obs.ee.gripper]]
        )

    def to_policy(self, raw: np.ndarray) -> np.ndarray:
        """(..., raw_dim) -> (..., dim): quaternions to the 6-D rotation."""
        raw = np.asarray(raw, float)
        if self.name == "ee":
            return to_policy(raw)
        return np.concatenate([raw[..., :3], quat_to_6d(raw[..., 3:7]), raw[..., 7:12]], axis=-1)

    def target(self, row: np.ndarray, arm: ArmParams) -> EEPose:
        """One action row (policy representation) -> the EE target to command."""
        if self.name == "ee":
            return EEPose.from_row(from_policy(row))
        T = ee_pose_world(arm, row[:3], rot6d_to_matrix(row[3:9]), row[9:13])
        return EEPose(T[:3, 3].copy(), T[:3, :3].copy(), min(max(float(row[13]), 0.0), 1.0))


EE = Space("ee", COLUMNS, ACTION_GROUPS, raw_dim=8)
JOINT = Space(
    "joint",
    (*COLUMNS[:9], "theta1", "theta2", "theta3", "theta4", "gripper"),
    {
        "base": slice(0, 3),
        "attitude": slice(3, 9),
        "joints": slice(9, 13),
        "gripper": slice(13, 14),
    },
    raw_dim=12,
)
SPACES = {s.name: s for s in (EE, JOINT)}


def space(name: str) -> Space:
    if name not in SPACES:
        raise ValueError(f"unknown action space {name!r}: choose from {', '.join(SPACES)}")
    return SPACES[name]


def command_lag_rows(ee_pos: list[np.ndarray], target_pos: list[np.ndarray]) -> int:
    """The rows L by which the measured EE follows its commanded target, over every episode:
    the L (0..``MAX_LAG_ROWS``) with the least median |ee(t + L) - target(t)|."""
    errors = []
    for lag in range(MAX_LAG_ROWS + 1):
        d = [
            np.linalg.norm(e[lag:] - t[: len(t) - lag], axis=1)
            for e, t in zip(ee_pos, target_pos, strict=True)
            if len(t) > lag
        ]
        errors.append(float(np.median(np.concatenate(d))) if d else np.inf)
    return int(np.argmin(errors))


def joint_actions(config: np.ndarray, gripper_cmd: np.ndarray, lag: int) -> np.ndarray:
    """(N, 14) joint-space actions of one episode: the configuration (N, 14, policy form)
    ``lag`` rows later (the last row past the end), with the commanded gripper."""
    rows = np.minimum(np.arange(len(config)) + lag, len(config) - 1)
    out = config[rows].copy()
    out[:, 13] = gripper_cmd
    return out

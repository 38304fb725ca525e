"""Onboard shaping of the tracked reference: pilots set goals, the reference moves at bounded speed.

Whatever a pilot sends, the reference the controller sees moves at most ``max_speed`` (m/s),
``max_ang_speed`` (rad/s) and ``max_joint_speed`` (rad/s, for theta_ref) per second: the
station's rate limiter applies the same rule (``shared.pose.step_toward``) before sending.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from flyinghand.onboard.controller import Reference
from flyinghand.shared.pose import EEPose, step_toward
from flyinghand.shared.rotations import Array


@dataclass(frozen=True)
class Goal:
    """Where the reference should go: an EE pose, and the arm posture to prefer on the way."""

    ee: EEPose
    theta_ref: Array


def joint_step(delta: np.ndarray, max_step: float) -> np.ndarray:
    """``delta`` shortened so that no joint moves more than ``max_step``, all joints in
    proportion: the posture moves along the straight line to its goal. Clipping each joint on
    its own moved the shortest first, and the unfold from stow to default dipped the EE 0.45 m
    below the base on the way (an arm link touched the floor after a low 'hold')."""
    largest = float(np.abs(delta).max()) if delta.size else 0.0
    return delta if largest <= max_step else delta * (max_step / largest)


class ReferenceShaper:
    def __init__(
        self, *, max_speed: float, max_ang_speed: float, max_joint_speed: float = 0.5
    ) -> None:
        self.max_speed = max_speed
        self.max_ang_speed = max_ang_speed
        self.max_joint_speed = max_joint_speed
        self.current: Reference | None = None

    def reset(self, ref: Reference) -> None:
        self.current = ref

    def step(self, goal: Goal, dt: float) -> Reference:
        cur = self.current
        ee = goal.ee
        if cur is None:
            cur = Reference(ee.pos, ee.R, goal.theta_ref, ee.gripper)
        pos, R, slowed = step_toward(
            cur.ee_pos, cur.ee_R, ee.pos, ee.R, self.max_speed * dt, self.max_ang_speed * dt
        )
        theta = cur.theta_ref + joint_step(
            goal.theta_ref - cur.theta_ref, self.max_joint_speed * dt
        )
        # Reference velocity, for look-ahead: the shaped motion smoothed over ~0.1 s (target
        # streams jitter). A goal the limiter has to slow down is a jump, not a path: no
        # look-ahead then, or the controller would aim past the goal.
        alpha = 1.0 - np.exp(-dt / 0.1)
        moving = np.zeros(3) if slowed else (pos - cur.ee_pos) / dt
        vel = cur.ee_vel + alpha * (moving - cur.ee_vel)
        self.current = Reference(pos, R, theta, ee.gripper, vel)
        return self.current

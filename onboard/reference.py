"""Onboard shaping of the tracked reference: pilots set goals, the reference moves at bounded speed.

Whatever a pilot sends, the reference the controller sees moves at most ``max_speed`` (m/s),
``max_ang_speed`` (rad/s) and ``max_joint_speed`` (rad/s, for theta_ref) per second.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from flyinghand.onboard.controller import Reference
from flyinghand.shared.rotations import Array, exp_so3, log_so3


@dataclass(frozen=True)
class Goal:
    ee_pos: Array
    ee_R: Array
    theta_ref: Array
    gripper: float = 0.0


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
        if cur is None:
            cur = Reference(goal.ee_pos, goal.ee_R, goal.theta_ref, goal.gripper)
        dp = goal.ee_pos - cur.ee_pos
        dist = float(np.linalg.norm(dp))
        step = self.max_speed * dt
        pos = goal.ee_pos.copy() if dist <= step else cur.ee_pos + dp * (step / dist)
        w = log_so3(goal.ee_R @ cur.ee_R.T)
        ang = float(np.linalg.norm(w))
        astep = self.max_ang_speed * dt
        R = goal.ee_R.copy() if ang <= astep else exp_so3(w * (astep / ang)) @ cur.ee_R
        jstep = self.max_joint_speed * dt
        theta = cur.theta_ref + np.clip(goal.theta_ref - cur.theta_ref, -jstep, jstep)
        # Reference velocity, for look-ahead: the shaped motion smoothed over ~0.1 s (target
        # streams jitter). A goal the limiter has to slow down is a jump, not a path: no
        # look-ahead then, or the controller would aim past the goal.
        alpha = 1.0 - np.exp(-dt / 0.1)
        moving = np.zeros(3) if dist > step else (pos - cur.ee_pos) / dt
        vel = cur.ee_vel + alpha * (moving - cur.ee_vel)
        self.current = Reference(pos, R, theta, goal.gripper, vel)
        return self.current

"""The pilot contract: given the latest observation, the EE pose to command.

Gamepad, gizmo, scripted task policies and the ACT policy are all pilots. The same pilot
objects fly in lockstep in-process (``groundstation.episode``: demo generation, evaluation,
replay) and against any vehicle the station reaches over Zenoh (``groundstation.fly``): the
wiring differs, the pilots do not. Here in ``shared`` so that both runners, and any tool
outside the ground station, see one definition.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field

from flyinghand.shared.pose import EEPose
from flyinghand.shared.rotations import Array


@dataclass(frozen=True)
class Observation:
    t: float
    """Seconds since the episode started."""
    ee: EEPose
    """The measured EE pose and gripper."""
    scene: Mapping[str, Array] = field(default_factory=dict)
    """Object positions by name (m, W): privileged, from the simulator or motion capture
    (scripted pilots only)."""
    images: Mapping[str, bytes] = field(default_factory=dict)
    """Newest JPEG of each camera, by camera name (learned pilots), when cameras render."""
    base_pos: Array | None = None
    """The measured base position (m, W), where the runner has it (joint-space pilots)."""
    base_R: Array | None = None
    """...the base attitude R_B^W..."""
    theta: Array | None = None
    """...and the arm's joint angles (rad)."""


AFTER_SUCCESS_S = 2.0
"""A run goes on this long after the task's success (the policy should learn to finish calmly)."""
AFTER_PLAN_S = 1.0
"""...and this long after a pilot with a finite plan has finished it."""


class EpisodeEnd:
    """When a pilot's run ends on its own: the one rule of the lockstep episode and the run
    over the link (``update`` each step; the time limit and faults are the runner's)."""

    def __init__(self) -> None:
        self.success_t: float | None = None
        self.plan_done_t: float | None = None

    def update(self, t: float, *, success: bool, plan_done: bool) -> str | None:
        """Note what happened by time ``t``; the reason to stop now, if any."""
        if success and self.success_t is None:
            self.success_t = t
        if plan_done and self.plan_done_t is None:
            self.plan_done_t = t
        if self.success_t is not None and t - self.success_t >= AFTER_SUCCESS_S:
            return "success"
        if self.plan_done_t is not None and t - self.plan_done_t >= AFTER_PLAN_S:
            return "plan finished"
        return None


class Pilot(ABC):
    name: str = "pilot"

    @abstractmethod
    def act(self, obs: Observation) -> EEPose:
        """The EE pose to command for this instant (the dataset's action)."""

    @property
    def done(self) -> bool:
        """A pilot with a finite plan says when it has nothing more to do."""
        return False

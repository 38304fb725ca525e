"""The pilot contract: given the latest observation, the EE target and gripper to command.

Gamepad, gizmo, scripted task policies and the ACT policy are all pilots; the in-process
lockstep loop (demo generation, evaluation) and the Zenoh-connected loop drive the same
objects.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field

from flyinghand.shared.rotations import Array


@dataclass(frozen=True)
class Command:
    """What a pilot commands now: the dataset's action."""

    ee_pos: tuple[float, float, float]
    ee_quat: tuple[float, float, float, float]
    gripper: float
    """0 open, 1 closed."""


@dataclass(frozen=True)
class Observation:
    t: float
    """Seconds since the episode started."""
    ee_pos: Array
    """(3,) measured EE position (m, W)."""
    ee_quat: Array
    """(4,) measured EE orientation (w, x, y, z)."""
    gripper: float
    scene: Mapping[str, Array] = field(default_factory=dict)
    """Privileged object positions from the simulator (scripted pilots only)."""
    images: Mapping[str, bytes] = field(default_factory=dict)
    """Newest JPEG of each camera, by camera name (learned pilots), when cameras render."""


class Pilot(ABC):
    name: str = "pilot"

    @abstractmethod
    def act(self, obs: Observation) -> Command:
        """The command for this instant."""

    @property
    def done(self) -> bool:
        """A pilot with a finite plan says when it has nothing more to do."""
        return False


LEVEL = (1.0, 0.0, 0.0, 0.0)


def command(pos: Array, quat: Array | tuple = LEVEL, gripper: float = 0.0) -> Command:
    return Command(
        tuple(float(v) for v in pos),  # type: ignore[arg-type]
        tuple(float(v) for v in quat),  # type: ignore[arg-type]
        float(gripper),
    )

"""The fixed objects around the vehicle: one list, built into the twin's MJCF and drawn in the
ground station's 3D view, so both show the same world."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class WorldObject:
    name: str
    shape: Literal["box", "cylinder"]
    pos: tuple[float, float, float]
    """Centre in the world frame (m)."""
    size: tuple[float, ...]
    """box: half extents (x, y, z); cylinder: (radius, half height) — MuJoCo's convention."""
    rgba: tuple[float, float, float, float]


WORLD_OBJECTS: tuple[WorldObject, ...] = (
    WorldObject("table", "box", (0.9, 0.9, 0.35), (0.4, 0.3, 0.35), (0.55, 0.4, 0.25, 1.0)),
    WorldObject("wall", "box", (2.6, 0.0, 1.2), (0.05, 2.5, 1.2), (0.75, 0.75, 0.8, 1.0)),
    WorldObject("marker_red", "box", (0.9, 0.8, 0.75), (0.05, 0.05, 0.05), (0.9, 0.1, 0.1, 1.0)),
    WorldObject("marker_blue", "cylinder", (1.0, 1.05, 0.76), (0.04, 0.06), (0.1, 0.3, 0.9, 1.0)),
)


WALL_MARGIN_M = 0.10
"""The MPC keeps base and EE this far from a wall's face (the arm's links have thickness)."""


def wall_halfspaces(
    objects: tuple[WorldObject, ...] = WORLD_OBJECTS, margin: float = WALL_MARGIN_M
) -> tuple[tuple[float, float, float, float], ...]:
    """Each wall (a box named ``wall*``) as the half-space n.p <= d on the origin's side of it,
    ``margin`` inside its face: the MPC's wall constraints, so they move when the world does."""
    out = []
    for o in objects:
        if o.shape != "box" or not o.name.startswith("wall"):
            continue
        axis = min(range(2), key=lambda i: o.size[i])  # a wall is thin along x or y
        side = 1.0 if o.pos[axis] > 0 else -1.0  # the face towards the origin
        n = [0.0, 0.0, 0.0]
        n[axis] = side
        face = abs(o.pos[axis]) - o.size[axis]
        out.append((n[0], n[1], n[2], face - margin))
    return tuple(out)

"""Pick and place (the paper's Experiment III): take an object from a table and set it down,
upright, on the marked spot.

Objects of several shapes (a block, a can, a bottle, a bar) stand on a table about 1.15 m
high; the jaws take them from the side. Drawn per seed: the object's shape, its place, the
marked spot and the table's height.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from flyinghand.onboard.twin.tasks.base import (
    Task,
    body_geoms,
    body_pose,
    box,
    jaw_geoms,
    touching,
    v,
)
from flyinghand.shared.mjcf import GRIP_CONTACT

if TYPE_CHECKING:
    from flyinghand.onboard.twin.plant import Plant

# name -> (MuJoCo type, size, half height)
SHAPES: dict[str, tuple[str, tuple[float, ...], float]] = {
    "block": ("box", (0.02, 0.02, 0.04), 0.04),
    "can": ("cylinder", (0.022, 0.04), 0.04),
    "bottle": ("cylinder", (0.016, 0.055), 0.055),
    "bar": ("box", (0.015, 0.025, 0.05), 0.05),
}
PLACE_TOLERANCE = 0.03
"""Object centre within this distance (m, horizontal) of the spot's centre."""
TABLE_X = (0.25, 0.75)
TABLE_EDGE_BEHIND = 0.07
TABLE_HALF_Y = 0.4


class PickAndPlace(Task):
    name = "pick_and_place"
    description = "pick the object up and place it on the marked spot"

    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        shape = str(rng.choice(list(SHAPES)))
        side = 1.0 if rng.random() < 0.5 else -1.0  # object left or right, spot the other side
        x = float(rng.uniform(0.38, 0.46))
        return {
            "shape": shape,
            "table_z": float(rng.uniform(1.12, 1.18)),
            "object_xy": (x, side * float(rng.uniform(0.06, 0.14))),
            # Along the table's edge (the edge sits just behind both).
            "spot_xy": (
                x + float(rng.uniform(-0.01, 0.01)),
                -side * float(rng.uniform(0.06, 0.14)),
            ),
        }

    @property
    def half_height(self) -> float:
        return SHAPES[self.layout["shape"]][2]

    @property
    def start_ee(self) -> tuple[float, float, float]:
        return (0.15, 0.0, self.layout["table_z"] + 0.12)

    def xml(self) -> str:
        L = self.layout
        zt = L["table_z"]
        (_, x1), hy = TABLE_X, TABLE_HALF_Y
        # The table's edge just behind the object and the spot: the wrist link runs back and
        # down from the jaws and would hit a deeper table top.
        x0 = min(L["object_xy"][0], L["spot_xy"][0]) - TABLE_EDGE_BEHIND
        table = box(
            "table",
            ((x0 + x1) / 2, 0.0, zt / 2),
            ((x1 - x0) / 2, hy, zt / 2),
            ".55 .4 .25 1",
            'friction="0.8 0.02 0.001"',
        )
        sx, sy = L["spot_xy"]
        spot = (
            f'<geom name="spot" type="box" pos="{v((sx, sy, zt + 0.0005))}" '
            f'size="{PLACE_TOLERANCE} {PLACE_TOLERANCE} 0.0005" rgba=".1 .7 .2 1" '
            'contype="0" conaffinity="0"/>'
        )
        kind, size, hh = SHAPES[L["shape"]]
        ox, oy = L["object_xy"]
        obj = (
            f'<body name="object" pos="{v((ox, oy, zt + hh))}"><freejoint name="object"/>'
            f'<geom name="object" type="{kind}" size="{v(size)}" mass="0.05" '
            f'friction="1 0.02 0.001" condim="4" {GRIP_CONTACT} rgba=".2 .4 .9 1"/></body>'
        )
        return table + spot + obj

    def scene(self, plant: Plant) -> dict[str, np.ndarray]:
        sx, sy = self.layout["spot_xy"]
        spot = np.array([sx, sy, self.layout["table_z"]])
        return {"object": body_pose(plant, "object")[0], "spot": spot}

    def success(self, plant: Plant) -> bool:
        pos, R = body_pose(plant, "object")
        sx, sy = self.layout["spot_xy"]
        on_spot = np.hypot(pos[0] - sx, pos[1] - sy) < PLACE_TOLERANCE
        resting = abs(pos[2] - (self.layout["table_z"] + self.half_height)) < 0.01
        upright = R[2, 2] > 0.95
        released = not touching(plant, jaw_geoms(plant), body_geoms(plant, "object"))
        return bool(on_spot and resting and upright and released)

    def metrics(self, plant: Plant) -> dict[str, float]:
        pos, _ = body_pose(plant, "object")
        sx, sy = self.layout["spot_xy"]
        return {"object_to_spot_m": float(np.hypot(pos[0] - sx, pos[1] - sy))}

"""Open and retrieve (the paper's long-horizon simulated task): pull a drawer open by its
knob, let go, then take the object standing in the drawer out of it.

The drawer slides on a damped rail with dry friction; the object (a tall block) stands near its
back, under the cabinet's top while the drawer is shut. Drawn per seed: the cabinet's place and
height, where the object stands across the drawer.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from flyinghand.onboard.twin.tasks.base import ALONG_X, Task, body_pose, box, v
from flyinghand.shared.mjcf import GRIP_CONTACT

if TYPE_CHECKING:
    from flyinghand.onboard.twin.plant import Plant

DRAWER_DEPTH = 0.24
DRAWER_HALF_WIDTH = 0.08
FRONT_HEIGHT = 0.03
KNOB_RADIUS = 0.012
KNOB_HALF_LENGTH = 0.035  # short: the elbow passes over it on the way to the object
TRAVEL = 0.20
OBJECT_HALF = (0.018, 0.018, 0.07)
OBJECT_X_IN_DRAWER = 0.12
INTERIOR_HEIGHT = 0.17
OPEN_FOR_SUCCESS = 0.12
"""The drawer counts as opened once pulled out this far (m)."""
LIFT_CLEARANCE = 0.05
"""The object counts as out once its bottom is this high above the drawer's floor (m), clear of
the front panel, and it is wholly in front of the cabinet."""


class OpenAndRetrieve(Task):
    name = "open_and_retrieve"
    description = "open the drawer and take the object out"

    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        return {
            "front_x": float(rng.uniform(0.40, 0.46)),
            "cabinet_y": float(rng.uniform(-0.08, 0.08)),
            "floor_z": float(rng.uniform(1.22, 1.30)),
            "object_dy": float(rng.uniform(-0.035, 0.035)),
        }

    @property
    def start_ee(self) -> tuple[float, float, float]:
        L = self.layout
        return (0.1, 0.0, L["floor_z"] + 0.08)

    def xml(self) -> str:
        L = self.layout
        xc, yc, zf = L["front_x"], L["cabinet_y"], L["floor_z"]
        D, W = DRAWER_DEPTH, DRAWER_HALF_WIDTH
        grey = ".85 .85 .88 1"
        depth = D + 0.06
        wall_y = W + 0.005 + 0.01
        cabinet = [
            box(
                "cabinet_base",
                (xc + depth / 2, yc, (zf - 0.01) / 2),
                (depth / 2, wall_y + 0.01, (zf - 0.01) / 2),
                grey,
            ),
            box(
                "cabinet_top",
                (xc + depth / 2, yc, zf + INTERIOR_HEIGHT + 0.01),
                (depth / 2, wall_y + 0.01, 0.01),
                grey,
            ),
            box(
                "cabinet_back",
                (xc + depth - 0.01, yc, zf + INTERIOR_HEIGHT / 2),
                (0.01, wall_y, INTERIOR_HEIGHT / 2 + 0.01),
                grey,
            ),
        ]
        for s in (1, -1):
            cabinet.append(
                box(
                    f"cabinet_side{'lr'[s < 0]}",
                    (xc + depth / 2, yc + s * wall_y, zf + INTERIOR_HEIGHT / 2),
                    (depth / 2, 0.01, INTERIOR_HEIGHT / 2 + 0.01),
                    grey,
                )
            )
        wood = 'rgba=".65 .45 .25 1" mass="0.05"'
        drawer = [
            f'<body name="drawer" pos="{v((xc, yc, zf))}">'
            f'<joint name="drawer" type="slide" axis="1 0 0" range="{-TRAVEL} 0" damping="2" '
            'frictionloss="0.3"/>',
            f'<geom name="drawer_floor" type="box" pos="{v((D / 2, 0, -0.004))}" '
            f'size="{v((D / 2, W, 0.004))}" {wood}/>',
            f'<geom name="drawer_front" type="box" pos="{v((0.005, 0, FRONT_HEIGHT / 2))}" '
            f'size="{v((0.005, W, FRONT_HEIGHT / 2))}" {wood}/>',
            f'<geom name="drawer_back" type="box" pos="{v((D - 0.005, 0, 0.01))}" '
            f'size="{v((0.005, W, 0.01))}" {wood}/>',
        ]
        for s in (1, -1):
            drawer.append(
                f'<geom name="drawer_side{"lr"[s < 0]}" type="box" '
                f'pos="{v((D / 2, s * (W - 0.005), 0.01))}" '
                f'size="{v((D / 2, 0.005, 0.01))}" {wood}/>'
            )
        drawer.append(
            f'<geom name="drawer_knob" type="cylinder" '
            f'pos="{v((-KNOB_HALF_LENGTH, 0, FRONT_HEIGHT / 2))}" '
            f'size="{KNOB_RADIUS} {KNOB_HALF_LENGTH}" {ALONG_X} mass="0.02" '
            f'friction="1 0.02 0.001" condim="4" {GRIP_CONTACT} rgba=".15 .15 .15 1"/></body>'
        )
        ox = xc + OBJECT_X_IN_DRAWER
        obj = (
            f'<body name="object" pos="{v((ox, yc + L["object_dy"], zf + OBJECT_HALF[2]))}">'
            '<freejoint name="object"/>'
            f'<geom name="object" type="box" size="{v(OBJECT_HALF)}" mass="0.05" '
            f'friction="1 0.02 0.001" condim="4" {GRIP_CONTACT} rgba=".2 .4 .9 1"/></body>'
        )
        return "".join(cabinet) + "".join(drawer) + obj

    def opened(self, plant: Plant) -> float:
        """How far the drawer is pulled out (m)."""
        m = plant.model
        return float(-plant.data.qpos[m.jnt_qposadr[m.joint("drawer").id]])

    def knob(self, plant: Plant) -> np.ndarray:
        return plant.data.geom("drawer_knob").xpos.copy()

    def scene(self, plant: Plant) -> dict[str, np.ndarray]:
        return {"knob": self.knob(plant), "object": body_pose(plant, "object")[0]}

    def success(self, plant: Plant) -> bool:
        pos, _ = body_pose(plant, "object")
        L = self.layout
        lifted = pos[2] - OBJECT_HALF[2] >= L["floor_z"] + LIFT_CLEARANCE
        outside = pos[0] + OBJECT_HALF[0] < L["front_x"]
        return bool(self.opened(plant) >= OPEN_FOR_SUCCESS and lifted and outside)

    def metrics(self, plant: Plant) -> dict[str, float]:
        return {"drawer_opened_m": self.opened(plant)}

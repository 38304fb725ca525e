"""Peg-in-hole (the paper's Experiment III): push a 20 mm peg, held in the jaws, into a 50 mm
hole in a vertical board about 1.5 m above the floor.

The hole is square (50 mm sides) in a 40 mm thick board, built from four boxes; the peg starts
in the closed jaws, pointing along the tool's x axis. Drawn per seed: the board's distance, the
hole's height (1.45-1.55 m) and lateral offset.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from flyinghand.onboard.twin.tasks.base import ALONG_X, Task, body_pose, box, set_free_pose, v
from flyinghand.shared.mjcf import GRIP_CONTACT, PAD_CENTRE_X

if TYPE_CHECKING:
    from flyinghand.onboard.twin.plant import Plant

PEG_RADIUS = 0.010
PEG_HALF_LENGTH = 0.06
HOLE_HALF = 0.025
BOARD_THICKNESS = 0.04
BOARD_HALF = 0.2
PEG_IN_JAWS_X = PAD_CENTRE_X + 0.04
"""Peg centre along the tool's x axis when held: 4 cm of it between the pads, 8 cm ahead."""
INSERTED_DEPTH = 0.02
"""The tip must be this far past the board's front face to count as inserted (m)."""


class PegInHole(Task):
    name = "peg_in_hole"
    description = "insert the 20 mm peg into the 50 mm hole"

    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        return {
            "board_x": float(rng.uniform(0.35, 0.45)),
            "hole_y": float(rng.uniform(-0.10, 0.10)),
            "hole_z": float(rng.uniform(1.45, 1.55)),
        }

    @property
    def start_ee(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 1.4)

    @property
    def hole_centre(self) -> np.ndarray:
        L = self.layout
        return np.array([L["board_x"], L["hole_y"], L["hole_z"]])

    def xml(self) -> str:
        x0, y, z = self.hole_centre
        x = x0 + BOARD_THICKNESS / 2
        t, h, r = BOARD_THICKNESS / 2, HOLE_HALF, BOARD_HALF
        side = (r - h) / 2  # half extent of the frame pieces around the hole
        wood = ".7 .55 .35 1"
        parts = [
            box("board_top", (x, y, z + h + side), (t, r, side), wood),
            box("board_bottom", (x, y, z - h - side), (t, r, side), wood),
            box("board_left", (x, y + h + side, z), (t, side, h), wood),
            box("board_right", (x, y - h - side, z), (t, side, h), wood),
            box("board_post", (x + t + 0.03, y, (z - r) / 2), (0.03, 0.03, (z - r) / 2), wood),
        ]
        ex, ey, ez = self.start_ee
        peg = (
            f'<body name="peg" pos="{v((ex + PEG_IN_JAWS_X, ey, ez))}" {ALONG_X}>'
            '<freejoint name="peg"/>'
            f'<geom name="peg" type="cylinder" size="{PEG_RADIUS} {PEG_HALF_LENGTH}" mass="0.03" '
            f'friction="1 0.02 0.001" condim="4" {GRIP_CONTACT} rgba=".9 .85 .2 1"/></body>'
        )
        return "".join(parts) + peg

    def setup(self, plant: Plant) -> None:
        # In the jaws of the plant as built (its arm differs from the nominal one a little).
        R = plant.ee_R
        pos = plant.ee_pos + R @ np.array([PEG_IN_JAWS_X, 0.0, 0.0])
        peg_R = R @ np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
        set_free_pose(plant, "peg", pos, peg_R)
        plant.close_jaws_on(PEG_RADIUS)

    def peg_tip(self, plant: Plant) -> np.ndarray:
        pos, R = body_pose(plant, "peg")
        return pos + R[:, 2] * PEG_HALF_LENGTH

    def scene(self, plant: Plant) -> dict[str, np.ndarray]:
        return {"peg_tip": self.peg_tip(plant), "hole": self.hole_centre}

    def success(self, plant: Plant) -> bool:
        tip = self.peg_tip(plant)
        c = self.hole_centre
        lateral = np.abs(tip[1:] - c[1:])
        return bool(tip[0] >= c[0] + INSERTED_DEPTH and np.all(lateral < HOLE_HALF))

    def metrics(self, plant: Plant) -> dict[str, float]:
        tip, c = self.peg_tip(plant), self.hole_centre
        return {
            "peg_tip_to_axis_m": float(np.hypot(*(tip[1:] - c[1:]))),
            "peg_tip_depth_m": float(tip[0] - c[0]),
        }

"""Rotate valve (the paper's Experiment III): grasp the crank handle of a wall valve and turn
the wheel one full loop, the handle travelling a 20 cm diameter circle.

The wheel turns on a hinge along x (viscous damping and dry friction: it resists, and stops
when let go); the handle spins freely on its own pin, as a crank knob does, so the jaws keep
their orientation. Drawn per seed: the valve's position and the handle's starting angle.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from flyinghand.onboard.twin.tasks.base import ALONG_X, Task, box, v
from flyinghand.shared.mjcf import GRIP_CONTACT

if TYPE_CHECKING:
    from flyinghand.onboard.twin.plant import Plant

CRANK_RADIUS = 0.10
KNOB_RADIUS = 0.012
KNOB_HALF_LENGTH = 0.05
WHEEL_THICKNESS = 0.02
TURN_FOR_SUCCESS = np.deg2rad(330.0)
"""One loop, less a 30 degree tolerance for where the jaws let go."""


class RotateValve(Task):
    name = "rotate_valve"
    description = "turn the valve one full loop by its handle"

    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        return {
            "hub_x": float(rng.uniform(0.40, 0.48)),
            "hub_y": float(rng.uniform(-0.08, 0.08)),
            "hub_z": float(rng.uniform(1.35, 1.45)),
            "handle_angle": float(rng.uniform(-np.pi, np.pi)),
        }

    @property
    def start_ee(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 1.4)

    @property
    def hub(self) -> np.ndarray:
        L = self.layout
        return np.array([L["hub_x"], L["hub_y"], L["hub_z"]])

    def handle_at(self, angle: float) -> np.ndarray:
        """Centre of the handle when it is at ``angle`` on its circle (0: towards +y, pi/2:
        straight up; the wheel's hinge angle adds to it, about +x)."""
        x, y, z = self.hub
        face = x - WHEEL_THICKNESS
        return np.array(
            [
                face - KNOB_HALF_LENGTH,
                y + CRANK_RADIUS * np.cos(angle),
                z + CRANK_RADIUS * np.sin(angle),
            ]
        )

    def xml(self) -> str:
        x, y, z = self.hub
        a0 = self.layout["handle_angle"]
        wall = box("valve_wall", (x + 0.03, y, z), (0.02, 0.25, 0.25), ".7 .72 .75 1")
        post = box(
            "valve_post", (x + 0.03, y, (z - 0.25) / 2), (0.02, 0.05, (z - 0.25) / 2), ".6 .6 .62 1"
        )
        ca, sa = np.cos(a0), np.sin(a0)
        knob_local = (-WHEEL_THICKNESS - KNOB_HALF_LENGTH, CRANK_RADIUS * ca, CRANK_RADIUS * sa)
        wheel = (
            f'<body name="valve" pos="{v((x, y, z))}">'
            '<joint name="valve" type="hinge" axis="1 0 0" damping="0.02" frictionloss="0.03"/>'
            f'<geom name="valve_wheel" type="cylinder" size="{CRANK_RADIUS + 0.03} '
            f'{WHEEL_THICKNESS / 2}" pos="{-WHEEL_THICKNESS / 2} 0 0" {ALONG_X} '
            'mass="0.3" rgba=".8 .15 .15 1"/>'
            f'<body name="valve_handle" pos="{v(knob_local)}">'
            '<joint name="valve_handle" type="hinge" axis="1 0 0" damping="0.0005"/>'
            f'<geom name="valve_handle" type="cylinder" size="{KNOB_RADIUS} {KNOB_HALF_LENGTH}" '
            f'{ALONG_X} mass="0.02" friction="1 0.02 0.001" condim="4" {GRIP_CONTACT} '
            'rgba=".15 .15 .15 1"/></body></body>'
        )
        return wall + post + wheel

    def scene(self, plant: Plant) -> dict[str, np.ndarray]:
        handle = plant.data.body("valve_handle").xpos.copy()
        return {"handle": handle, "hub": self.hub}

    def turned(self, plant: Plant) -> float:
        """Signed wheel rotation since the start (rad)."""
        m = plant.model
        return float(plant.data.qpos[m.jnt_qposadr[m.joint("valve").id]])

    def success(self, plant: Plant) -> bool:
        return bool(abs(self.turned(plant)) >= TURN_FOR_SUCCESS)

    def metrics(self, plant: Plant) -> dict[str, float]:
        return {"valve_turned_deg": float(np.rad2deg(self.turned(plant)))}

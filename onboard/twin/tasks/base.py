"""The task contract: a scene built from a seed, a success detector on simulator state, a limit.

A task is drawn from its seed once (``layout``: where things are), and everything that depends
on the draw goes into the MJCF text, because the camera renderer builds its own model from the
same text. The twin calls ``setup`` after building the plant (to put an object in the jaws,
say); ``success`` reads only the simulator's state, never the pilot's.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any, ClassVar

import mujoco
import numpy as np
from flyinghand.shared.rotations import Array

if TYPE_CHECKING:
    from flyinghand.onboard.twin.plant import Plant

# Fixtures collide with the vehicle and the objects; objects with everything.
FIXTURE = 'contype="1" conaffinity="1"'


ALONG_X = 'quat="0.7071068 0 0.7071068 0"'
"""A cylinder's axis (MuJoCo: local z) turned onto x."""


def v(x: Any) -> str:
    return " ".join(f"{float(c):.6g}" for c in np.ravel(x))


def box(name: str, pos: Any, half: Any, rgba: str, extra: str = "") -> str:
    return (
        f'<geom name="{name}" type="box" pos="{v(pos)}" size="{v(half)}" rgba="{rgba}" '
        f"{FIXTURE} {extra}/>"
    )


class Task(ABC):
    name: ClassVar[str]
    time_limit_s: ClassVar[float] = 30.0
    """An episode that has not succeeded by then has failed."""
    description: ClassVar[str]

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.layout: dict[str, Any] = self.sample(np.random.default_rng([seed, _hash(self.name)]))

    @abstractmethod
    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        """Draw the initial conditions (positions, sizes, shapes) from ``rng``."""

    @property
    @abstractmethod
    def start_ee(self) -> tuple[float, float, float]:
        """Where the EE hovers when the episode starts (m, W)."""

    @abstractmethod
    def xml(self) -> str:
        """Worldbody elements: fixtures and objects, at the drawn layout."""

    def setup(self, plant: Plant) -> None:  # noqa: B027 (optional hook)
        """Adjust the freshly built plant (e.g. close the jaws on a held object)."""

    @abstractmethod
    def success(self, plant: Plant) -> bool:
        """Whether the simulator's state counts as the task done."""

    @abstractmethod
    def scene(self, plant: Plant) -> dict[str, Array]:
        """Privileged object positions (m, W) for scripted pilots: what a sim knows and a real
        vehicle would need perception for."""

    def metrics(self, plant: Plant) -> dict[str, float]:
        """Task-space figures for the episode summary: how far the world is from done (the peg
        tip from the hole's axis, the valve's angle, the object from its spot, the drawer's
        extension), read from the simulator like ``success``."""
        return {}


def _hash(name: str) -> int:
    return sum((i + 1) * ord(c) for i, c in enumerate(name))


def body_pose(plant: Plant, body: str) -> tuple[Array, Array]:
    b = plant.data.body(body)
    return b.xpos.copy(), b.xmat.reshape(3, 3).copy()


def set_free_pose(plant: Plant, joint: str, pos: Array, R: Array) -> None:
    """Place a free body (its joint named ``joint``) and stop it."""
    from flyinghand.shared.rotations import matrix_to_quat

    m, d = plant.model, plant.data
    j = m.joint(joint)
    adr, dof = m.jnt_qposadr[j.id], m.jnt_dofadr[j.id]
    d.qpos[adr : adr + 3] = pos
    d.qpos[adr + 3 : adr + 7] = matrix_to_quat(R)
    d.qvel[dof : dof + 6] = 0.0
    mujoco.mj_forward(m, d)


def touching(plant: Plant, geoms_a: set[int], geoms_b: set[int]) -> bool:
    d = plant.data
    for k in range(d.ncon):
        c = d.contact[k]
        if (c.geom1 in geoms_a and c.geom2 in geoms_b) or (
            c.geom2 in geoms_a and c.geom1 in geoms_b
        ):
            return True
    return False


def body_geoms(plant: Plant, body: str) -> set[int]:
    m = plant.model
    b = m.body(body).id
    return {g for g in range(m.ngeom) if m.geom_bodyid[g] == b}


def jaw_geoms(plant: Plant) -> set[int]:
    m = plant.model
    return {m.geom("jaw_left").id, m.geom("jaw_right").id}

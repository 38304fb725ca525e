"""The twin's tasks: seeded layouts, and success detectors on states that should and should not
count."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from flyinghand.onboard.clock import LockstepClock
from flyinghand.onboard.twin.tasks import TASKS, UnknownTaskError, make_task
from flyinghand.onboard.twin.tasks.base import set_free_pose
from flyinghand.onboard.twin.tasks.open_and_retrieve import OBJECT_HALF
from flyinghand.onboard.twin.tasks.peg_in_hole import PEG_HALF_LENGTH
from flyinghand.onboard.twin.tasks.pick_and_place import SHAPES
from flyinghand.onboard.twin.twin import TwinBackend, TwinConfig
from flyinghand.shared.rotations import rot_x

ALONG_X = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # body z -> world x


@pytest.fixture
def twin(params, request):
    tw = TwinBackend(
        params,
        LockstepClock(0.01),
        TwinConfig(start="hover", cameras=False, task=request.param, task_seed=3),
    )
    tw.connect()
    yield tw
    tw.close()


def _set_joint(plant, name: str, value: float) -> None:
    m = plant.model
    plant.data.qpos[m.jnt_qposadr[m.joint(name).id]] = value
    mujoco.mj_forward(m, plant.data)


def test_layouts_are_drawn_from_the_seed():
    for name in TASKS:
        assert make_task(name, 5).layout == make_task(name, 5).layout
        assert make_task(name, 5).layout != make_task(name, 6).layout
    heights = [make_task("peg_in_hole", s).layout["hole_z"] for s in range(50)]
    assert 1.45 <= min(heights) < 1.47 and 1.53 < max(heights) <= 1.55
    shapes = {make_task("pick_and_place", s).layout["shape"] for s in range(50)}
    assert shapes == set(SHAPES)


def test_unknown_task_names_the_choices():
    with pytest.raises(UnknownTaskError, match="'peg_in_hol'.*peg_in_hole, rotate_valve"):
        make_task("peg_in_hol", 0)


@pytest.mark.parametrize("twin", list(TASKS), indirect=True)
def test_no_task_starts_done_or_crashed(twin):
    assert not twin.task.success(twin.plant)
    assert twin.crash_reason() is None


@pytest.mark.parametrize("twin", ["peg_in_hole"], indirect=True)
def test_peg_counts_only_when_its_tip_is_inside_the_hole(twin):
    task, plant = twin.task, twin.plant
    hole = task.hole_centre

    def tip_at(dx: float, dy: float) -> bool:
        tip = hole + np.array([dx, dy, 0.0])
        set_free_pose(plant, "peg", tip - np.array([PEG_HALF_LENGTH, 0, 0]), ALONG_X)
        return task.success(plant)

    assert tip_at(0.03, 0.0)
    assert tip_at(0.03, 0.02)
    assert not tip_at(0.01, 0.0)  # at the mouth, not in
    assert not tip_at(0.03, 0.03)  # beside the hole (only a detector would see it there)
    assert not tip_at(-0.05, 0.0)


@pytest.mark.parametrize("twin", ["rotate_valve"], indirect=True)
def test_valve_counts_after_one_loop_either_way(twin):
    task, plant = twin.task, twin.plant
    for angle, done in (
        (2 * np.pi, True),
        (-2 * np.pi, True),
        (np.deg2rad(300), False),
        (0, False),
    ):
        _set_joint(plant, "valve", angle)
        assert task.success(plant) is done, angle


@pytest.mark.parametrize("twin", ["pick_and_place"], indirect=True)
def test_object_counts_only_resting_upright_on_the_spot_and_let_go(twin):
    task, plant = twin.task, twin.plant
    sx, sy = task.layout["spot_xy"]
    rest = task.layout["table_z"] + task.half_height

    def place(x: float, y: float, z: float, R=None) -> bool:
        set_free_pose(plant, "object", np.array([x, y, z]), np.eye(3) if R is None else R)
        return task.success(plant)

    assert place(sx, sy, rest)
    assert place(sx + 0.02, sy, rest)
    assert not place(sx + 0.04, sy, rest)  # beside the spot
    assert not place(sx, sy, rest + 0.03)  # above it (still carried)
    assert not place(sx, sy, task.layout["table_z"] + 0.02, rot_x(np.pi / 2))  # lying down

    # Everything else right, but still touching a jaw pad: not placed. (The spot and table
    # height are moved to where the jaws are, so only the contact differs.)
    jaw = plant.data.geom("jaw_left").xpos.copy()
    half_y = SHAPES[task.layout["shape"]][1][1 if task.layout["shape"] in ("block", "bar") else 0]
    for gap, done in ((-0.001, False), (0.01, True)):
        centre = jaw + np.array([0.0, 0.004 + half_y + gap, 0.0])
        task.layout["spot_xy"] = (centre[0], centre[1])
        task.layout["table_z"] = centre[2] - task.half_height
        assert place(*centre) is done, gap


@pytest.mark.parametrize("twin", ["open_and_retrieve"], indirect=True)
def test_retrieved_needs_the_drawer_open_and_the_object_out_and_up(twin):
    task, plant = twin.task, twin.plant
    L = task.layout
    out = np.array([L["front_x"] - 0.05, L["cabinet_y"], L["floor_z"] + OBJECT_HALF[2] + 0.08])
    _set_joint(plant, "drawer", -0.15)
    set_free_pose(plant, "object", out, np.eye(3))
    assert task.success(plant)
    _set_joint(plant, "drawer", -0.05)  # barely opened
    assert not task.success(plant)
    _set_joint(plant, "drawer", -0.15)
    low = out - np.array([0.0, 0.0, 0.06])  # out in front but not lifted clear
    set_free_pose(plant, "object", low, np.eye(3))
    assert not task.success(plant)
    inside = out + np.array([0.06, 0.0, 0.0])  # lifted but still over the cabinet
    set_free_pose(plant, "object", inside, np.eye(3))
    assert not task.success(plant)

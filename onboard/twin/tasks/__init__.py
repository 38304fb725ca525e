"""The twin's manipulation tasks, after the paper's Experiment III, by their command-line names."""

from __future__ import annotations

from flyinghand.onboard.twin.tasks.base import Task
from flyinghand.onboard.twin.tasks.open_and_retrieve import OpenAndRetrieve
from flyinghand.onboard.twin.tasks.peg_in_hole import PegInHole
from flyinghand.onboard.twin.tasks.pick_and_place import PickAndPlace
from flyinghand.onboard.twin.tasks.rotate_valve import RotateValve

TASKS: dict[str, type[Task]] = {
    t.name: t for t in (PegInHole, RotateValve, PickAndPlace, OpenAndRetrieve)
}


class UnknownTaskError(ValueError):
    pass


def make_task(name: str, seed: int) -> Task:
    """The task ``name`` drawn from ``seed``."""
    try:
        cls = TASKS[name]
    except KeyError:
        raise UnknownTaskError(f"unknown task {name!r}: choose one of {', '.join(TASKS)}") from None
    return cls(seed)


__all__ = ["TASKS", "Task", "UnknownTaskError", "make_task"]

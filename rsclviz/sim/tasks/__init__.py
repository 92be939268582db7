"""The three tasks (`open_door`, `pick_place`, `reach`) and their registry."""

from __future__ import annotations

from rsclviz.errors import RsclvizError
from rsclviz.sim.tasks.base import ENV_STATE_DIM, ENV_STATE_NAMES, Task
from rsclviz.sim.tasks.open_door import OpenDoor
from rsclviz.sim.tasks.pick_place import PickPlace
from rsclviz.sim.tasks.reach import Reach

TASKS: dict[str, Task] = {t.name: t for t in (OpenDoor(), PickPlace(), Reach())}
TASK_NAMES = tuple(TASKS)


def get_task(name: str) -> Task:
    """The task called `name`; RsclvizError for an unknown name."""
    try:
        return TASKS[name]
    except KeyError:
        raise RsclvizError(f"unknown task {name!r} (choose from {', '.join(TASK_NAMES)})") from None


__all__ = ["ENV_STATE_DIM", "ENV_STATE_NAMES", "TASKS", "TASK_NAMES", "Task", "get_task"]

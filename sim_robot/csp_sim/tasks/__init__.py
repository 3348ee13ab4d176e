"""Task registry: name -> Task class, plus ``list_tasks`` / ``make_task``."""

from __future__ import annotations

from .base import ExpertAction, Task, TaskInfo
from .conveyor_pick import ConveyorPickTask
from .dart import DartTask
from .intercept import InterceptTask
from .peg_insert import PegInsertTask
from .press_key import PressKeyTask
from .reach import ReachTask
from .stack_thin import StackThinTask

TASKS: dict[str, type[Task]] = {
    cls.name: cls
    for cls in (
        ReachTask,
        PressKeyTask,
        StackThinTask,
        PegInsertTask,
        DartTask,
        InterceptTask,
        ConveyorPickTask,
    )
}

__all__ = ["TASKS", "ExpertAction", "Task", "TaskInfo", "get_task_class", "list_tasks", "make_task"]


def get_task_class(name: str) -> type[Task]:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {sorted(TASKS)}")
    return TASKS[name]


def make_task(name: str, variant: str | None = None) -> Task:
    """Instantiate a task; ``variant=None`` picks its default (first) variant."""
    cls = get_task_class(name)
    valid = list(cls.variants)
    if variant is None:
        variant = valid[0]
    if variant not in cls.variants:
        raise ValueError(f"unknown variant {variant!r} for task {name!r}; valid variants: {valid}")
    return cls(variant)


def list_tasks() -> list[TaskInfo]:
    out = []
    for name, cls in TASKS.items():
        variants = list(cls.variants)
        out.append(
            TaskInfo(
                name=name,
                instruction=cls.variants[variants[0]],
                variants=variants,
                instructions=dict(cls.variants),
                max_steps=cls.max_steps,
            )
        )
    return out

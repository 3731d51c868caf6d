"""Registry of the simulated contact tasks: `TASKS[name]` is the task class, `make(name, **overrides)`
builds it from its `default_config()` with fields replaced (e.g. `make("foam_stop", episode_seconds=4)`).

A task registers once (`register(TaskClass)`): the class carries everything the registry needs,
its `name`, its default config (`config_class`) and its scripted operator (`teleop_class`).
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Literal

from sim.tasks import board_wipe, bottle_press, foam_stop, plug_insert
from sim.tasks.base import ContactTask, State, TaskConfig
from sim.tasks.teleop import ScriptedTeleop

TASKS: dict[str, type[ContactTask]] = {}


def register(task_class: type[ContactTask]) -> type[ContactTask]:
    """Add a task under its `name` (unique), refusing one without a scripted operator."""
    name = getattr(task_class, "name", None)
    if not isinstance(name, str) or not name:
        raise TypeError(f"{task_class.__name__} needs a class attribute `name` (its registry name)")
    if name in TASKS:
        raise ValueError(f"task {name!r} is already registered ({TASKS[name].__name__})")
    teleop = getattr(task_class, "teleop_class", None)
    if not (isinstance(teleop, type) and issubclass(teleop, ScriptedTeleop)):
        raise TypeError(f"{task_class.__name__}.teleop_class must be its ScriptedTeleop subclass "
                        f"(sim.tasks.teleop), got {teleop!r}")
    TASKS[name] = task_class
    return task_class


for _task in (foam_stop.FoamStop, bottle_press.BottlePress, board_wipe.BoardWipe,
              plug_insert.PlugInsert, bottle_press.BottlePressHiddenPose):
    register(_task)

# The registered names as a type: tyro CLIs offer them as choices (`--task {board_wipe,...}`).
TaskName = Literal[tuple(sorted(TASKS))]


def make(name: str, **overrides) -> ContactTask:
    """Build a registered task; `overrides` replace fields of its default config."""
    if name not in TASKS:
        close = difflib.get_close_matches(name, list(TASKS), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise KeyError(f"unknown task {name!r}; registered: {sorted(TASKS)}.{hint}")
    cls = TASKS[name]
    config = cls.default_config()
    bad = set(overrides) - {f.name for f in dataclasses.fields(config)}
    if bad:
        raise TypeError(f"{name} config has no field(s) {sorted(bad)}; "
                        f"fields: {[f.name for f in dataclasses.fields(config)]}")
    return cls(dataclasses.replace(config, **overrides))


__all__ = ["TASKS", "ContactTask", "State", "TaskConfig", "TaskName", "make", "register"]

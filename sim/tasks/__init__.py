"""Registry of the simulated contact tasks: `TASKS[name]` is the task class, `make(name, **overrides)`
builds it from its `default_config()` with fields replaced (e.g. `make("foam_stop", episode_seconds=4)`).
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import importlib.util

from sim.tasks.base import ContactTask, State, TaskConfig

# name -> "module:Class". A module that does not exist (yet) is left out of TASKS; an import error
# inside an existing module is raised, not hidden.
_TASK_PATHS = {
    "foam_stop": "sim.tasks.foam_stop:FoamStop",
    "bottle_press": "sim.tasks.bottle_press:BottlePress",
    "board_wipe": "sim.tasks.board_wipe:BoardWipe",
    "plug_insert": "sim.tasks.plug_insert:PlugInsert",
}


def _load() -> dict[str, type[ContactTask]]:
    tasks = {}
    for name, path in _TASK_PATHS.items():
        module, cls = path.split(":")
        if importlib.util.find_spec(module) is None:
            continue
        tasks[name] = getattr(importlib.import_module(module), cls)
    return tasks


TASKS: dict[str, type[ContactTask]] = _load()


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


__all__ = ["TASKS", "ContactTask", "State", "TaskConfig", "make"]

"""The five tasks of the paper's simulation (Table I; results in Table III), one module each."""

from __future__ import annotations

import importlib

#: name -> "module:class", in the paper's order (Table III's rows)
TASKS: dict[str, str] = {
    "pick_place": "pick_place:PickPlace",
    "stack_by_size": "stack_by_size:StackBySize",
    "jenga": "jenga:Jenga",
    "domino_line": "domino_line:DominoLine",
    "mirror": "mirror:CleanMirror",
}


def task_names(selection: str = "") -> tuple[str, ...]:
    """The tasks of a selection: "" or "all" (every task, Table III's order) or comma-separated names."""
    if selection in ("", "all"):
        return tuple(TASKS)
    names = tuple(t.strip() for t in selection.split(",") if t.strip())
    unknown = [t for t in names if t not in TASKS]
    if unknown or not names:
        raise ValueError(f"Unknown sim task(s) {unknown or [selection]}: choose from {', '.join(TASKS)} (or all).")
    if len(set(names)) != len(names):
        raise ValueError(f"a sim task is named twice in {selection!r}.")
    return names


def get_task(name: str):
    """A new instance of the task `name` (a task keeps its episode's state: one per env)."""
    if name not in TASKS:
        raise ValueError(f"Unknown sim task {name!r}: choose from {', '.join(TASKS)}.")
    module, cls = TASKS[name].split(":")
    return getattr(importlib.import_module(f"{__name__}.{module}"), cls)()

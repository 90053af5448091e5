"""The skill categories of the paper's Fig. 6 for the 40 LIBERO tasks, by one written rule (ours).

The paper names three categories in its text: "Working Memory" and "Global & 3D Spatial Reasoning"
(Sec. IV-B, +11.5 %p and +9.0 %p) and tasks "that demand extreme local precision" (Fig. 6 caption;
Sec. IV-B and V). It publishes neither the figure's full list of categories nor which task is in which,
so the rule below is this project's (docs/libero.md, "Skill categories"). A task may be in several
categories; a task in none of the three is a "Single pick-and-place" (our name).

The rule reads only the task's instruction (hf-libero's `task.language`, what the policy sees) and its
BDDL goal predicates (`env.task_goals`); nothing is simulated.
"""

from __future__ import annotations

import functools
import re

from .env import SUITES, task_goals, task_languages

WORKING_MEMORY = "Working Memory"
SPATIAL = "Global & 3D Spatial Reasoning"
PRECISION = "Local Precision"
SINGLE = "Single pick-and-place"
CATEGORIES = (WORKING_MEMORY, SPATIAL, PRECISION, SINGLE)

#: the action an instruction's verb names; picking up and placing one object is one action
VERB_ACTIONS = {
    "pick": "place",
    "place": "place",
    "put": "place",
    "open": "open",
    "close": "close",
    "turn": "turn",
    "push": "push",
}
#: the action a BDDL goal predicate needs
GOAL_ACTIONS = {"on": "place", "in": "place", "open": "open", "close": "close", "turnon": "turn", "turnoff": "turn"}
#: actions done through a small contact (a drawer handle, a door, the stove knob, one side of an object)
FINE_ACTIONS = frozenset({"open", "close", "turn", "push"})
#: words that place an object or a target by a relation or by a level of the scene
SPATIAL_WORDS = frozenset({"between", "next", "center", "top", "middle", "bottom", "front", "back", "left", "right"})


def _words(language: str) -> list[str]:
    return re.findall(r"[a-z]+", language.lower())


def actions(language: str, goal: list[list[str]]) -> set[str]:
    """The actions the instruction names and the goal's predicates need (`VERB_ACTIONS`, `GOAL_ACTIONS`)."""
    named = {VERB_ACTIONS[w] for w in _words(language) if w in VERB_ACTIONS}
    return named | {GOAL_ACTIONS[p[0]] for p in goal if p[0] in GOAL_ACTIONS}


def steps(language: str, goal: list[list[str]]) -> int:
    """Sub-goals: the goal's predicates or the instruction's distinct actions, whichever is more."""
    return max(len(goal), len({VERB_ACTIONS[w] for w in _words(language) if w in VERB_ACTIONS}))


def locates_by_place(language: str) -> bool:
    """The instruction names a relation or a level of the scene, or picks an object named by where it is
    ("pick up the black bowl on the ramekin": a preposition inside the pick clause)."""
    first = language.lower().split(" and ")[0]
    picked_by_place = first.startswith("pick") and bool({"on", "in", "from"} & set(_words(first)))
    return picked_by_place or bool(SPATIAL_WORDS & set(_words(language)))


def task_skills(language: str, goal: list[list[str]]) -> tuple[str, ...]:
    """The rule: Working Memory with two or more sub-goals; Global & 3D Spatial Reasoning when the instruction
    locates by place; Local Precision when an action is fine (`FINE_ACTIONS`); else Single pick-and-place."""
    found = (
        (WORKING_MEMORY, steps(language, goal) >= 2),
        (SPATIAL, locates_by_place(language)),
        (PRECISION, bool(FINE_ACTIONS & actions(language, goal))),
    )
    return tuple(name for name, holds in found if holds) or (SINGLE,)


@functools.cache
def benchmark_tasks() -> dict[str, tuple[str, list[list[str]]]]:
    """`<suite>/<index>` -> (instruction, BDDL goal) of the 40 tasks of the four suites (hf-libero's files)."""
    return {
        f"{suite}/{i}": task
        for suite in SUITES
        for i, task in enumerate(zip(task_languages(suite), task_goals(suite), strict=True))
    }


def benchmark_skills() -> dict[str, tuple[str, ...]]:
    """`<suite>/<index>` -> its categories, for the 40 tasks of the four suites (no simulator)."""
    return {name: task_skills(language, goal) for name, (language, goal) in benchmark_tasks().items()}


def skills_markdown() -> str:
    """The assignment as a table: task, instruction, categories (`retovla libero skills`; docs/libero.md)."""
    skills = benchmark_skills()
    lines = ["| Task | Instruction | Skill categories |", "|---|---|---|"]
    lines += [
        f"| {name} | {language} | {', '.join(skills[name])} |" for name, (language, _) in benchmark_tasks().items()
    ]
    counts = ", ".join(f"{c} {sum(c in s for s in skills.values())}" for c in CATEGORIES)
    return "\n".join([*lines, "", f"Tasks per category ({len(skills)} tasks; a task may be in several): {counts}."])

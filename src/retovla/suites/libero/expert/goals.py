"""A task's BDDL goal as the expert reads it: its predicates (`Goal`), in the order they are done."""

from __future__ import annotations

from dataclasses import dataclass


class UnsupportedTaskError(ValueError):
    """The task's goal holds a predicate the scripted expert can not do honestly."""


#: LIBERO's goal predicates (`libero/envs/predicates`) the expert has a primitive for, with their arity
PREDICATES = {"on": 2, "in": 2, "open": 1, "close": 1, "turnon": 1, "turnoff": 1}


@dataclass(frozen=True)
class Goal:
    """One goal predicate: `relation` ("on" | "in" | "open" | "close" | "turnon" | "turnoff") of `obj`,
    and for "on" / "in" the `target` it goes on or into."""

    relation: str
    obj: str
    target: str | None = None


def parse_goals(goal_state: list[list[str]]) -> list[Goal]:
    """The task's goal predicates in the order the expert does them, else UnsupportedTaskError.

    LIBERO's goal is a conjunction, checked all at once at the end; the expert does one predicate after
    another. A `Close` is done last (LIBERO-10's "put the bowl in the drawer and close it" lists the
    Close first, yet the drawer must stay open for the bowl); otherwise the BDDL order is kept.
    """
    if not goal_state:
        raise UnsupportedTaskError("the goal is empty")
    goals = []
    for predicate in goal_state:
        name, args = predicate[0].lower(), predicate[1:]
        if PREDICATES.get(name) != len(args):
            raise UnsupportedTaskError(f"no primitive for the goal predicate {predicate} (known: {sorted(PREDICATES)})")
        goals.append(Goal(name, args[0], args[1] if len(args) == 2 else None))
    return sorted(goals, key=lambda g: g.relation == "close")


def parse_goal(goal_state: list[list[str]]) -> Goal:
    """The single `(On a b)` / `(In a b)` goal of a task, else UnsupportedTaskError (one pick-and-place)."""
    goals = parse_goals(goal_state)
    if len(goals) != 1 or goals[0].relation not in ("on", "in"):
        raise UnsupportedTaskError(f"goal {goal_state} is not one (On a b) / (In a b) predicate")
    return goals[0]

"""`DrawerSkill`: `Open` / `Close` of a drawer (a slide joint), by its handle."""

from __future__ import annotations

import numpy as np

from .articulated import Articulated
from .waypoints import DOWN, GRIPPER_CLOSED, GRIPPER_OPEN, UP, Waypoint


class DrawerSkill(Articulated):
    """Open or close a drawer (a slide joint) by its handle, the front-most box of the drawer's body.

    Open: above the handle the hand turns horizontal, pointing into the cabinet with the fingers one
    above the other, comes down in front of the handle and straight in, closes on the handle, pulls
    straight out until LIBERO's `is_open` holds, lets go and backs off (from above, so that it does not
    sweep the table on the way; an object right in front of the drawer is still in the way).
    Close: the closed fingers side by side along the handle, the hand tipped towards the cabinet, come
    down in front of the handle and push the drawer in until `is_close` holds, then back off.
    `opening` (m, from closed): pull only this far instead of until `is_open` (set by `_drawer_for`).
    """

    def __init__(self, env, fixture, joint: str, relation: str, opening: float | None = None) -> None:
        super().__init__(env, fixture, joint, relation)
        self.opening = opening

    def _holds(self) -> bool:
        if self.relation == "open" and self.opening is not None:
            return abs(self.qpos() - self._range_mean("close")) >= self.opening
        return super()._holds()

    def over(self, boxes: list[tuple[np.ndarray, np.ndarray]]) -> bool:
        """Whether the drawer, once open (LIBERO's `is_open`), stands over any of `boxes` ((centre, half) pairs,
        world frame) in the xy plane."""
        pull = self._pull_direction()
        travel = abs(self._range_mean("open") - self.qpos())
        return any(
            np.all(np.abs(centre[:2] + pull[:2] * travel - other[:2]) < half[:2] + other_half[:2])
            for centre, half in self._moving_geoms()
            for other, other_half in boxes
        )

    def _pull_direction(self) -> np.ndarray:
        """Unit world direction the drawer moves when opening."""
        return self._sense("open", "close") * self._axis()

    def _handle(self, pull: np.ndarray) -> tuple[np.ndarray, float]:
        """(centre (3,), half depth along `pull`) of the drawer's box farthest out along `pull`."""
        centre, half = max(self._moving_geoms(), key=lambda box: float(box[0] @ pull))
        return centre, float(np.abs(pull) @ half)

    def _make_plan(self) -> list[Waypoint]:
        if self._holds():
            return []
        pull = self._pull_direction()
        handle, depth = self._handle(pull)
        return self._pull_plan(pull, handle, depth) if self.relation == "open" else self._push_plan(pull, handle, depth)

    def _pull_plan(self, pull: np.ndarray, handle: np.ndarray, depth: float) -> list[Waypoint]:
        travel = abs(self._range_mean("open") - self.qpos()) + 0.02  # a little past the middle of "open"
        if self.opening is not None:  # part way (`_drawer_for`), 5 mm past it; the pull stops once `_holds`
            travel = self.opening - abs(self.qpos() - self._range_mean("close")) + 0.005

        # part way (goal/3: 12 cm for the bowl, which stands in front of the drawer, 14 cm under its handle) the hand
        # comes down from 5 cm above the handle, not 12, pulls at full speed, and waits for the fingers only as long as
        # they take (closed on the handle in 9 steps, open enough to back off in 6): LIBERO-Goal allows 300 steps
        high, fast, close, release = (0.12, 0.5, 12, 8) if self.opening is None else (0.05, 1.0, 10, 6)

        def wp(position, gripper, **kw) -> Waypoint:
            return Waypoint(np.asarray(position, dtype=float), gripper, approach=-pull, **kw)

        front = handle + pull * (depth + 0.015)  # the fingertips (1.2 cm ahead of the pads) just clear of it
        return [
            wp(front + UP * high, GRIPPER_OPEN, tolerance=0.015, max_steps=100),  # above, turned horizontal
            wp(front, GRIPPER_OPEN, tolerance=0.006, max_steps=60),  # straight down in front of the handle
            wp(handle, GRIPPER_OPEN, tolerance=0.005, max_steps=40),  # in: the pads above and below the handle
            wp(handle, GRIPPER_CLOSED, tolerance=1.0, hold_steps=close),
            wp(handle + pull * travel, GRIPPER_CLOSED, tolerance=0.005, max_steps=90, speed=fast, until=self._holds),
            wp(handle, GRIPPER_OPEN, tolerance=1.0, hold_steps=release, offset=np.zeros(3)),
            wp(handle, GRIPPER_OPEN, tolerance=0.02, max_steps=30, offset=pull * 0.08),
            # turn pointing down again here, clear of the drawer, not while sweeping over the table later
            Waypoint(handle, GRIPPER_OPEN, tolerance=0.02, max_steps=30, offset=UP * 0.08),
        ]

    def _push_plan(self, pull: np.ndarray, handle: np.ndarray, depth: float) -> list[Waypoint]:
        # the closed fingers side by side along the handle, the hand pointing down but tipped 40 degrees
        # towards the cabinet: upright, its body would reach 2.5 cm past the fingertips into the drawer
        # above before this one is in; tipped, the fingertips lead. They start 3 cm in front of the handle.
        tip = np.radians(40.0)
        approach = np.cos(tip) * DOWN - np.sin(tip) * pull
        start = handle + pull * (depth + 0.03) + UP * 0.01
        travel = abs(self.qpos()) + 0.03
        along = float(np.arctan2(pull[1], pull[0])) + np.pi / 2

        def wp(position, **kw) -> Waypoint:
            position = np.asarray(position, dtype=float)
            return Waypoint(position, GRIPPER_CLOSED, finger_angle=along, approach=approach, level_fingers=True, **kw)

        return [
            wp(start + UP * 0.10, tolerance=0.01, max_steps=100),
            wp(start, tolerance=0.006, max_steps=60),
            wp(start - pull * travel, tolerance=0.005, max_steps=120, speed=0.5, until=self._holds),
            wp(start, tolerance=0.02, max_steps=30, offset=pull * 0.05 + UP * 0.10),
        ]

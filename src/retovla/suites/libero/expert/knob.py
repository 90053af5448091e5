"""`KnobSkill`: `TurnOn` / `TurnOff` of the stove, by twisting its knob."""

from __future__ import annotations

import numpy as np

from .articulated import Articulated
from .waypoints import GRIPPER_CLOSED, GRIPPER_OPEN, UP, Waypoint


class KnobSkill(Articulated):
    """Turn the stove on or off as a hand turns a knob: grasp its grip over the hinge, twist the wrist.

    The grip is a bar along the knob body's local y (flat_stove.xml), 2.4 cm wide, on a low base. The
    open hand comes down over the hinge with the fingers closing across the bar, closes on it, and turns
    about the (vertical) hinge axis until LIBERO's `turn_on` (or `turn_off`) holds; then lets go and rises.
    """

    twist = 0.9  # rad the wrist turns at most (LIBERO's "on" starts at 0.5)

    def _make_plan(self) -> list[Waypoint]:
        if self._holds():
            return []
        turn = self._sense("turnon", "turnoff") if self.relation == "turnon" else self._sense("turnoff", "turnon")
        turn *= float(np.sign(self._axis()[2]))  # +1: counter-clockwise seen from above
        body = self.env.sim.model._model.jnt_bodyid[self.joint_id]
        grip = self.env.sim.data.body_xmat[body].reshape(3, 3)[:, 1]
        across = float(np.arctan2(grip[1], grip[0])) + np.pi / 2
        top = max(float(c[2] + h[2]) for c, h in self._moving_geoms())
        # the pads' lower edge (0.5 cm below the end effector) 2.3 cm down the grip, the fingertips above the base
        grasp = np.array([*self._anchor()[:2], top - 0.018])

        def wp(position, gripper, angle=across, **kw) -> Waypoint:
            return Waypoint(np.asarray(position, dtype=float), gripper, finger_angle=angle, **kw)

        return [
            wp(grasp + UP * 0.10, GRIPPER_OPEN, tolerance=0.008, max_steps=100),
            wp(grasp, GRIPPER_OPEN, tolerance=0.005, max_steps=60, speed=0.5),
            wp(grasp, GRIPPER_CLOSED, tolerance=1.0, hold_steps=12),
            wp(grasp, GRIPPER_CLOSED, angle=across + turn * self.twist, max_steps=60, until=self._holds),
            wp(grasp, GRIPPER_OPEN, tolerance=1.0, hold_steps=8, offset=np.zeros(3)),
            wp(grasp, GRIPPER_OPEN, tolerance=0.02, max_steps=40, offset=UP * 0.10),
        ]

"""`SlideSkill`: `On a region` of the table for an object wider than the open hand (a plate), slid there."""

from __future__ import annotations

import numpy as np

from .pick_place import PickPlaceExpert
from .waypoints import GRIPPER_CLOSED, GRIPPER_OPEN, UP, Waypoint


class SlideSkill(PickPlaceExpert):
    """Slide `goal.obj` along the table onto a region of it, held by its rim: `On` a region of the table for an
    object the open hand can not span across (a plate). (LIBERO's `On` for a region of the table tests the
    position only, up to 10 cm above the region: a plate carried there would count while still in the air.)

    The hand closes on the rim where it faces the region, the fingers along the radius, one in the dish and
    one outside, the fingertips at the table; then it moves level at that height, the object's far side on the
    table, the object (not the hand) aimed at the region's centre, until the object's centre is within
    `arrive` of it; it opens where it stands and rises. An object that slips out (`PickPlaceExpert._aim`) is
    taken again where it lies, the hand first lifted off it. On goal/5 the plate's other side stands by the
    cabinet, whose top an open hand pushing from there met (docs/libero.md, "The open-hand push").
    """

    arrive = 0.012  # the object's centre this close to the region's centre ends the slide (m)

    def _direction(self) -> np.ndarray:
        """(2,) horizontal unit vector from the object's centre to the region's centre."""
        towards = self.position(self.goal.target)[:2] - self.position(self.goal.obj)[:2]
        return towards / max(float(np.linalg.norm(towards)), 1e-6)

    def _arrived(self) -> bool:
        """The object's centre is within `arrive` of the region's, in the xy plane."""
        offset = self.position(self.goal.obj)[:2] - self.position(self.goal.target)[:2]
        return float(np.linalg.norm(offset)) < self.arrive

    def _make_plan(self) -> list[Waypoint]:
        if self._arrived():
            return []
        obj, d = self.position(self.goal.obj), self._direction()
        radius, top, bottom = self._geom_extent(self.goal.obj)
        # on the rim facing the region, 4 mm in from its outer boxes' centres; as low as the fingertips reach
        grasp = np.array([*(obj[:2] + d * (radius - 0.004)), max(top - 0.012, bottom + 0.014)])
        angle = float(np.arctan2(d[1], d[0]))  # the fingers close along the radius, across the rim
        self.held_offset = obj - grasp  # (`self.spot` stays 0: the region's centre)
        place = np.array([*(self.position(self.goal.target)[:2] - self.held_offset[:2]), grasp[2]])

        def wp(position, gripper, **kw) -> Waypoint:
            return Waypoint(np.asarray(position, dtype=float), gripper, finger_angle=angle, **kw)

        above = grasp + UP * self.approach_height
        rise = [wp(grasp, GRIPPER_OPEN, tolerance=0.02, max_steps=20, offset=UP * 0.05)] if self.regrasps else []
        return [
            *rise,  # off the table beside the object before the hand moves to take it again
            *self._pass_over(above, wp),
            wp(above, GRIPPER_OPEN, tolerance=0.015, max_steps=80),
            wp(grasp, GRIPPER_OPEN, tolerance=0.008, max_steps=40),
            wp(grasp, GRIPPER_CLOSED, tolerance=1.0, hold_steps=15),
            wp(place, GRIPPER_CLOSED, tolerance=0.0, max_steps=160, speed=0.3, carry=True, until=self._arrived),
            wp(place, GRIPPER_OPEN, tolerance=1.0, hold_steps=8, offset=np.zeros(3)),  # opened where it stands
            wp(place, GRIPPER_OPEN, tolerance=0.02, max_steps=40, offset=UP * 0.10),
        ]

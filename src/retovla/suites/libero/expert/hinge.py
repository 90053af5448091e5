"""`HingeDoorSkill`: `Close` (or `Open`) of a door on a vertical hinge (the microwave's), pushed along its arc."""

from __future__ import annotations

import numpy as np

from .articulated import Articulated
from .goals import UnsupportedTaskError
from .waypoints import GRIPPER_CLOSED, UP, Waypoint

HAND_HALF_THICKNESS = 0.035  # m: the Panda hand's box, 6.9 cm across its fingers' axis (its collision geom)
PALM_HALF_LENGTH = 0.104  # m: the same box along the fingers' axis
PRESS = 0.01  # m: how far into the door's face the hand is aimed, so that it keeps pushing
ARC_STEP = 0.15  # rad between the waypoints along the arc


def _turn(vector: np.ndarray, angle: float) -> np.ndarray:
    """(3,) `vector` turned `angle` rad about world z (counter-clockwise seen from above)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * vector[0] - s * vector[1], s * vector[0] + c * vector[1], vector[2]])


class HingeDoorSkill(Articulated):
    """Push a door on a vertical hinge until LIBERO's test of its joint holds (`is_close`, or `is_open`).

    The hand points down with its closed fingers, the fingers' axis along the door, so that the side of the hand
    (6.9 cm thick; the palm 2.5-12.6 cm above the end effector) lies flat against the door's face, `contact` along
    the door from the hinge. It comes down beside the door, on the face that trails the motion (closing: the outer
    face, with the handle), a little behind where the door stands, and follows the door's arc about the hinge
    `ARC_STEP` rad at a time, aimed `PRESS` into the face, past the far end of the wanted range (so that the door is
    pressed against its stop); then backs off and rises.
    """

    contact = 0.55  # where along the door the hand pushes closing it, as a share of its length from the hinge
    overshoot = 0.15  # rad past the wanted range's middle (or `to`)

    def __init__(self, env, fixture, joint: str, relation: str, to: float | None = None, needed=None) -> None:
        super().__init__(env, fixture, joint, relation)
        self.to = to  # push only until the joint passes this (rad), instead of LIBERO's test (a door opened wider)
        self.needed = needed  # () -> bool: asked at the first step; False leaves the door as it stands

    def _other(self) -> str:
        return {"close": "open", "open": "close"}[self.relation]

    def _holds(self) -> bool:
        if self.to is None:
            return super()._holds()
        return (self.qpos() - self.to) * self._sense(self.relation, self._other()) >= 0

    def _moving_geoms(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(world centre, world half extents) of each collision geom the hinge moves (`_oriented`, axis-aligned)."""
        return [(centre, np.abs(rotation) @ half) for centre, rotation, half in self._oriented()]

    def _oriented(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(world centre (3,), rotation (3, 3), local half extents (3,)) of each collision box the hinge moves: the
        microwave's door hangs on a body under the joint's (`microdoorroot`), not on the joint's own."""
        model, data = self.env.sim.model._model, self.env.sim.data._data
        root, boxes = model.jnt_bodyid[self.joint_id], []
        for g in range(model.ngeom):
            body = model.geom_bodyid[g]
            while body not in (0, root):
                body = model.body_parentid[body]
            if body == root and model.geom_contype[g] + model.geom_conaffinity[g]:
                rotation = data.geom_xmat[g].reshape(3, 3)
                boxes.append((data.geom_xpos[g] + rotation @ model.geom_aabb[g][:3], rotation, model.geom_aabb[g][3:]))
        return boxes

    def _door(self, spin: float) -> tuple[np.ndarray, np.ndarray, float, float, float]:
        """(`along` (3,): from the hinge along the door; `lead` (3,): the way its free edge moves; its length from
        the hinge; how far its trailing face (with whatever stands on it: the handle, closing) reaches behind the
        hinge's plane; its lower edge's height), from the corners of its collision boxes as they stand (their
        world-axis bounds, for a door turned 114 degrees, stood 2.5 cm off its face and the hand lagged behind it)."""
        boxes, anchor = self._oriented(), self._anchor()
        centre, rotation, half = max(boxes, key=lambda box: float(np.prod(box[2])))  # the door, not its handle
        flat = [i for i in range(3) if abs(rotation[2, i]) < 0.5]  # its horizontal local axes
        along = rotation[:, max(flat, key=lambda i: half[i])].copy()
        along[2] = 0.0
        along /= max(float(np.linalg.norm(along)), 1e-9)
        if along @ (centre - anchor) < 0:
            along = -along
        lead = spin * np.cross(UP, along)
        corners = [c + r @ (h * (2 * np.array(s) - 1)) for c, r, h in boxes for s in np.ndindex(2, 2, 2)]
        length = max(float((corner - anchor) @ along) for corner in corners)
        trailing = max(float((anchor - corner) @ lead) for corner in corners)
        return along, lead, length, trailing, min(float(corner[2]) for corner in corners)

    def _make_plan(self) -> list[Waypoint]:
        if self._holds() or (self.needed is not None and not self.needed()):
            return []
        axis, anchor = self._axis(), self._anchor()
        if abs(axis[2]) < 0.95:
            raise UnsupportedTaskError(f"{self.joint} is no vertical hinge: no primitive to {self.relation} it")
        sense = self._sense(self.relation, self._other())  # +1: the wanted range lies at higher qpos
        spin = sense * float(np.sign(axis[2]))  # +1: the door turns counter-clockwise seen from above
        along, lead, length, trailing, bottom = self._door(spin)
        offset = trailing + HAND_HALF_THICKNESS - PRESS
        # opened wider (`to`) from its inner face, the hand pushes near the hinge, the palm's outer end 2.6 cm short of
        # the free edge: pushing at `contact`, that end swept 5 cm past the free edge into the mug beside the door
        radius = self.contact * length if self.to is None else length - PALM_HALF_LENGTH - 0.026
        z = bottom + 0.025  # the pads 2.5 cm above the door's lower edge, the palm's side over its face
        target = (self._range_mean(self.relation) if self.to is None else self.to) + sense * self.overshoot
        sweep = spin * abs(target - self.qpos())  # rad the door turns, about +z

        def at(angle: float, extra: float = 0.0, **kw) -> Waypoint:
            u, forward = _turn(along, angle), _turn(lead, angle)
            position = anchor + radius * u - (offset + extra) * forward
            position[2] = z
            return Waypoint(position, GRIPPER_CLOSED, finger_angle=float(np.arctan2(u[1], u[0])), **kw)

        behind = at(-spin * ARC_STEP, extra=0.03, tolerance=0.015, max_steps=60)  # off the face, further open
        steps = max(1, int(np.ceil(abs(sweep) / ARC_STEP)))
        arc = [at(sweep * k / steps, tolerance=0.015, max_steps=30, until=self._holds) for k in range(1, steps + 1)]
        arc[-1].tolerance, arc[-1].max_steps = 0.003, 60  # past the stop: only LIBERO's test (or the steps) ends it
        end, angle = arc[-1].position, arc[-1].finger_angle
        return [
            Waypoint(behind.position + UP * 0.2, GRIPPER_CLOSED, 0.015, 100, finger_angle=behind.finger_angle),
            behind,
            *arc,
            Waypoint(end, GRIPPER_CLOSED, 0.02, 30, finger_angle=angle, offset=-_turn(lead, sweep) * 0.06),
            Waypoint(end, GRIPPER_CLOSED, 0.02, 30, finger_angle=angle, offset=UP * 0.1),
        ]

"""`Articulated`: what the primitives that move one joint of a fixture (a drawer, a knob) share."""

from __future__ import annotations

import numpy as np

from .waypoints import Skill


class Articulated(Skill):
    """A primitive that moves one joint of a fixture until LIBERO's own test of that joint holds.

    `fixture` is LIBERO's fixture object (its `is_open` / `is_close` / `turn_on` / `turn_off` test one
    joint position, and `object_properties["articulation"]` holds the ranges those tests use); `joint`
    the joint's name in the model. `_holds()` asks LIBERO's test on `sim.data.qpos`.
    """

    def __init__(self, env, fixture, joint: str, relation: str) -> None:
        super().__init__(env)
        self.fixture, self.joint, self.relation = fixture, joint, relation
        self.joint_id = env.sim.model.joint_name2id(joint)

    def qpos(self) -> float:
        return float(self.env.sim.data.qpos[self.env.sim.model.get_joint_qpos_addr(self.joint)])

    def _holds(self) -> bool:
        test = {"open": "is_open", "close": "is_close", "turnon": "turn_on", "turnoff": "turn_off"}[self.relation]
        return bool(getattr(self.fixture, test)(self.qpos()))

    def _range_mean(self, kind: str) -> float:
        return float(np.mean(self.fixture.object_properties["articulation"][f"default_{kind}_ranges"]))

    def _sense(self, towards: str, away: str) -> float:
        """+1 when reaching the `towards` range raises the joint position, else -1."""
        return float(np.sign(self._range_mean(towards) - self._range_mean(away)))

    def _axis(self) -> np.ndarray:
        return np.array(self.env.sim.data.xaxis[self.joint_id])

    def _anchor(self) -> np.ndarray:
        return np.array(self.env.sim.data.xanchor[self.joint_id])

    def _moving_geoms(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(world centre, world half extents) of each collision geom of the body the joint moves."""
        model, data = self.env.sim.model._model, self.env.sim.data._data
        body = model.jnt_bodyid[self.joint_id]
        boxes = []
        for g in range(model.ngeom):
            if model.geom_bodyid[g] != body or model.geom_contype[g] == 0:
                continue
            rotation = data.geom_xmat[g].reshape(3, 3)
            centre = data.geom_xpos[g] + rotation @ model.geom_aabb[g][:3]
            boxes.append((centre, np.abs(rotation) @ model.geom_aabb[g][3:]))
        return boxes

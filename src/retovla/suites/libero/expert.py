"""A scripted pick-and-place expert for LIBERO, driven by the task's own BDDL goal.

The expert reads what to move and where from the task, never from its language: the goal
`(On <object> <target>)` or `(In <object> <target>)` in `parsed_problem["goal_state"]` names both,
their poses come from `sim.data.body_xpos`, and success is LIBERO's own predicate
(`env.check_success()`). Tasks whose goal is anything else (open a drawer, turn on the stove, two
goals at once) are refused with `UnsupportedTaskError`, so no demonstration is faked.

Control: OSC_POSE deltas at 20 Hz, a[0:3] = position (the controller moves at most 0.05 m per unit),
a[3:6] = world-frame axis-angle (a[3:5] keep the hand pointing straight down, a[5] turns it about z
so the fingers close along the chosen direction), a[6] = gripper (-1 open, +1 close). The plan is a
list of waypoints (above the grasp, down, close, a slow first lift, up, above the target, down, open,
up), each followed with a clipped proportional step until the end effector is within tolerance;
while carrying, the object (not the hand) is aimed at the target; an object lost on the way is
grasped again from where it lies (twice at most).

Grasps: candidates are scored by ray casts over the fingertips' and the hand's footprint (a finger or
the palm landing on other geometry disqualifies a candidate). A bowl is taken by its rim, on one of
its four sides (there the wall runs across the fingers), preferring the side farther from other
objects; any other object at its centre, 3 cm below its top (never so low that the fingertips touch
the table), with the fingers across its narrower side (world x/y span of its collision boxes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRIPPER_OPEN, GRIPPER_CLOSED = -1.0, 1.0
POSITION_GAIN = 20.0  # action units per metre of error (1 unit = 0.05 m of controller motion)
TILT_GAIN = 2.0  # action units per radian of tilt away from pointing straight down
YAW_GAIN = 3.0  # action units per radian of yaw error (1 unit = 0.5 rad of controller rotation)


class UnsupportedTaskError(ValueError):
    """The task's goal is not a single pick-and-place the scripted expert can do honestly."""


@dataclass(frozen=True)
class Goal:
    """What the BDDL goal asks: put `obj` `relation` ("on" | "in") `target`."""

    relation: str
    obj: str
    target: str


def parse_goal(goal_state: list[list[str]]) -> Goal:
    """The single `(On a b)` / `(In a b)` goal of a task, else UnsupportedTaskError."""
    if len(goal_state) != 1 or len(goal_state[0]) != 3 or goal_state[0][0].lower() not in ("on", "in"):
        raise UnsupportedTaskError(f"goal {goal_state} is not one (On a b) / (In a b) predicate")
    relation, obj, target = goal_state[0]
    return Goal(relation.lower(), obj, target)


@dataclass
class Waypoint:
    position: np.ndarray  # (3,) end-effector target, world frame
    gripper: float
    tolerance: float = 0.01  # metres
    max_steps: int = 60
    hold_steps: int = 0  # steps to stay once reached (lets the gripper close/open)
    carry: bool = False  # xy follows the target minus the held object's live offset from the fingers
    finger_angle: float = np.pi / 2  # direction the fingers close along, in the xy plane (start pose: y)
    slow: bool = False  # at most a quarter of full speed (the first centimetres of a lift)


class PickPlaceExpert:
    """Closed-loop scripted expert for one episode of a LIBERO pick-and-place task.

    `env` is LIBERO's problem env (`LiberoEnv._env.env`, a robosuite env with `sim`, `objects_dict`,
    `object_sites_dict`, `parsed_problem`). Call `act(eef_pos, eef_mat)` each step; it returns the 7-D action.
    """

    approach_height = 0.10
    lift_height = 0.18
    place_clearance = 0.02  # gap between the held object's bottom and the target's top at release
    max_regrasps = 2

    def __init__(self, env) -> None:
        self.env = env
        self.goal = parse_goal(env.parsed_problem["goal_state"])
        if self.goal.obj not in env.objects_dict:
            raise UnsupportedTaskError(f"{self.goal.obj} is a fixture, not a movable object")
        self.plan: list[Waypoint] | None = None
        self.index = 0
        self.steps_in_waypoint = 0
        self.held_for = 0
        self.regrasps = 0

    # --- poses ---------------------------------------------------------------------------------------
    def _body_id(self, name: str) -> int:
        return self.env.obj_body_id[name]

    def position(self, name: str) -> np.ndarray:
        """(3,) world position of an object or fixture body; for a site region, the site's position."""
        if name in self.env.obj_body_id:
            return np.array(self.env.sim.data.body_xpos[self._body_id(name)])
        if name in self.env.object_sites_dict:
            site = self.env.object_sites_dict[name]
            return np.array(self.env.sim.data.get_site_xpos(site.name))
        raise UnsupportedTaskError(f"no body or site named {name}")

    def _geom_extent(self, name: str) -> tuple[float, float, float]:
        """(largest horizontal distance of a collision geom's centre from the body, top z, bottom z), world frame.

        Each geom's bounding box (`geom_aabb`, in the geom's frame) is turned into world extents with
        the geom's rotation, so a box lying flat and a standing bottle both get their true height.
        """
        model, data = self.env.sim.model._model, self.env.sim.data._data
        root = self._body_id(name)
        radius, top, bottom = 0.0, -np.inf, np.inf
        centre = data.xpos[root]
        for g in range(model.ngeom):
            if not self._owned_by(g, name) or model.geom_contype[g] == 0:
                continue
            rotation = data.geom_xmat[g].reshape(3, 3)
            local_centre, half = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
            world_centre = data.geom_xpos[g] + rotation @ local_centre
            extent = np.abs(rotation) @ half  # world-axis half extents of the rotated box
            radius = max(radius, float(np.linalg.norm(world_centre[:2] - centre[:2])))  # a bowl: its rim
            top = max(top, float(world_centre[2] + extent[2]))
            bottom = min(bottom, float(world_centre[2] - extent[2]))
        if not np.isfinite(top):
            top = bottom = float(centre[2])
        return radius, top, bottom

    def _spans(self, name: str) -> tuple[float, float]:
        """World x and y spans (m) of a body's collision geoms' bounding boxes."""
        model, data = self.env.sim.model._model, self.env.sim.data._data
        low, high = np.full(2, np.inf), np.full(2, -np.inf)
        for g in range(model.ngeom):
            if not self._owned_by(g, name) or model.geom_contype[g] == 0:
                continue
            rotation = data.geom_xmat[g].reshape(3, 3)
            centre = data.geom_xpos[g] + rotation @ model.geom_aabb[g][:3]
            extent = np.abs(rotation) @ model.geom_aabb[g][3:]
            low, high = np.minimum(low, centre[:2] - extent[:2]), np.maximum(high, centre[:2] + extent[:2])
        return float(high[0] - low[0]), float(high[1] - low[1])

    # --- plan ----------------------------------------------------------------------------------------
    def _owned_by(self, geom: int, name: str) -> bool:
        model = self.env.sim.model._model
        root, body = self._body_id(name), model.geom_bodyid[geom]
        while body not in (0, root):
            body = model.body_parentid[body]
        return body == root

    def _blocked(self, point: np.ndarray, finger_angle: float) -> int:
        """How many rays over the hand's footprint at a grasp hit something other than the picked object.

        Rays are cast straight down from 0.3 m above: three across each fingertip pad (fingers 0.04 m
        either side of `point` along `finger_angle`; a hit above `point` + 1 cm blocks), and over the
        hand itself (0.1 m either side along the fingers, 0.03 m across; the palm's underside is about
        5 cm above the fingertips, so a hit above `point` + 4 cm blocks).
        """
        import mujoco

        model, data = self.env.sim.model._model, self.env.sim.data._data
        along = np.array([np.cos(finger_angle), np.sin(finger_angle), 0.0])
        across = np.array([-along[1], along[0], 0.0])
        rays = [(side * 0.04, off, 0.01) for side in (-1.0, 1.0) for off in (-0.01, 0.0, 0.01)]
        rays += [(a, off, 0.04) for a in (-0.1, -0.06, 0.06, 0.1) for off in (-0.03, 0.03)]
        hits, geom = 0, np.zeros(1, dtype=np.int32)
        for a, off, margin in rays:
            start = point + a * along + off * across + np.array([0, 0, 0.3])
            dist = mujoco.mj_ray(model, data, start, np.array([0, 0, -1.0]), None, 1, -1, geom)
            if dist < 0 or geom[0] < 0:
                continue
            if start[2] - dist > point[2] + margin and not self._owned_by(int(geom[0]), self.goal.obj):
                hits += 1
        return hits

    def _clearance(self, point: np.ndarray) -> float:
        """Horizontal distance from `point` to the nearest object other than the one picked."""
        others = [n for n in self.env.objects_dict if n != self.goal.obj]
        if not others:
            return np.inf
        return min(float(np.linalg.norm(self.position(n)[:2] - point[:2])) for n in others)

    def _grasp(self) -> tuple[np.ndarray, float]:
        """(eef grasp point (3,), finger angle in the xy plane): the free side with the most room."""
        obj = self.position(self.goal.obj)
        radius, top, bottom = self._geom_extent(self.goal.obj)
        if "bowl" in self.goal.obj:
            # rim grasp: on a side where the rim runs across the fingers; fingertips (1 cm below the eef) 2 cm in
            r = radius - 0.004
            candidates = [(np.array([obj[0], obj[1] + sy * r, top - 0.012]), np.pi / 2) for sy in (-1.0, 1.0)] + [
                (np.array([obj[0] + sx * r, obj[1], top - 0.012]), 0.0) for sx in (-1.0, 1.0)
            ]
        else:
            # 3 cm below the top, but the fingertips (1 cm below the eef) 1 cm clear of the table under a flat object
            point = np.array([obj[0], obj[1], max(top - 0.03, bottom + 0.02)])
            # the fingers close along the object's narrower side (world x or y span of its collision boxes)
            span_x, span_y = self._spans(self.goal.obj)
            narrow = 0.0 if span_x < span_y else np.pi / 2
            other = np.pi / 2 - narrow
            return min([(point, narrow), (point, other)], key=lambda c: (self._blocked(*c), c[1] != narrow))
        return min(candidates, key=lambda c: (self._blocked(*c), -self._clearance(c[0]), c[1] != np.pi / 2))

    def _make_plan(self) -> list[Waypoint]:
        grasp, angle = self._grasp()
        obj = self.position(self.goal.obj)
        _, _, obj_bottom = self._geom_extent(self.goal.obj)
        offset = obj - grasp  # where the object sits relative to the fingers, kept while carried
        target = self.position(self.goal.target)
        if self.goal.target in self.env.obj_body_id:
            _, target_top, _ = self._geom_extent(self.goal.target)
        else:
            target_top = target[2]
        if self.goal.relation == "in":
            target_top = target[2] + 0.02  # drop into a container from just above its floor level
        # release height: object bottom `place_clearance` above the target's top
        release_z = target_top + self.place_clearance + (grasp[2] - obj_bottom)
        carry_z = max(release_z, grasp[2]) + self.lift_height
        place_xy = target[:2] - offset[:2]

        def wp(position, gripper, **kw) -> Waypoint:
            return Waypoint(np.asarray(position, dtype=float), gripper, finger_angle=angle, **kw)

        return [
            wp(grasp + np.array([0, 0, self.approach_height]), GRIPPER_OPEN, tolerance=0.015, max_steps=80),
            wp(grasp, GRIPPER_OPEN, tolerance=0.008, max_steps=40),
            wp(grasp, GRIPPER_CLOSED, tolerance=1.0, hold_steps=15),
            wp(grasp + np.array([0, 0, 0.04]), GRIPPER_CLOSED, tolerance=0.01, max_steps=25, slow=True),
            wp([grasp[0], grasp[1], carry_z], GRIPPER_CLOSED, tolerance=0.02, max_steps=60),
            wp([*place_xy, carry_z], GRIPPER_CLOSED, tolerance=0.01, max_steps=80, carry=True),
            wp([*place_xy, release_z], GRIPPER_CLOSED, tolerance=0.008, max_steps=50, carry=True),
            wp([*place_xy, release_z], GRIPPER_OPEN, tolerance=1.0, hold_steps=8),
            wp([*place_xy, carry_z], GRIPPER_OPEN, tolerance=0.02, max_steps=40),
        ]

    @property
    def done(self) -> bool:
        """True once the plan is finished or given up (the episode should have succeeded by then)."""
        return self.plan is not None and self.index >= len(self.plan)

    def _holding(self, eef: np.ndarray) -> bool:
        """The picked object is within reach of the fingers (it came up with them)."""
        return float(np.linalg.norm(self.position(self.goal.obj) - eef)) < 0.12

    def act(self, eef: np.ndarray, eef_mat: np.ndarray) -> np.ndarray:
        """(7,) action for the end effector at `eef` (3,) with orientation matrix `eef_mat` (3, 3).

        A grasp that lost the object (seen while carrying) is planned again from the object's new pose,
        at most `max_regrasps` times; then the expert gives up (`done`), and the episode fails.
        """
        if self.plan is None:
            self.plan = self._make_plan()
        action = np.zeros(7, dtype=np.float32)
        if self.done:
            action[6] = GRIPPER_OPEN
            return action
        wp = self.plan[self.index]
        goal = wp.position.copy()
        if wp.carry:
            if not self._holding(eef):
                if self.regrasps >= self.max_regrasps:
                    self.index = len(self.plan)
                    return self.act(eef, eef_mat)
                self.regrasps += 1
                self.plan, self.index, self.steps_in_waypoint, self.held_for = self._make_plan(), 0, 0, 0
                return self.act(eef, eef_mat)
            # the object may slip in the fingers: aim the object, not the hand, at the target
            held = self.position(self.goal.obj) - eef
            goal[:2] = self.position(self.goal.target)[:2] - held[:2]
        error = goal - eef
        limit = 0.25 if wp.slow else 1.0
        action[:3] = np.clip(POSITION_GAIN * error, -limit, limit)
        # orientation (world-frame axis-angle deltas): keep the approach axis (third column) pointing down,
        # and turn about z so the fingers (first column; symmetric, so mod pi) close along the chosen direction
        tilt = np.cross(eef_mat[:, 2], np.array([0.0, 0.0, -1.0]))
        current = np.arctan2(eef_mat[1, 0], eef_mat[0, 0])
        yaw_error = (wp.finger_angle - current + np.pi / 2) % np.pi - np.pi / 2
        action[3:5] = np.clip(TILT_GAIN * tilt[:2], -1.0, 1.0)
        action[5] = np.clip(YAW_GAIN * yaw_error, -1.0, 1.0)
        action[6] = wp.gripper
        self.steps_in_waypoint += 1
        reached = np.linalg.norm(error) <= wp.tolerance and abs(yaw_error) < 0.1
        if reached:
            self.held_for += 1
        if (reached and self.held_for > wp.hold_steps) or self.steps_in_waypoint >= wp.max_steps:
            self.index += 1
            self.steps_in_waypoint = self.held_for = 0
        return action

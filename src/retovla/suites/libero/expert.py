"""A scripted expert for LIBERO, driven by the task's own BDDL goal: one primitive per goal predicate.

The expert reads what to do from the task, never from its language: `parsed_problem["goal_state"]`
holds one or more predicates (LIBERO's `On`, `In`, `Open`, `Close`, `TurnOn`, `TurnOff`; LIBERO-10
has two or three), done one after another by `TaskExpert` (`parse_goals` does a `Close` last, since a
drawer closed first would shut out what goes in). Poses come from the simulator (`sim.data`), a
joint's state from `sim.data.qpos` judged by LIBERO's own test of that joint (`is_open`, `turn_on`,
...), and success is LIBERO's own predicate over the whole goal (`env.check_success()`). A predicate
with no primitive (`Up`, a hinged door, an `In` under a fixture's roof such as the microwave's) raises
`UnsupportedTaskError`, so no demonstration is faked. The primitives:

- `PickPlaceExpert`: `On a b` / `In a b`, a grasp and a carry (below); an `In` into a closed drawer
  first opens it.
- `SlideSkill`: `On a region` of the table for an object wider than the open hand (a plate): held by its
  rim and slid along the table, aimed live at the region's centre.
- `DrawerSkill`: `Open` / `Close` of a drawer (a slide joint): the hand, turned horizontal, grasps the
  handle (the drawer's front-most box) from the front and pulls; closing pushes the handle in.
- `KnobSkill`: `TurnOn` / `TurnOff` of the stove: the hand grasps the knob's grip over its hinge and
  twists the wrist.
- `HomeSkill`: back to the start pose after a horizontal grasp, before the next primitive.

Control: OSC_POSE deltas at 20 Hz, a[0:3] = position (the controller moves at most 0.05 m per unit),
a[3:6] = world-frame axis-angle that tilts the hand's approach axis onto the waypoint's (straight
down, or horizontal for a drawer's handle) and twists it about that axis so the fingers close along
the chosen direction (`orientation_action`), a[6] = gripper (-1 open, +1 close). Each primitive is a
list of waypoints, each followed with a clipped proportional step until the end effector is within
tolerance, a step limit runs out, or (for a joint) LIBERO's test of the joint holds. Pick-and-place:
above the grasp (high enough to pass over the other objects on the way), down, close, a slow first
lift, up, above the target, down, open, up; while carrying, the object (not the hand) is aimed at the
target; an object lost on the way is grasped again from where it lies (twice at most).

Grasps: candidates are scored by ray casts over the fingertips' and the hand's footprint (a finger or
the palm landing on other geometry disqualifies a candidate). A bowl is taken by its rim, on one of
its four sides (there the wall runs across the fingers), preferring the side farther from other
objects; a mug (hollow, wider than the open hand both ways) across its wall, one finger in the cup; any
other object at its centre, 3 cm below its top (a flat one 1.4 cm above its bottom, where the fingertips
reach the table), with the fingers across its narrower side (world x/y span of its collision boxes); one
too long for the open hand the other way (a cream cheese box) whose neighbour stands under the palm there is
taken turned up to 30 degrees and moved along it, where the palm's footprint meets nothing tall. A
plate going onto a region of the table is held by its rim and slid there (`SlideSkill`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

GRIPPER_OPEN, GRIPPER_CLOSED = -1.0, 1.0
POSITION_GAIN = 20.0  # action units per metre of error (1 unit = 0.05 m of controller motion)
TILT_GAIN = 2.0  # action units per radian of tilt away from pointing straight down
YAW_GAIN = 3.0  # action units per radian of yaw error (1 unit = 0.5 rad of controller rotation)
STALL_DISTANCE = 0.002  # metres: a hand that moves less than this over a waypoint's `stall_steps` has stalled
STALL_STEPS = 10  # a pick-and-place waypoint's `stall_steps`
DOWN, UP = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])
HAND_OPEN = 0.08  # m: the Panda's fingers fully open; a grasp across a wider span pushes the object away
SLIDE_SPAN = 0.10  # m: an object wider than this both ways goes onto a region of the table slid, not carried
DRAWER_MARGIN = 0.015  # m: a drawer opened only as far as an object needs is opened its span and this
DRAWER_LIFT = 0.08  # m: the carry's height above the release into a part-opened drawer (else lift_height)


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


@dataclass
class Waypoint:
    position: np.ndarray  # (3,) end-effector target, world frame
    gripper: float
    tolerance: float = 0.01  # metres
    max_steps: int = 60
    hold_steps: int = 0  # steps to stay once reached (lets the gripper close/open)
    carry: bool = False  # xy follows the target minus the held object's live offset from the fingers
    finger_angle: float = np.pi / 2  # direction the fingers close along, in the xy plane (start pose: y)
    speed: float = 1.0  # largest action magnitude per axis (0.25: the first centimetres of a lift)
    until: Callable[[], bool] | None = None  # move on as soon as this holds (a joint far enough)
    # > 0: move on once the hand has stalled this many steps short of the waypoint (the controller at the edge
    # of the arm's reach, the elbow straight: waiting until `max_steps` gains nothing but time)
    stall_steps: int = 0
    offset: np.ndarray | None = None  # instead of `position`: this far from where the hand is when it starts
    approach: np.ndarray = field(default_factory=DOWN.copy)  # where the hand points (horizontal: fingers along z)
    level_fingers: bool = False  # a horizontal hand's fingers close along `finger_angle`, not along z

    def fingers(self) -> np.ndarray:
        """Direction the fingers close along: `finger_angle` in the xy plane, or z for a horizontal hand."""
        if abs(self.approach[2]) > 0.9 or self.level_fingers:
            return np.array([np.cos(self.finger_angle), np.sin(self.finger_angle), 0.0])
        return np.array([0.0, 0.0, 1.0])


def orientation_action(eef_mat: np.ndarray, approach: np.ndarray, fingers: np.ndarray) -> tuple[np.ndarray, float]:
    """(world-frame axis-angle action (3,), twist error in rad) turning the hand onto a pose.

    The hand's approach axis (`eef_mat`'s third column) is tilted onto `approach`, and the hand is
    twisted about it until the fingers' closing axis (the first column; symmetric, so mod pi) lies
    along `fingers`. Pointing straight down, the twist is a turn about world z.
    """
    tilt = np.cross(eef_mat[:, 2], approach)
    closing = eef_mat[:, 0] - (eef_mat[:, 0] @ approach) * approach
    twist = np.arctan2(np.cross(closing, fingers) @ approach, closing @ fingers)
    twist = (twist + np.pi / 2) % np.pi - np.pi / 2
    return TILT_GAIN * tilt + YAW_GAIN * twist * approach, float(twist)


def _footprint_depth(point: np.ndarray, finger_angle: float, centre: np.ndarray, half: np.ndarray) -> float:
    """How deep (m, 0 when apart) the hand's footprint at a grasp (0.1 m either side of `point` along the fingers,
    0.03 m across) and a box (world centre (3,), world-axis half extents (3,)) overlap in the xy plane: separating
    axes (the world x and y, the box's, and the hand's two), the smallest overlap over them."""
    along = np.array([np.cos(finger_angle), np.sin(finger_angle)])
    across = np.array([-along[1], along[0]])
    axes = (np.array([1.0, 0.0]), np.array([0.0, 1.0]), along, across)
    gap = centre[:2] - point[:2]
    reach = [0.1 * abs(along @ a) + 0.03 * abs(across @ a) + np.abs(a) @ half[:2] for a in axes]
    return max(0.0, min(float(r - abs(gap @ a)) for r, a in zip(reach, axes, strict=True)))


class Skill:
    """One primitive: a plan of waypoints followed with clipped proportional steps.

    `env` is LIBERO's problem env (`LiberoEnv._env.env`, a robosuite env with `sim`, `objects_dict`,
    `object_sites_dict`, `parsed_problem`). Call `act(eef_pos, eef_mat)` each step; it returns the 7-D
    action. Subclasses write `_make_plan` (built at the first step, from the scene as it is then).
    """

    def __init__(self, env) -> None:
        self.env = env
        self.plan: list[Waypoint] | None = None
        self.index = self.steps_in_waypoint = self.held_for = 0
        self.hand = np.zeros(3)  # the end effector's position at the latest step (where a new plan starts from)
        self.still_at, self.still_for = np.zeros(3), 0  # where the hand last moved STALL_DISTANCE from, steps since

    def _make_plan(self) -> list[Waypoint]:
        raise NotImplementedError

    def _restart(self, plan: list[Waypoint] | None) -> None:
        self.plan, self.index, self.steps_in_waypoint, self.held_for = plan, 0, 0, 0

    def _aim(self, wp: Waypoint, eef: np.ndarray) -> np.ndarray | None:
        """Where the end effector goes for `wp` now; None when the skill re-planned or gave up instead."""
        return wp.position.copy()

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

    # --- control -------------------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        """True once the plan is finished or given up."""
        return self.plan is not None and self.index >= len(self.plan)

    def act(self, eef: np.ndarray, eef_mat: np.ndarray) -> np.ndarray:
        """(7,) action for the end effector at `eef` (3,) with orientation matrix `eef_mat` (3, 3)."""
        self.hand = np.array(eef, dtype=float)
        if self.plan is None:
            self.plan = self._make_plan()
        action = np.zeros(7, dtype=np.float32)
        if self.done:
            action[6] = GRIPPER_OPEN
            return action
        wp = self.plan[self.index]
        if wp.offset is not None and self.steps_in_waypoint == 0:
            wp.position = eef + wp.offset
        goal = self._aim(wp, eef)
        if goal is None:
            return self.act(eef, eef_mat)
        error = goal - eef
        action[:3] = np.clip(POSITION_GAIN * error, -wp.speed, wp.speed)
        turn, yaw_error = orientation_action(eef_mat, wp.approach, wp.fingers())
        action[3:6] = np.clip(turn, -1.0, 1.0)
        action[6] = wp.gripper
        self.steps_in_waypoint += 1
        aligned = abs(yaw_error) < 0.1 and eef_mat[:, 2] @ wp.approach > 0.98
        reached = np.linalg.norm(error) <= wp.tolerance and aligned
        if reached:
            self.held_for += 1
        finished = (wp.until is not None and wp.until()) or (not reached and self._stalled(wp, eef))
        if finished or (reached and self.held_for > wp.hold_steps) or self.steps_in_waypoint >= wp.max_steps:
            self.index += 1
            self.steps_in_waypoint = self.held_for = 0
        return action

    def _stalled(self, wp: Waypoint, eef: np.ndarray) -> bool:
        """True once the hand, short of `wp`, has moved less than STALL_DISTANCE over its last `stall_steps` steps."""
        if self.steps_in_waypoint == 1 or np.linalg.norm(eef - self.still_at) > STALL_DISTANCE:
            self.still_at, self.still_for = np.array(eef, dtype=float), 0
        else:
            self.still_for += 1
        return wp.stall_steps > 0 and self.still_for >= wp.stall_steps


class PickPlaceExpert(Skill):
    """Pick `goal.obj` and put it on / in `goal.target` (by default the task's single On / In goal)."""

    approach_height = 0.10
    lift_height = 0.18
    place_clearance = 0.02  # gap between the held object's bottom and the target's top at release
    max_regrasps = 2

    def __init__(self, env, goal: Goal | None = None, slot: int = 0, share: int = 1) -> None:
        super().__init__(env)
        self.goal = goal or parse_goal(env.parsed_problem["goal_state"])
        self.slot, self.share = slot, share  # this object's place among `share` going on one region
        if self.goal.obj not in env.objects_dict:
            raise UnsupportedTaskError(f"{self.goal.obj} is a fixture, not a movable object")
        self.regrasps = 0
        self.spot = np.zeros(2)  # where in the target region the object goes, from the region's centre
        self.held_offset = np.zeros(3)  # the object's position minus the grasp point, at the grasp
        # a drawer opened over the object (`_drawer_for`): grasps whose hand would meet it come last
        self.keep_off: DrawerSkill | None = None

    def _boxes(self, name: str) -> list[tuple[np.ndarray, np.ndarray]]:
        """(world centre (3,), world-axis half extents (3,)) of each collision geom of a body.

        Each geom's bounding box (`geom_aabb`, in the geom's frame) is turned into world extents with
        the geom's rotation, so a box lying flat and a standing bottle both get their true height.
        """
        model, data = self.env.sim.model._model, self.env.sim.data._data
        boxes = []
        for g in range(model.ngeom):
            if not self._owned_by(g, name) or model.geom_contype[g] == 0:
                continue
            rotation = data.geom_xmat[g].reshape(3, 3)
            centre = data.geom_xpos[g] + rotation @ model.geom_aabb[g][:3]
            boxes.append((centre, np.abs(rotation) @ model.geom_aabb[g][3:]))
        return boxes

    def _geom_extent(self, name: str) -> tuple[float, float, float]:
        """(largest horizontal distance of a collision geom's centre from the body, top z, bottom z), world frame."""
        boxes, origin = self._boxes(name), self.position(name)
        if not boxes:
            return 0.0, float(origin[2]), float(origin[2])
        radius = max(float(np.linalg.norm(c[:2] - origin[:2])) for c, _ in boxes)  # a bowl: its rim
        return radius, max(float(c[2] + h[2]) for c, h in boxes), min(float(c[2] - h[2]) for c, h in boxes)

    def _spans(self, name: str) -> tuple[float, float]:
        """World x and y spans (m) of a body's collision geoms' bounding boxes."""
        boxes = self._boxes(name)
        low = np.min([c[:2] - h[:2] for c, h in boxes], axis=0)
        high = np.max([c[:2] + h[:2] for c, h in boxes], axis=0)
        return float(high[0] - low[0]), float(high[1] - low[1])

    def _top_along(self, start: np.ndarray, end: np.ndarray, reach: float = 0.1) -> float:
        """Highest top (z) of the other objects whose collision boxes come within `reach` (the hand's half
        length along its fingers) of the segment `start` -> `end` in the xy plane; -inf when none does."""
        a, b = start[:2], end[:2]
        length = max(float(np.linalg.norm(b - a)), 1e-9)
        top = -np.inf
        for name in self.env.objects_dict:
            if name == self.goal.obj:
                continue
            for centre, half in self._boxes(name):
                t = np.clip((centre[:2] - a) @ (b - a) / length**2, 0.0, 1.0)
                gap = np.linalg.norm(centre[:2] - (a + t * (b - a))) - max(half[0], half[1])
                if gap < reach:
                    top = max(top, float(centre[2] + half[2]))
        return top

    # --- plan ----------------------------------------------------------------------------------------
    def _owned_by(self, geom: int, name: str) -> bool:
        model = self.env.sim.model._model
        root, body = self._body_id(name), model.geom_bodyid[geom]
        while body not in (0, root):
            body = model.body_parentid[body]
        return body == root

    def _blocked(self, point: np.ndarray, finger_angle: float, own: bool = False) -> int:
        """How many rays over the hand's footprint at a grasp hit something other than the picked object
        (`own`: or the picked object itself, as a mug's handle under the outer finger of a wall grasp).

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
            if start[2] - dist > point[2] + margin and (own or not self._owned_by(int(geom[0]), self.goal.obj)):
                hits += 1
        return hits

    def _drawer_overlap(self, point: np.ndarray, finger_angle: float) -> float:
        """How deep (m, 0 when clear) the hand's footprint at a grasp (`_footprint_depth`) overlaps the deepest box
        of `keep_off` (the drawer) standing more than 4 cm above `point`: a box test, where `_blocked`'s rays missed
        the 6 mm side wall of goal/3's drawer. Where every grasp meets the drawer, the shallowest is taken."""
        if self.keep_off is None:
            return 0.0
        boxes = [box for box in self.keep_off._moving_geoms() if box[0][2] + box[1][2] > point[2] + 0.04]
        return max((_footprint_depth(point, finger_angle, *box) for box in boxes), default=0.0)

    def _palm_overlap(self, point: np.ndarray, finger_angle: float) -> float:
        """How deep (m, 0 when clear) the hand's footprint at a grasp overlaps the deepest collision box of another
        object standing more than 4 cm above `point`, where the palm's underside would land on it (10/1 seed 16:
        on the milk carton beside the cream cheese box, 6-9 cm above the grasp)."""
        boxes = [box for name in self.env.objects_dict if name != self.goal.obj for box in self._boxes(name)]
        tall = [box for box in boxes if box[0][2] + box[1][2] > point[2] + 0.04]
        return max((_footprint_depth(point, finger_angle, *box) for box in tall), default=0.0)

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
            if self.keep_off is not None:  # under a drawer (goal/3) the four sides all meet it: every 15 degrees
                angles = np.radians(np.arange(0.0, 360.0, 15.0))
                candidates = [(obj + np.array([r * np.cos(a), r * np.sin(a), 0.0]), a) for a in angles]
                candidates = [(np.array([c[0], c[1], top - 0.012]), a) for c, a in candidates]
        else:
            # 3 cm below the top, but for a flat object 1.4 cm above its bottom, where the fingertips reach the table
            # (2 cm up, the pads took only the top edge of the 1.8 cm cream cheese box, and it slipped out)
            point = np.array([obj[0], obj[1], max(top - 0.03, bottom + 0.014)])
            # the fingers close along the object's narrower side (world x or y span of its collision boxes)
            span_x, span_y = self._spans(self.goal.obj)
            narrow = 0.0 if span_x < span_y else np.pi / 2
            other = np.pi / 2 - narrow
            # the other side only where the open hand spans it (a cream cheese box: 8.1 cm long, no), or where it
            # spans neither (a moka pot) whichever is free; a hollow one (a mug, 9.6 x 12.5 cm) is held by its wall
            wide = min(span_x, span_y) >= HAND_OPEN - 0.01  # wider than the open hand both ways
            fits = max(span_x, span_y) < HAND_OPEN - 0.01 or wide
            walls = self._wall_grasps(point[2]) if wide else []
            if walls:
                point, angle, _ = min(
                    walls, key=lambda c: (self._drawer_overlap(*c[:2]), self._blocked(*c[:2], own=True), c[2])
                )
                return point, angle
            if not fits and self._palm_overlap(point, narrow) > 0:  # one side, and the palm would land on a neighbour
                return self._turned_grasp(point, narrow, min(span_x, span_y), max(span_x, span_y))
            sides = [(point, narrow)] + ([(point, other)] if fits else [])
            return min(sides, key=lambda c: (self._drawer_overlap(*c), self._blocked(*c), c[1] != narrow))
        return min(
            candidates,
            key=lambda c: (self._drawer_overlap(*c), self._blocked(*c), -self._clearance(c[0]), c[1] != np.pi / 2),
        )

    def _turned_grasp(self, point: np.ndarray, narrow: float, short: float, long: float) -> tuple[np.ndarray, float]:
        """(grasp point (3,), finger angle) across the short side of an object too long for the open hand the other
        way, turned up to 30 degrees off `narrow` and moved up to 2.5 cm along the long side, wherever the palm
        overlaps the least (`_palm_overlap`), then with the fewest `_blocked` rays, the least turned and moved.

        A turn of t spans short / cos(t) between the fingers; the pads' centres, short / (2 cos t) either side of
        the grasp along the fingers, stay 5 mm inside the object's ends.
        """
        along_long = np.array([-np.sin(narrow), np.cos(narrow), 0.0])
        candidates = []
        for turn in np.radians(np.arange(-30.0, 30.1, 7.5)):
            reach = long / 2 - 0.005 - short / 2 * abs(np.tan(turn))  # the pads' room along the long side
            for shift in np.arange(-0.025, 0.0251, 0.005):
                if abs(shift) <= reach:
                    candidates.append((point + shift * along_long, narrow + turn, abs(turn), abs(shift)))
        best = min(
            candidates,
            key=lambda c: (self._drawer_overlap(*c[:2]), self._palm_overlap(*c[:2]), self._blocked(*c[:2]), *c[2:]),
        )
        return best[0], float(best[1])

    def _wall_grasps(self, z: float) -> list[tuple[np.ndarray, float, float]]:
        """(grasp point (3,), finger angle, twist from the start pose) on the wall of a hollow object wider
        than the open hand both ways (a mug): one finger inside, one outside, closing across the wall.

        The rim is the collision boxes reaching within 5 mm of the object's top (the mugs' rim boxes all reach
        it; their handles stop 1.07 and 1.7 cm lower); it is a wall when none of them lies within 2 cm of their
        mean (the cup's axis), else (a moka pot's lid knob) there is none, and the list is empty. Each rim box
        gives a grasp at its xy centre, `z` high, the fingers along the radius. A grasp at the body's origin
        instead (off the cup's axis, towards the handle) set the open fingertips on the rim (10/4 seeds 6, 8).
        """
        boxes = self._boxes(self.goal.obj)
        top = max(float(c[2] + h[2]) for c, h in boxes)
        rim = np.array([c[:2] for c, h in boxes if c[2] + h[2] > top - 0.005])
        axis = rim.mean(axis=0)
        if np.min(np.linalg.norm(rim - axis, axis=1)) < 0.02:
            return []
        grasps = []
        for xy in rim:
            dx, dy = xy - axis
            angle = float(np.arctan2(dy, dx))
            twist = abs(angle % np.pi - np.pi / 2)  # from the start pose's fingers (along y), mod pi
            grasps.append((np.array([xy[0], xy[1], z]), angle, twist))
        return grasps

    def _make_plan(self) -> list[Waypoint]:
        grasp, angle = self._grasp()
        obj = self.position(self.goal.obj)
        _, _, obj_bottom = self._geom_extent(self.goal.obj)
        offset = obj - grasp  # where the object sits relative to the fingers, kept while carried
        self.held_offset = offset
        target = self.position(self.goal.target)
        if self.goal.target in self.env.obj_body_id:
            _, target_top, _ = self._geom_extent(self.goal.target)
        else:
            target_top = target[2]
        if self.goal.relation == "in":
            target_top = target[2] + 0.02  # drop into a container from just above its floor level
        # release height: object bottom `place_clearance` above the target's top
        release_z = target_top + self.place_clearance + (grasp[2] - obj_bottom)
        # over a part-opened drawer (goal/3) lower: its far side stretches the arm, and every step counts there
        lift = self.lift_height if self.keep_off is None else DRAWER_LIFT
        carry_z = max(release_z, grasp[2]) + lift
        self.spot = self._spot()
        place_xy = target[:2] + self.spot - offset[:2]

        def wp(position, gripper, **kw) -> Waypoint:
            # far objects stretch the arm to where the controller stalls; a hold waits for the gripper, not the hand
            kw = {"stall_steps": 0 if kw.get("hold_steps") else STALL_STEPS, **kw}
            return Waypoint(np.asarray(position, dtype=float), gripper, finger_angle=angle, **kw)

        above = grasp + np.array([0, 0, self.approach_height])
        lifted = grasp + np.array([0, 0, 0.04])
        shift = self._out_from_under()  # zeros unless a drawer stands over the object
        out = lifted + np.array([shift[0], shift[1], 0.0])
        move_out = [wp(out, GRIPPER_CLOSED, tolerance=0.01, max_steps=30)] if np.any(shift) else []
        return [
            *self._pass_over(above, wp),
            wp(above, GRIPPER_OPEN, tolerance=0.015, max_steps=80),
            wp(grasp, GRIPPER_OPEN, tolerance=0.008, max_steps=40),
            wp(grasp, GRIPPER_CLOSED, tolerance=1.0, hold_steps=15),
            wp(lifted, GRIPPER_CLOSED, tolerance=0.01, max_steps=25, speed=0.25),
            *move_out,  # from under the drawer, before rising
            wp([out[0], out[1], carry_z], GRIPPER_CLOSED, tolerance=0.02, max_steps=60),
            wp([*place_xy, carry_z], GRIPPER_CLOSED, tolerance=0.01, max_steps=80, carry=True),
            wp([*place_xy, release_z], GRIPPER_CLOSED, tolerance=0.008, max_steps=50, carry=True),
            # opened while still aiming the object at the target's live position (a carry that ran out of steps
            # short of it is finished there), then straight up
            wp([*place_xy, release_z], GRIPPER_OPEN, tolerance=1.0, hold_steps=8, carry=True),
            wp(grasp, GRIPPER_OPEN, tolerance=0.02, max_steps=40, offset=np.array([0, 0, carry_z - release_z])),
        ]

    def _out_from_under(self) -> np.ndarray:
        """(2,) the shortest shift along world x or y that takes the object's footprint (the xy bounding box of
        its collision boxes) 1 cm clear of `keep_off`'s (the drawer over it, which a straight lift would hit);
        zeros when there is none."""
        if self.keep_off is None:
            return np.zeros(2)

        def footprint(boxes: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
            return np.min([c[:2] - h[:2] for c, h in boxes], axis=0), np.max([c[:2] + h[:2] for c, h in boxes], axis=0)

        (low, high), (d_low, d_high) = footprint(self._boxes(self.goal.obj)), footprint(self.keep_off._moving_geoms())
        d_low, d_high = d_low - 0.01, d_high + 0.01
        if np.any(high <= d_low) or np.any(low >= d_high):
            return np.zeros(2)
        shifts = [np.array([d_low[0] - high[0], 0.0]), np.array([d_high[0] - low[0], 0.0])]
        shifts += [np.array([0.0, d_low[1] - high[1]]), np.array([0.0, d_high[1] - low[1]])]
        return min(shifts, key=lambda shift: float(np.linalg.norm(shift)))

    def _pass_over(self, above: np.ndarray, wp: Callable[..., Waypoint]) -> list[Waypoint]:
        """[] or a waypoint over `above` high enough that the fingertips (1.4 cm below the eef) pass 4 cm over
        every other object near the way there. The hand reaches a waypoint's height before the end of its move
        (each axis is clipped alone), and the pass at `above` dragged a milk carton, lying between the start
        pose and the cream cheese box, onto the box (10/1)."""
        high = self._top_along(self.hand, above) + 0.055
        return [wp([above[0], above[1], high], GRIPPER_OPEN, tolerance=0.015, max_steps=80)] if high > above[2] else []

    def _spot(self) -> np.ndarray:
        """Offset (2,) from the target's centre to put the object at: 0; in a drawer, the middle of its
        part open to the sky; when `share` objects go on one region (LIBERO-10's two moka pots on the
        stove), the `slot`-th of `share` points spread over the middle 60 % of the region along world x
        (what LIBERO's On and In test is the object's position inside the region)."""
        site = self.env.object_sites_dict.get(self.goal.target)
        if site is None or self.goal.target in self.env.obj_body_id:
            return np.zeros(2)
        sim = self.env.sim
        site_id = sim.model.site_name2id(site.name)
        half = np.abs(sim.data.site_xmat[site_id].reshape(3, 3)) @ sim.model.site_size[site_id]
        if getattr(site, "joints", None):
            return self._open_part(np.array(sim.data.site_xpos[site_id]), half)
        if self.share < 2:
            return np.zeros(2)
        return np.array([0.6 * half[0] * (2 * self.slot / (self.share - 1) - 1), 0.0])

    def _open_part(self, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
        """Offset (2,) from a drawer region's centre to the middle of its part open to the sky: rays cast
        up from a 25 x 25 grid at the region's middle height (inside the drawer); those that meet nothing
        within 0.3 m (not the drawer above, nor the cabinet's top) count. An open bottom drawer shows only its
        front part under the drawer above it, a partly opened top drawer (`_drawer_for`) the part out of the
        cabinet. (A 9 x 9 grid from the region's top, 10 cm above the top drawer, counted points under the
        cabinet's top as open and misplaced goal/3's bowl by 2 cm.)"""
        import mujoco

        model, data = self.env.sim.model._model, self.env.sim.data._data
        geom, free = np.zeros(1, dtype=np.int32), []
        for fx in np.linspace(-0.9, 0.9, 25):
            for fy in np.linspace(-0.9, 0.9, 25):
                start = centre + np.array([fx * half[0], fy * half[1], 0.0])
                dist = mujoco.mj_ray(model, data, start, UP, None, 1, -1, geom)
                if dist < 0 or dist > 0.3:
                    free.append(start[:2] - centre[:2])
        return np.mean(free, axis=0) if free else np.zeros(2)

    def _holding(self, eef: np.ndarray) -> bool:
        """The picked object is still about where the grasp put it relative to the fingers (within 12 cm): it
        came up with them. Relative to the grasp, not to the body's origin, which for a tall object (a wine
        bottle's lies at its base, 13 cm below the grasp) is itself farther than that."""
        return float(np.linalg.norm(self.position(self.goal.obj) - eef - self.held_offset)) < 0.12

    def _aim(self, wp: Waypoint, eef: np.ndarray) -> np.ndarray | None:
        """While carrying, the object (not the hand) is aimed at the target, as it may slip in the fingers.

        A grasp that lost the object is planned again from the object's new pose, at most `max_regrasps`
        times; then the skill gives up (`done`), and the episode fails.
        """
        goal = wp.position.copy()
        if not wp.carry:
            return goal
        if not self._holding(eef):
            if self.regrasps >= self.max_regrasps:
                self.index = len(self.plan)
            else:
                self.regrasps += 1
                self._restart(self._make_plan())
            return None
        held = self.position(self.goal.obj) - eef
        goal[:2] = self.position(self.goal.target)[:2] + self.spot - held[:2]
        return goal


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


# --- articulated fixtures ------------------------------------------------------------------------------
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

        def wp(position, gripper, **kw) -> Waypoint:
            return Waypoint(np.asarray(position, dtype=float), gripper, approach=-pull, **kw)

        front = handle + pull * (depth + 0.015)  # the fingertips (1.2 cm ahead of the pads) just clear of it
        return [
            wp(front + UP * 0.12, GRIPPER_OPEN, tolerance=0.015, max_steps=100),  # above, turned horizontal
            wp(front, GRIPPER_OPEN, tolerance=0.006, max_steps=60),  # straight down in front of the handle
            wp(handle, GRIPPER_OPEN, tolerance=0.005, max_steps=40),  # in: the pads above and below the handle
            wp(handle, GRIPPER_CLOSED, tolerance=1.0, hold_steps=12),
            wp(handle + pull * travel, GRIPPER_CLOSED, tolerance=0.005, max_steps=90, speed=0.5, until=self._holds),
            wp(handle, GRIPPER_OPEN, tolerance=1.0, hold_steps=8, offset=np.zeros(3)),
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


def _joint_of(env, name: str) -> tuple[object, str]:
    """(LIBERO fixture, its one joint) for a fixture region (a drawer) or a fixture with one joint."""
    if name in env.object_sites_dict and getattr(env.object_sites_dict[name], "parent_name", None):
        site = env.object_sites_dict[name]
        fixture, joints = env.get_object(site.parent_name), list(site.joints)
    elif name in getattr(env, "fixtures_dict", {}):
        fixture, joints = env.get_object(name), list(env.get_object(name).joints)
    else:
        raise UnsupportedTaskError(f"{name} is no fixture or fixture region")
    if len(joints) != 1:
        raise UnsupportedTaskError(f"{name} has {len(joints)} joints, not one")
    return fixture, joints[0]


def _under_a_roof(env, region: str) -> bool:
    """A ray straight up from the region's centre meets its own fixture within 0.3 m (a microwave's
    inside, not a basket's or a caddy's): the pick-and-place expert, which lowers objects from above,
    can not get there."""
    import mujoco

    site = env.object_sites_dict[region]
    parent = getattr(site, "parent_name", None)
    if parent is None or parent not in env.obj_body_id:
        return False
    model, data = env.sim.model._model, env.sim.data._data
    geom = np.zeros(1, dtype=np.int32)
    start = np.array(env.sim.data.get_site_xpos(site.name))
    dist = mujoco.mj_ray(model, data, start, np.array([0.0, 0.0, 1.0]), None, 1, -1, geom)
    if dist < 0 or dist > 0.3 or geom[0] < 0:
        return False
    body, root = model.geom_bodyid[geom[0]], env.obj_body_id[parent]
    while body not in (0, root):
        body = model.body_parentid[body]
    return body == root


def _slid(env, goal: Goal) -> bool:
    """`On` a region of the table (a site whose parent is no object or fixture: not a stove's cook region)
    for an object wider than `SLIDE_SPAN` both ways (a plate): slid there along the table, not carried."""
    site = env.object_sites_dict.get(goal.target)
    if goal.relation != "on" or site is None or goal.target in env.obj_body_id:
        return False
    if getattr(site, "parent_name", None) in env.obj_body_id:
        return False
    return min(PickPlaceExpert(env, goal)._spans(goal.obj)) > SLIDE_SPAN


def _drawer_for(env, goal: Goal) -> DrawerSkill:
    """The drawer `goal.target` that `goal.obj` goes in, opened: fully (LIBERO's `is_open`), but where the open
    drawer would stand over the object itself (goal/3: the bowl in front of the top drawer, the drawer 10 cm above
    its rim, where no rim grasp fits), only as far as the object's span along the pull and DRAWER_MARGIN."""
    (drawer,) = primitives_for(env, Goal("open", goal.target))  # a DrawerSkill, or UnsupportedTaskError
    picker = PickPlaceExpert(env, goal)
    if drawer.over(picker._boxes(goal.obj)):
        span_x, span_y = picker._spans(goal.obj)
        pull = np.abs(drawer._pull_direction())
        drawer.opening = float(pull[0] * span_x + pull[1] * span_y) + DRAWER_MARGIN
    return drawer


def primitives_for(env, goal: Goal, goals: tuple[Goal, ...] | list[Goal] = ()) -> list[Skill]:
    """The primitives that make one goal predicate hold, in order (opening a closed drawer before putting
    something in it), else UnsupportedTaskError naming why. `goals`: all of the task's, so that objects
    going on one region get places side by side."""
    import mujoco

    if goal.relation in ("on", "in"):
        before: list[Skill] = []
        site = env.object_sites_dict.get(goal.target)
        drawer = None
        if goal.relation == "in" and site is not None and getattr(site, "joints", None):
            drawer = _drawer_for(env, goal)  # its plan is empty if the drawer is open already
            before = [drawer]
        elif goal.relation == "in" and site is not None and _under_a_roof(env, goal.target):
            why = "lies under its fixture's roof: putting something in from the side has no primitive"
            raise UnsupportedTaskError(f"{goal.target} {why}")
        if _slid(env, goal):
            return [SlideSkill(env, goal)]
        sharing = [g for g in goals if g.relation == "on" and g.target == goal.target] if goal.relation == "on" else []
        slot = sharing.index(goal) if len(sharing) > 1 else 0
        picker = PickPlaceExpert(env, goal, slot=slot, share=max(1, len(sharing)))
        if drawer is not None and drawer.opening is not None:
            picker.keep_off = drawer
        return [*before, picker]
    fixture, joint = _joint_of(env, goal.obj)
    kind = env.sim.model._model.jnt_type[env.sim.model.joint_name2id(joint)]
    if goal.relation in ("turnon", "turnoff"):
        if kind != mujoco.mjtJoint.mjJNT_HINGE or not hasattr(fixture, "turn_on"):
            raise UnsupportedTaskError(f"{goal.obj} has no knob to turn")
        return [KnobSkill(env, fixture, joint, goal.relation)]
    if kind == mujoco.mjtJoint.mjJNT_SLIDE:
        return [DrawerSkill(env, fixture, joint, goal.relation)]
    raise UnsupportedTaskError(f"no primitive to {goal.relation} {goal.obj} (a hinged door)")


class HomeSkill(Skill):
    """Back to where the hand started the episode, pointing down (after a horizontal grasp, whose arm
    posture would otherwise swing the arm's wrist into the scene on the way to the next primitive)."""

    def __init__(self, env, home: Callable[[], np.ndarray]) -> None:
        super().__init__(env)
        self.home = home

    def _make_plan(self) -> list[Waypoint]:
        return [Waypoint(self.home(), GRIPPER_OPEN, tolerance=0.03, max_steps=40)]


class TaskExpert:
    """The scripted expert for a whole LIBERO task: the primitives of each goal predicate, one after another.

    Built from `env.parsed_problem["goal_state"]` (see `parse_goals`); raises UnsupportedTaskError when a
    predicate has no primitive. `act(eef, eef_mat)` each step; `done` once the last primitive is.
    """

    def __init__(self, env) -> None:
        self.env = env
        self.goals = parse_goals(env.parsed_problem["goal_state"])
        self.start: np.ndarray | None = None  # the hand's position at the first step
        self.primitives = []
        for goal in self.goals:
            for primitive in primitives_for(env, goal, self.goals):
                self.primitives.append(primitive)
                if isinstance(primitive, DrawerSkill) and primitive.relation == "open":
                    self.primitives.append(HomeSkill(env, lambda: self.start))
        self.current = 0

    @property
    def done(self) -> bool:
        return self.current >= len(self.primitives)

    def act(self, eef: np.ndarray, eef_mat: np.ndarray) -> np.ndarray:
        if self.start is None:
            self.start = np.array(eef, dtype=float)
        while not self.done:
            action = self.primitives[self.current].act(eef, eef_mat)
            if not self.primitives[self.current].done:
                return action
            self.current += 1  # a primitive whose plan is empty (already holds) or just ended: the next one
        action = np.zeros(7, dtype=np.float32)
        action[6] = GRIPPER_OPEN
        return action

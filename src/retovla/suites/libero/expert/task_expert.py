"""`TaskExpert`: a whole task's goal predicates as primitives done one after another (`primitives_for`),
with `HomeSkill` between a horizontal grasp and the next one."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .drawer import DrawerSkill
from .goals import Goal, UnsupportedTaskError, parse_goals
from .hinge import HingeDoorSkill
from .knob import KnobSkill
from .pick_place import PickPlaceExpert
from .side_insert import SideInsertSkill, StageSkill, overlap
from .slide import SlideSkill
from .waypoints import DRAWER_MARGIN, GRIPPER_OPEN, SLIDE_SPAN, Skill, Waypoint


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
    can not get there; `_through_the_side` does."""
    import mujoco  # MuJoCo: loaded with the simulator the expert drives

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


def _door_of(env, fixture_name: str) -> tuple[object, str] | None:
    """(fixture, joint) of the fixture's one hinge (the microwave's door), else None."""
    import mujoco  # MuJoCo: loaded with the simulator the expert drives

    try:
        fixture, joint = _joint_of(env, fixture_name)
    except UnsupportedTaskError:
        return None
    hinge = env.sim.model._model.jnt_type[env.sim.model.joint_name2id(joint)] == mujoco.mjtJoint.mjJNT_HINGE
    return (fixture, joint) if hinge else None


def _through_the_side(env, goal: Goal) -> list[Skill]:
    """`In` a region under its fixture's roof: staged in front of the opening, then carried in by the handle
    (`side_insert`); a door of the fixture that leans into the hand's way is first pushed open to the far half of
    LIBERO's open range (`HingeDoorSkill` with `to`)."""
    parent = env.object_sites_dict[goal.target].parent_name
    door = _door_of(env, parent)
    if door is None:
        return [StageSkill(env, goal), SideInsertSkill(env, goal)]
    fixture, joint = door
    widen = HingeDoorSkill(env, fixture, joint, "open")
    away = widen._anchor()
    stage = StageSkill(env, goal, away, widen._moving_geoms)

    def in_the_way() -> bool:
        low, high = stage.insertion().swept()
        return overlap(widen._moving_geoms(), low - 0.005, high + 0.005)

    ranges = widen.fixture.object_properties["articulation"]["default_open_ranges"]
    far = max(ranges, key=lambda q: abs(q - widen._range_mean("close")))  # the wide-open end
    widen.to, widen.needed = (widen._range_mean("open") + far) / 2, in_the_way
    return [widen, stage, SideInsertSkill(env, goal, away)]


def primitives_for(env, goal: Goal, goals: tuple[Goal, ...] | list[Goal] = ()) -> list[Skill]:
    """The primitives that make one goal predicate hold, in order (opening a closed drawer before putting
    something in it), else UnsupportedTaskError naming why. `goals`: all of the task's, so that objects
    going on one region get places side by side."""
    import mujoco  # MuJoCo: loaded with the simulator the expert drives

    if goal.relation in ("on", "in"):
        before: list[Skill] = []
        site = env.object_sites_dict.get(goal.target)
        drawer = None
        if goal.relation == "in" and site is not None and getattr(site, "joints", None):
            drawer = _drawer_for(env, goal)  # its plan is empty if the drawer is open already
            before = [drawer]
        elif goal.relation == "in" and site is not None and _under_a_roof(env, goal.target):
            return _through_the_side(env, goal)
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
    if goal.relation == "open":  # a shut door's inner face is inside its fixture: it opens by its handle, pulled
        raise UnsupportedTaskError(f"no primitive to open {goal.obj} (a door on a hinge, pulled by its handle)")
    return [HingeDoorSkill(env, fixture, joint, goal.relation)]  # closed by a push (raises unless a vertical hinge)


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
                if isinstance(primitive, SideInsertSkill) or (
                    isinstance(primitive, DrawerSkill) and primitive.relation == "open"
                ):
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

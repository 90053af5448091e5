"""A scripted expert for LIBERO, driven by the task's own BDDL goal: one primitive per goal predicate.

The expert reads what to do from the task, never from its language: `parsed_problem["goal_state"]`
holds one or more predicates (LIBERO's `On`, `In`, `Open`, `Close`, `TurnOn`, `TurnOff`; LIBERO-10
has two or three), done one after another by `TaskExpert` (`parse_goals` does a `Close` last, since a
drawer closed first would shut out what goes in). Poses come from the simulator (`sim.data`), a
joint's state from `sim.data.qpos` judged by LIBERO's own test of that joint (`is_open`, `turn_on`,
...), and success is LIBERO's own predicate over the whole goal (`env.check_success()`). A predicate
with no primitive (`Up`, a door on a hinge that is not vertical, an inside with no single open side) raises
`UnsupportedTaskError`, so no demonstration is faked. The primitives:

- `PickPlaceExpert`: `On a b` / `In a b`, a grasp and a carry (below); an `In` into a closed drawer
  first opens it.
- `SlideSkill`: `On a region` of the table for an object wider than the open hand (a plate): held by its
  rim and slid along the table, aimed live at the region's centre.
- `DrawerSkill`: `Open` / `Close` of a drawer (a slide joint): the hand, turned horizontal, grasps the
  handle (the drawer's front-most box) from the front and pulls; closing pushes the handle in.
- `KnobSkill`: `TurnOn` / `TurnOff` of the stove: the hand grasps the knob's grip over its hinge and
  twists the wrist.
- `HingeDoorSkill`: `Close` of a door on a vertical hinge (the microwave's): the side of the hand pointing down,
  its closed fingers along the door, pushes the door's face along its arc about the hinge; also opens an open
  door wider when it leans into the way of a carry (`to`). An `Open` of a shut one (pulled by its handle) is
  refused.
- `StageSkill` and `SideInsertSkill`: `In` a region under its fixture's roof (the microwave's inside, 14.4 cm
  tall, with one open side found by rays from the region, `Opening`): the object is first put down in front of the
  opening with its handle towards the hand (a top-down grasp across its wall), then held by the handle with the
  hand horizontal and pointing in, lifted over the inside's floor, carried in and set down (`Insertion`: where the
  hand's box, 20.8 cm wide, stays clear of the fixture).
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

The package, a module a part: goals.py (the goal predicates), waypoints.py (`Waypoint`, `Skill`, the gains),
pick_place.py, slide.py, articulated.py (what drawer.py, knob.py and hinge.py share), drawer.py, knob.py, hinge.py,
side_insert.py, task_expert.py
(`TaskExpert`, `primitives_for`, `HomeSkill`). Every public name is importable from here.
"""

from __future__ import annotations

from .articulated import Articulated
from .drawer import DrawerSkill
from .goals import PREDICATES, Goal, UnsupportedTaskError, parse_goal, parse_goals
from .hinge import HingeDoorSkill
from .knob import KnobSkill
from .pick_place import PickPlaceExpert
from .side_insert import Insertion, Opening, SideInsertSkill, StageSkill
from .slide import SlideSkill
from .task_expert import HomeSkill, TaskExpert, primitives_for
from .waypoints import (
    DOWN,
    DRAWER_LIFT,
    DRAWER_MARGIN,
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    HAND_OPEN,
    POSITION_GAIN,
    SLIDE_SPAN,
    STALL_DISTANCE,
    STALL_STEPS,
    TILT_GAIN,
    UP,
    YAW_GAIN,
    Skill,
    Waypoint,
    orientation_action,
)

__all__ = [
    "DOWN",
    "DRAWER_LIFT",
    "DRAWER_MARGIN",
    "GRIPPER_CLOSED",
    "GRIPPER_OPEN",
    "HAND_OPEN",
    "POSITION_GAIN",
    "PREDICATES",
    "SLIDE_SPAN",
    "STALL_DISTANCE",
    "STALL_STEPS",
    "TILT_GAIN",
    "UP",
    "YAW_GAIN",
    "Articulated",
    "DrawerSkill",
    "Goal",
    "HingeDoorSkill",
    "HomeSkill",
    "Insertion",
    "KnobSkill",
    "Opening",
    "PickPlaceExpert",
    "SideInsertSkill",
    "Skill",
    "SlideSkill",
    "StageSkill",
    "TaskExpert",
    "UnsupportedTaskError",
    "Waypoint",
    "orientation_action",
    "parse_goal",
    "parse_goals",
    "primitives_for",
]

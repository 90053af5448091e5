"""How every primitive moves the hand: OSC_POSE actions towards a list of `Waypoint`s (`Skill`), with
the gains and the hand's sizes they use; see the package docstring, "Control"."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .goals import UnsupportedTaskError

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
DRAWER_LIFT = 0.05  # m: the carry's height above the release into a part-opened drawer (else lift_height; was 8 cm)
ARM_REACH = 0.80  # m from the robot base, horizontally: the stretched arm stalled at 0.815 m (spatial/6)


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

"""What a task is (`Task`), and the pieces tasks share: MJCF bodies, poses, contacts, expert moves.

A task gives its objects (MJCF), places them from a seed's random generator, says from simulator state
whether the episode has succeeded (`success`, with the numbers it decided on in `measure`), scripts
an expert from privileged state (`plan`: a generator of actions, see `move` and `hold`) and describes the
scene in words from simulator state (`caption`, for pretraining the VLM: `retovla.vlm_pretrain`; the
phrases and the grid below are ours). The paper's Table I gives each task's instruction and cameras.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

import numpy as np

from .control import MAX_STEP, MAX_YAW, wrap_half_turn
from .scene import TABLE_Z

if TYPE_CHECKING:  # pragma: no cover
    from .env import SimEnv

OPEN, CLOSED = -1.0, 1.0
#: An object counts as at rest below these speeds (m/s, rad/s).
STILL_LINEAR, STILL_ANGULAR = 0.05, 0.5


class Task:
    """One task of the suite. Subclasses set the class attributes and implement the methods."""

    name: str = ""  # registry key (sim:<name>)
    title: str = ""  # the paper's task name (Table I)
    instruction: str = ""  # Table I's instruction, verbatim
    cameras: tuple[str, ...] = ()  # Table I's camera views
    episode_length: int = 300  # control steps (20 Hz) before an episode is cut
    reflections: bool = False  # render reflective materials (the mirror)
    objects: tuple[str, ...] = ()  # the bodies the hand picks up (the gate trace's gripper-object distance)
    #: ((x_low, y_low), (x_high, y_high)), metres: the table area the captions' 3 x 3 grid divides (`where`)
    area: tuple[tuple[float, float], tuple[float, float]] = ((-0.15, -0.2), (0.15, 0.2))

    def xml(self) -> str:
        """The task's objects: a `<mujoco>` document whose sections are merged into the scene."""
        raise NotImplementedError

    def place(self, env: SimEnv, rng: np.random.Generator) -> None:
        """Put the objects where this episode starts (after the simulation was reset)."""
        raise NotImplementedError

    def after_settle(self, env: SimEnv) -> None:
        """Record what the predicate compares against, once the objects have settled after `place`."""

    def on_substeps(self, env: SimEnv) -> None:
        """Task state that follows the physics (marks erased, objects lifted), every few physics steps."""

    def measure(self, env: SimEnv) -> dict:
        """The quantities `success` decides on (for tests, docs and debugging)."""
        raise NotImplementedError

    def success(self, env: SimEnv) -> bool:
        raise NotImplementedError

    def plan(self, env: SimEnv) -> Iterator[np.ndarray]:
        """The scripted expert: a generator of actions that reads the simulator state as it goes."""
        raise NotImplementedError

    def caption(self, env: SimEnv) -> str:
        """The scene in words, from simulator state: where the objects are, the gripper (`where`, `relation`,
        `gripper_phrase`). Deterministic: the same state gives the same words."""
        raise NotImplementedError


# -- MJCF -------------------------------------------------------------------------------------------


def fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.atleast_1d(values))


def box_body(name: str, half, rgba, *, free: bool = True, density: float = 500.0, condim: int = 4, extra: str = ""):
    """A box body (a free joint unless `free` is False), one geom named like the body."""
    joint = f'<freejoint name="{name}"/>' if free else ""
    return (
        f'<body name="{name}" pos="0 0 -1">{joint}'
        f'<geom name="{name}" type="box" size="{fmt(half)}" rgba="{fmt(rgba)}" density="{density}" '
        f'condim="{condim}" friction="1 0.005 0.0001"/>{extra}</body>'
    )


def document(*bodies: str, assets: str = "") -> str:
    return f"<mujoco><asset>{assets}</asset><worldbody>{''.join(bodies)}</worldbody></mujoco>"


# -- poses --------------------------------------------------------------------------------------------


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def set_free_pose(env: SimEnv, name: str, pos, yaw: float = 0.0) -> None:
    """Place a free body (`name` is its free joint) at `pos` with a yaw about the vertical, at rest."""
    joint = env.model.joint(name)
    q, v = joint.qposadr[0], joint.dofadr[0]
    env.data.qpos[q : q + 3] = pos
    env.data.qpos[q + 3 : q + 7] = yaw_quat(yaw)
    env.data.qvel[v : v + 6] = 0.0


def set_fixed_pos(env: SimEnv, name: str, pos, yaw: float = 0.0) -> None:
    """Move a body without joints (a fixture) to `pos` with a yaw (model state: reset sets it again)."""
    body = env.model.body(name)
    body.pos[:] = pos
    body.quat[:] = yaw_quat(yaw)


def body_yaw(env: SimEnv, name: str) -> float:
    """The yaw of a body's x axis about the vertical."""
    x_axis = env.data.body(name).xmat.reshape(3, 3)[:, 0]
    return float(np.arctan2(x_axis[1], x_axis[0]))


def tilt(env: SimEnv, name: str) -> float:
    """Angle (radians) between a body's local z axis and the vertical."""
    return float(np.arccos(np.clip(env.data.body(name).xmat.reshape(3, 3)[2, 2], -1.0, 1.0)))


def face_up_tilt(env: SimEnv, name: str) -> float:
    """Angle between the vertical and the nearest of a box's face normals (a cube stands on any face)."""
    rotation = env.data.body(name).xmat.reshape(3, 3)
    return float(np.arccos(np.clip(np.abs(rotation[2, :]).max(), -1.0, 1.0)))


def speed(env: SimEnv, name: str) -> tuple[float, float]:
    """(linear, angular) speed of a free body."""
    v = env.model.joint(name).dofadr[0]
    qvel = env.data.qvel[v : v + 6]
    return float(np.linalg.norm(qvel[:3])), float(np.linalg.norm(qvel[3:]))


def at_rest(env: SimEnv, *names: str) -> bool:
    return all(lin < STILL_LINEAR and ang < STILL_ANGULAR for lin, ang in (speed(env, n) for n in names))


def sample_apart(rng: np.random.Generator, count: int, low, high, min_distance: float, avoid=(), tries=2000):
    """`count` 2-D points uniform in [low, high], pairwise and from `avoid` at least `min_distance` apart."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    points: list[np.ndarray] = []
    for _ in range(tries):
        p = rng.uniform(low, high)
        if all(np.linalg.norm(p - q) >= min_distance for q in [*points, *map(np.asarray, avoid)]):
            points.append(p)
            if len(points) == count:
                return points
    raise RuntimeError(f"could not place {count} objects {min_distance} m apart in {low}..{high}")


# -- expert moves -------------------------------------------------------------------------------------


Target = np.ndarray | Callable[[], np.ndarray]


def move(
    env: SimEnv,
    target: Target,
    yaw: float | None = None,
    grip: float = OPEN,
    tolerance: float = 0.004,
    speed: float = 1.0,
    max_steps: int = 120,
) -> Iterator[np.ndarray]:
    """Actions that bring the grip site to `target` (a point, or a function of the current state read at
    every step) at `yaw` (None: the yaw the move starts with), with the gripper at `grip`; done when the
    site is within `tolerance` and the yaw within 0.03 rad, or after `max_steps`. `speed` caps the step
    (its largest coordinate; 1: MAX_STEP).

    The path is a straight line: a point moves along it at `speed` and each action brings the
    controller's goal onto that point (the expert reads the goal: it is privileged, as it reads object
    poses), so noise on the executed actions (DART) is corrected in full at the next step."""
    osc = env.osc
    yaw = osc.goal_yaw if yaw is None else wrap_half_turn(yaw)
    carrot = osc.goal_pos.copy()  # a point moving straight at the target; the goal is pulled onto it
    for _ in range(max_steps):
        goal = np.asarray(target() if callable(target) else target, dtype=float)
        step = goal - carrot
        largest = np.abs(step).max() / MAX_STEP
        carrot = carrot + (step if largest <= speed else step * speed / largest)
        delta = np.clip((carrot - osc.goal_pos) / MAX_STEP, -1.0, 1.0)  # corrects noise in full
        turn = np.clip((yaw - osc.goal_yaw) / MAX_YAW, -1.0, 1.0)
        if np.linalg.norm(goal - osc.pos) < tolerance and abs(wrap_half_turn(yaw - osc.yaw)) < 0.03:
            return
        yield np.array([*delta, turn, grip])


def hold(env: SimEnv, grip: float, steps: int, target: Target | None = None) -> Iterator[np.ndarray]:
    """Keep the goal where it is (or bring it to `target`), yaw included, with the gripper at `grip`, for
    `steps` steps (noise on the executed actions is corrected)."""
    osc = env.osc
    here, yaw = osc.goal_pos.copy(), osc.goal_yaw
    for _ in range(steps):
        goal = here if target is None else np.asarray(target() if callable(target) else target, dtype=float)
        delta = np.clip((goal - osc.goal_pos) / MAX_STEP, -1.0, 1.0)
        yield np.array([*delta, np.clip((yaw - osc.goal_yaw) / MAX_YAW, -1.0, 1.0), grip])


def pick(env: SimEnv, name: str, grasp_height: float, yaw: float, lift_to: float, clearance: float = 0.08):
    """Over the body (at the current height if higher), down to `grasp_height` (grip site z over the body's
    centre), close, lift to `lift_to`."""

    def over(height):
        return lambda: np.array([*env.data.body(name).xpos[:2], height])

    top = env.data.body(name).xpos[2] + clearance
    # travel at the height the hand is at (when higher): a straight line down to the next object could
    # sweep through what was just built
    yield from move(env, over(max(top, env.osc.goal_pos[2])), yaw, OPEN, tolerance=0.01)
    yield from move(env, over(top), yaw, OPEN, tolerance=0.004, speed=0.5)
    yield from move(env, over(env.data.body(name).xpos[2] + grasp_height), yaw, OPEN, speed=0.4, tolerance=0.004)
    yield from hold(env, CLOSED, 10)
    yield from move(env, np.array([*env.osc.goal_pos[:2], lift_to]), None, CLOSED, speed=0.5, tolerance=0.01)


def table_height(half_z: float) -> float:
    """The centre height of an object of half height `half_z` resting on the table."""
    return TABLE_Z + half_z


# -- captions (the scene in words, from simulator state; ours) ------------------------------------------


def where(xy, area) -> str:
    """The cell of a 3 x 3 grid over `area` ((x_low, y_low), (x_high, y_high)) that the point `xy` lies in (points
    outside fall in the nearest cell), seen from the robot (it faces +x, its left is +y; the top camera shows
    the robot at the bottom, so its left is the image's left): "at the back left", "in the middle", "at the front"."""
    (x_low, y_low), (x_high, y_high) = area
    row = int(np.clip((xy[0] - x_low) / (x_high - x_low) * 3, 0, 2))  # 0 front (near the robot) .. 2 back
    column = int(np.clip((xy[1] - y_low) / (y_high - y_low) * 3, 0, 2))  # 0 right .. 2 left
    words = [("front", "", "back")[row], ("right", "", "left")[column]]
    cell = " ".join(w for w in words if w)
    return f"at the {cell}" if cell else "in the middle"


def relation(xy, other_xy) -> str:
    """Where `xy` is from `other_xy` along the axis they differ most in: "left of", "right of", "behind"
    (further from the robot) or "in front of"."""
    dx, dy = np.asarray(xy[:2], float) - np.asarray(other_xy[:2], float)
    if abs(dy) >= abs(dx):
        return "left of" if dy > 0 else "right of"
    return "behind" if dx > 0 else "in front of"


#: The gripper is "above" an object when its grip site is within this distance of the object's centre, horizontally.
ABOVE = 0.04


def gripper_phrase(env: SimEnv, names: dict[str, str], area) -> str:
    """The gripper in words: what it holds (closed, touching one of the task's `objects`), else open or closed (its
    command) and the object it is above (within ABOVE horizontally, nearest first; `names`: body -> its words) or
    its grid cell over `area`."""
    grip = env.osc.pos
    state = "closed" if env.osc.grip > 0 else "open"
    if state == "closed":
        for body in env.spec_task.objects:
            if body in names and env.touching_robot(body):
                return f"the gripper holds {names[body]}."
    near = sorted((float(np.linalg.norm(env.data.body(b).xpos[:2] - grip[:2])), b) for b in names)
    if near and near[0][0] < ABOVE:
        return f"the gripper is {state} above {names[near[0][1]]}."
    return f"the gripper is {state} {where(grip, area)}."

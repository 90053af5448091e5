"""Pull and Place (Jenga): pull the protruding blue block out of the tower and place it on top (Table I: Top, Wrist).

The tower: 4 layers of 3 wooden blocks (10 x 3.3 x 2 cm, friction 0.4), layers crossing at right
angles; the blue block is 1.6 cm thick, so it carries no load (a loose block). Layout per seed: the
tower's centre uniform in x in [0.0, 0.08], y in [-0.1, 0.1], its yaw in [-30, 30] degrees; the blue
block is one of the three of the third layer (which one: per seed), pushed 4.5 cm out of the tower's
face toward the robot.

Success (simulator state):
  - the blue block lies on top: its centre 3 cm or less (horizontally) from the tower's axis (the
    centre of the top layer's blocks), its centre 0.8 cm +- 1 cm above the top layer's top, flat (its z
    axis within 15 degrees of the vertical), not touching the robot, at rest;
  - the tower stands: every other block within 2 cm of where it settled at the start and tilted
    less than 15 degrees (a fallen or dragged tower fails).

Caption (ours): the tower's cell on a 3 x 3 grid over its placement area; the blue block on top of the tower, or
sticking out of its left, middle or right (seen from the robot), or where it is once out; the gripper.
"""

from __future__ import annotations

import numpy as np

from ..scene import TABLE_Z
from ..task import (
    CLOSED,
    OPEN,
    Task,
    at_rest,
    document,
    fmt,
    gripper_phrase,
    hold,
    move,
    set_free_pose,
    tilt,
    where,
)

BLOCK_HALF = (0.05, 0.0163, 0.01)
#: The blue block is 4 mm thinner: the layer above rests on its neighbours, so it is loose (the block a
#: player would choose; pulling a loaded block drags the layer above with it).
BLUE_HALF = (0.05, 0.0163, 0.008)
SPACING = 0.0335  # between neighbouring blocks of a layer (0.9 mm gaps)
LAYERS, BLUE_LAYER, PROTRUSION = 4, 2, 0.045
FRICTION = 0.4  # wood on wood
DISPLACED, TOPPLED, FLAT, NEAR_AXIS, HEIGHT_TOLERANCE = 0.02, np.radians(15), np.radians(15), 0.03, 0.01
WOODS, BLUE = ((0.8, 0.62, 0.4, 1), (0.7, 0.53, 0.33, 1)), (0.15, 0.3, 0.85, 1)  # two wood tones alternate


WOOD_BLOCKS = tuple(f"block_{i}" for i in range(3 * LAYERS - 1))  # the tower's wooden blocks


def _block(name: str, rgba, half=BLOCK_HALF, condim: int = 3) -> str:
    return (
        f'<body name="{name}" pos="0 0 -1"><freejoint name="{name}"/>'
        f'<geom name="{name}" type="box" size="{fmt(half)}" rgba="{fmt(rgba)}" density="500" '
        f'condim="{condim}" friction="{FRICTION} 0.005 0.0001"/></body>'
    )


class Jenga(Task):
    name = "jenga"
    title = "Pull and Place (Jenga)"
    instruction = "Pull out the protruding blue Jenga block from the tower carefully, and place it on top of the stack"
    cameras = ("top", "wrist")
    episode_length = 300
    objects = ("blue_block",)  # the block pulled and placed (the tower's others are not picked up)
    area = ((0.0, -0.1), (0.08, 0.1))

    def xml(self) -> str:
        wood = [_block(name, WOODS[i % 2]) for i, name in enumerate(WOOD_BLOCKS)]
        return document(*wood, _block("blue_block", BLUE, BLUE_HALF, condim=4))

    def place(self, env, rng) -> None:
        self.center = np.array([rng.uniform(0.0, 0.08), rng.uniform(-0.1, 0.1)])
        self.yaw = float(rng.uniform(-np.pi / 6, np.pi / 6))
        self.blue_slot = int(rng.integers(3))
        wood = iter(WOOD_BLOCKS)
        self.layers: dict[int, list[str]] = {}
        for layer in range(LAYERS):
            for slot in range(3):
                along = (0.0, (slot - 1) * SPACING) if layer % 2 == 0 else ((slot - 1) * SPACING, 0.0)
                block_yaw = self.yaw if layer % 2 == 0 else self.yaw + np.pi / 2
                name = next(wood) if (layer, slot) != (BLUE_LAYER, self.blue_slot) else "blue_block"
                z = TABLE_Z + BLOCK_HALF[2] + layer * (2 * BLOCK_HALF[2] + 1e-4)
                if name == "blue_block":
                    along, z = (-PROTRUSION, along[1]), z - BLOCK_HALF[2] + BLUE_HALF[2]
                set_free_pose(env, name, (*self.to_world(along), z), block_yaw)
                self.layers.setdefault(layer, []).append(name)

    def to_world(self, local) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return self.center + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])

    def after_settle(self, env) -> None:
        self.start = {n: env.data.body(n).xpos.copy() for n in WOOD_BLOCKS}

    def measure(self, env) -> dict:
        d = env.data
        top_layer = self.layers[LAYERS - 1]
        axis = np.mean([d.body(n).xpos[:2] for n in top_layer], axis=0)
        top = max(d.body(n).xpos[2] for n in top_layer) + BLOCK_HALF[2]
        blue = d.body("blue_block").xpos
        moved = max(float(np.linalg.norm(d.body(n).xpos - self.start[n])) for n in WOOD_BLOCKS)
        tilted = max(tilt(env, n) for n in WOOD_BLOCKS)
        return {
            "blue_from_axis": float(np.linalg.norm(blue[:2] - axis)),
            "blue_above_top": float(blue[2] - top),
            "blue_tilt": tilt(env, "blue_block"),
            "tower_moved": moved,
            "tower_tilt": tilted,
            "touching_robot": env.touching_robot("blue_block"),
            "at_rest": at_rest(env, "blue_block", *WOOD_BLOCKS),
        }

    def success(self, env) -> bool:
        m = self.measure(env)
        on_top = m["blue_from_axis"] <= NEAR_AXIS and abs(m["blue_above_top"] - BLUE_HALF[2]) <= HEIGHT_TOLERANCE
        standing = m["tower_moved"] <= DISPLACED and m["tower_tilt"] < TOPPLED
        return on_top and m["blue_tilt"] <= FLAT and standing and not m["touching_robot"] and m["at_rest"]

    def caption(self, env) -> str:
        blue = env.data.body("blue_block").xpos
        offset = blue[:2] - self.center
        lateral = float(offset @ np.array([-np.sin(self.yaw), np.cos(self.yaw)]))  # along the layer, + is left
        if blue[2] > TABLE_Z + LAYERS * 2 * BLOCK_HALF[2] - 0.002:
            block = "the blue block is on top of the tower."
        elif np.linalg.norm(offset) < 0.12:
            side = "the left" if lateral > SPACING / 2 else "the right" if lateral < -SPACING / 2 else "the middle"
            block = f"the blue block sticks out of {side} of the tower."
        else:
            block = f"the blue block is out of the tower, {where(blue, self.area)}."
        gripper = gripper_phrase(env, {"blue_block": "the blue block"}, self.area)
        return f"the tower is {where(self.center, self.area)}. {block} {gripper}"

    def plan(self, env):
        d = env.data
        grip_z = d.body("blue_block").xpos[2] - 0.003  # the finger pads' centres 3.5 mm above the grip site
        grasp = self.to_world((-PROTRUSION - BLOCK_HALF[0] / 2 - 0.005, (self.blue_slot - 1) * SPACING))
        yield from move(env, np.array([*grasp, grip_z + 0.1]), self.yaw, OPEN, tolerance=0.01)
        yield from move(env, np.array([*grasp, grip_z + 0.04]), self.yaw, OPEN, tolerance=0.004, speed=0.5)
        yield from move(env, np.array([*grasp, grip_z]), self.yaw, OPEN, tolerance=0.002, speed=0.3)
        yield from hold(env, CLOSED, 10)
        out = self.to_world((-PROTRUSION - BLOCK_HALF[0] / 2 - 0.085, (self.blue_slot - 1) * SPACING))
        # pulled out pressing lightly down on the layer below, away from the layer above
        yield from move(env, np.array([*out, grip_z - 0.0015]), None, CLOSED, tolerance=0.005, speed=0.25)
        top = TABLE_Z + LAYERS * 2 * BLOCK_HALF[2]
        yield from move(env, np.array([*out, top + 0.07]), None, CLOSED, tolerance=0.01, speed=0.5)
        offset = d.body("blue_block").xpos - env.osc.pos  # the block's centre from the grip site
        goal = self.to_world((0.0, 0.0)) - offset[:2]
        yield from move(env, np.array([*goal, top + 0.07]), None, CLOSED, tolerance=0.006)
        release = top + BLUE_HALF[2] + 0.004 - offset[2]
        yield from move(env, np.array([*goal, release + 0.02]), None, CLOSED, tolerance=0.004, speed=0.4)
        yield from move(env, np.array([*goal, release]), None, CLOSED, tolerance=0.003, speed=0.2)
        yield from hold(env, OPEN, 8)
        yield from move(env, np.array([*goal, top + 0.12]), None, OPEN, tolerance=0.01, speed=0.5)

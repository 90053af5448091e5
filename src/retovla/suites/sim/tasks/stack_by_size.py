"""Stack by Size: three red cubes stacked on the fixed blue platform, largest at the bottom (Table I: Top, Side).

Layout per seed: red cubes of 6, 4.5 and 3 cm and the blue platform (10 x 10 cm, 2 cm high, a fixture)
at uniform places at least 12 cm apart in x in [-0.14, 0.14], y in [-0.22, 0.22]; the cubes with a yaw
in [-45, 45] degrees, the platform with one in [-30, 30].

Success (simulator state), in the right order and standing:
  - the 6 cm cube's centre over the platform's top at least 1 cm inside its edge (platform frame), its
    centre 3 cm +- 1 cm above the top;
  - the 4.5 cm cube's centre within 2 cm (horizontally) of the 6 cm cube's and 5.25 cm +- 1 cm above it
    (the two half sizes); the 3 cm cube likewise on the 4.5 cm one (within 1.5 cm, 3.75 cm +- 1 cm above);
  - every cube a face up within 10 degrees, none touching the robot, all at rest (< 5 cm/s, < 0.5 rad/s).
A cube in the wrong place in the order fails the height test of its level; a toppled tower fails both.

Caption (ours): per cube, largest first, that it is stacked where the order wants it (on the platform, on the
cube one size up) or where it is on a 3 x 3 grid over the placement area and where from the platform; then the
platform's cell and the gripper.
"""

from __future__ import annotations

import itertools

import numpy as np

from ..scene import TABLE_Z
from ..task import (
    CLOSED,
    OPEN,
    Task,
    at_rest,
    body_yaw,
    box_body,
    document,
    face_up_tilt,
    gripper_phrase,
    hold,
    move,
    pick,
    relation,
    sample_apart,
    set_fixed_pos,
    set_free_pose,
    table_height,
    where,
)
from .pick_place import cube_grasp_yaw

#: (body name, half size), bottom to top
CUBES = (("cube_large", 0.03), ("cube_medium", 0.0225), ("cube_small", 0.015))
PLATFORM_HALF = (0.05, 0.05, 0.01)
PLATFORM_TOP = 2 * PLATFORM_HALF[2]  # above the table
INSIDE_MARGIN, HEIGHT_TOLERANCE, UPRIGHT = 0.01, 0.01, np.radians(10)
#: how far (horizontally) a cube's centre may be from the centre of the cube under it
CENTRED = {"cube_medium": 0.02, "cube_small": 0.015}
RED, BLUE = (0.85, 0.1, 0.1, 1), (0.15, 0.3, 0.85, 1)
#: the captions' words for the bodies
NAMES = {"cube_large": "the large cube", "cube_medium": "the medium cube", "cube_small": "the small cube"}
NAMES["platform"] = "the blue platform"


class StackBySize(Task):
    name = "stack_by_size"
    title = "Stack by Size"
    instruction = "Pick up the red cubes and stack them on the fixed blue platform in order from largest to smallest..."
    cameras = ("top", "side")
    episode_length = 600
    objects = tuple(name for name, _ in CUBES)
    area = ((-0.14, -0.22), (0.14, 0.22))

    def xml(self) -> str:
        cubes = [box_body(name, [half] * 3, RED) for name, half in CUBES]
        platform = box_body("platform", PLATFORM_HALF, BLUE, free=False)
        return document(*cubes, platform)

    def place(self, env, rng) -> None:
        spots = sample_apart(rng, 4, (-0.14, -0.22), (0.14, 0.22), 0.12)
        self.platform_xy, self.platform_yaw = np.asarray(spots[0]), float(rng.uniform(-np.pi / 6, np.pi / 6))
        set_fixed_pos(env, "platform", (*spots[0], TABLE_Z + PLATFORM_HALF[2]), self.platform_yaw)
        for (name, half), xy in zip(CUBES, spots[1:], strict=True):
            set_free_pose(env, name, (*xy, table_height(half)), float(rng.uniform(-np.pi / 4, np.pi / 4)))

    def measure(self, env) -> dict:
        d = env.data
        pos = {name: d.body(name).xpos.copy() for name, _ in CUBES}
        half = dict(CUBES)
        c, s = np.cos(self.platform_yaw), np.sin(self.platform_yaw)
        offset = pos["cube_large"][:2] - self.platform_xy
        local = np.array([c * offset[0] + s * offset[1], -s * offset[0] + c * offset[1]])
        levels = {
            "cube_large": {
                "inside": bool(np.all(np.abs(local) <= np.asarray(PLATFORM_HALF[:2]) - INSIDE_MARGIN)),
                "height": float(pos["cube_large"][2] - TABLE_Z - PLATFORM_TOP),
                "expected": half["cube_large"],
            }
        }
        for (below, below_half), (name, own) in itertools.pairwise(CUBES):
            levels[name] = {
                "inside": float(np.linalg.norm(pos[name][:2] - pos[below][:2])) <= CENTRED[name],
                "height": float(pos[name][2] - pos[below][2]),
                "expected": below_half + own,
            }
        for name, level in levels.items():
            level["resting"] = abs(level["height"] - level["expected"]) <= HEIGHT_TOLERANCE
            level["tilt"] = face_up_tilt(env, name)
        names = [n for n, _ in CUBES]
        return {
            "levels": levels,
            "touching_robot": any(env.touching_robot(n) for n in names),
            "at_rest": at_rest(env, *names),
        }

    def success(self, env) -> bool:
        m = self.measure(env)
        stacked = all(v["inside"] and v["resting"] and v["tilt"] <= UPRIGHT for v in m["levels"].values())
        return stacked and not m["touching_robot"] and m["at_rest"]

    def caption(self, env) -> str:
        levels = self.measure(env)["levels"]
        below = dict(zip([n for n, _ in CUBES[1:]], ["cube_large", "cube_medium"], strict=True)) | {
            "cube_large": "platform"
        }
        parts = []
        for name, _ in CUBES:
            if levels[name]["inside"] and levels[name]["resting"]:
                parts.append(f"{NAMES[name]} is on {NAMES[below[name]]}.")
            else:
                xy = env.data.body(name).xpos
                parts.append(f"{NAMES[name]} is {where(xy, self.area)}, {relation(xy, self.platform_xy)} the platform.")
        parts.append(f"the blue platform is {where(self.platform_xy, self.area)}.")
        return " ".join([*parts, gripper_phrase(env, NAMES, self.area)])

    def plan(self, env):
        d = env.data
        below_xy, top_z = self.platform_xy, TABLE_Z + PLATFORM_TOP  # where the next cube goes
        for name, half in CUBES:
            yaw = cube_grasp_yaw(body_yaw(env, name))
            safe = top_z + 2 * half + 0.1
            yield from pick(env, name, grasp_height=0.0, yaw=yaw, lift_to=max(safe, TABLE_Z + 0.15))
            held = d.body(name).xpos[2] - env.osc.pos[2]
            release = np.array([*below_xy, top_z + half + 0.005 - held])
            yield from move(env, np.array([*below_xy, env.osc.goal_pos[2]]), None, CLOSED, tolerance=0.008)
            yield from move(env, release + np.array([0.0, 0.0, 0.03]), None, CLOSED, tolerance=0.005, speed=0.5)
            yield from move(env, release, None, CLOSED, tolerance=0.003, speed=0.25)
            yield from hold(env, OPEN, 8)
            yield from move(env, np.array([*below_xy, top_z + 2 * half + 0.08]), None, OPEN, tolerance=0.01)
            below_xy = d.body(name).xpos[:2].copy()
            top_z = d.body(name).xpos[2] + half

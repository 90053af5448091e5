"""Pick and Place: the red cube onto the pallet (Table I: Top, Side).

Layout per seed: the 4 cm red cube and the 14 cm wooden pallet (a fixture on two runners, top 2.8 cm
above the table) at uniform places at least 16 cm apart in x in [-0.12, 0.12], y in [-0.2, 0.2], each
with a yaw in [-45, 45] degrees.

Success (simulator state): the cube's centre lies over the pallet's top, at least 1 cm inside its edge
(in the pallet's frame); the cube rests on it (its centre 2 cm +- 1 cm above the top, a face up within
10 degrees); it touches no part of the robot; it is at rest (< 5 cm/s, < 0.5 rad/s).

Caption (ours): where the cube and the pallet are on a 3 x 3 grid over the placement area, where the cube is from
the pallet (or that it is on it), and the gripper ("the red cube is at the front left, right of the pallet. the
pallet is at the back. the gripper is open in the middle.").
"""

from __future__ import annotations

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
    fmt,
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

CUBE_HALF = 0.02
PALLET_HALF = (0.07, 0.07)
RUNNER_HEIGHT, BOARD_HALF_Z = 0.016, 0.006
PALLET_TOP = RUNNER_HEIGHT + 2 * BOARD_HALF_Z  # above the table
INSIDE_MARGIN, HEIGHT_TOLERANCE, UPRIGHT = 0.01, 0.01, np.radians(10)
RED, WOOD, WOOD_DARK = (0.85, 0.1, 0.1, 1), (0.62, 0.45, 0.26, 1), (0.45, 0.3, 0.16, 1)


def pallet_body(name: str = "pallet") -> str:
    hx, hy = PALLET_HALF
    runners = "".join(
        f'<geom name="{name}_runner{i}" type="box" size="{hx} 0.012 {RUNNER_HEIGHT / 2}" '
        f'pos="0 {sign * (hy - 0.015)} {RUNNER_HEIGHT / 2}" rgba="{fmt(WOOD_DARK)}"/>'
        for i, sign in enumerate((-1, 1))
    )
    board = (
        f'<geom name="{name}" type="box" size="{hx} {hy} {BOARD_HALF_Z}" pos="0 0 {RUNNER_HEIGHT + BOARD_HALF_Z}" '
        f'rgba="{fmt(WOOD)}" friction="1 0.005 0.0001"/>'
    )
    return f'<body name="{name}" pos="0 0 0">{runners}{board}</body>'


def cube_grasp_yaw(yaw: float) -> float:
    """The gripper yaw that squeezes two faces of a cube (or box) at `yaw`: the one within 45 degrees."""
    return float((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)


class PickPlace(Task):
    name = "pick_place"
    title = "Pick and Place"
    instruction = "Pick up the red cube and place it on the pallet"
    cameras = ("top", "side")
    episode_length = 200
    objects = ("cube",)
    area = ((-0.12, -0.2), (0.12, 0.2))

    def xml(self) -> str:
        return document(box_body("cube", [CUBE_HALF] * 3, RED), pallet_body())

    def place(self, env, rng) -> None:
        cube, pallet = sample_apart(rng, 2, (-0.12, -0.2), (0.12, 0.2), 0.16)
        self.pallet_xy, self.pallet_yaw = np.asarray(pallet), float(rng.uniform(-np.pi / 4, np.pi / 4))
        set_fixed_pos(env, "pallet", (*pallet, TABLE_Z), self.pallet_yaw)
        set_free_pose(env, "cube", (*cube, table_height(CUBE_HALF)), float(rng.uniform(-np.pi / 4, np.pi / 4)))

    def measure(self, env) -> dict:
        d = env.data
        c, s = np.cos(self.pallet_yaw), np.sin(self.pallet_yaw)
        offset = d.body("cube").xpos[:2] - self.pallet_xy
        local = np.array([c * offset[0] + s * offset[1], -s * offset[0] + c * offset[1]])
        inside = bool(np.all(np.abs(local) <= np.asarray(PALLET_HALF) - INSIDE_MARGIN))
        height = float(d.body("cube").xpos[2] - (TABLE_Z + PALLET_TOP))
        return {
            "offset_in_pallet": local.tolist(),
            "inside": inside,
            "height_above_top": height,
            "resting": abs(height - CUBE_HALF) <= HEIGHT_TOLERANCE,
            "tilt": face_up_tilt(env, "cube"),
            "touching_robot": env.touching_robot("cube"),
            "at_rest": at_rest(env, "cube"),
        }

    def success(self, env) -> bool:
        m = self.measure(env)
        return m["inside"] and m["resting"] and m["tilt"] <= UPRIGHT and not m["touching_robot"] and m["at_rest"]

    def caption(self, env) -> str:
        cube, m = env.data.body("cube").xpos, self.measure(env)
        if m["inside"] and m["resting"]:
            first = "the red cube is on the pallet."
        else:
            first = f"the red cube is {where(cube, self.area)}, {relation(cube, self.pallet_xy)} the pallet."
        names = {"cube": "the red cube", "pallet": "the pallet"}
        return f"{first} the pallet is {where(self.pallet_xy, self.area)}. {gripper_phrase(env, names, self.area)}"

    def plan(self, env):
        d = env.data
        yaw = cube_grasp_yaw(body_yaw(env, "cube"))
        yield from pick(env, "cube", grasp_height=0.0, yaw=yaw, lift_to=TABLE_Z + 0.15)
        held = d.body("cube").xpos[2] - env.osc.pos[2]  # the cube's centre below (or above) the grip site
        release_z = TABLE_Z + PALLET_TOP + CUBE_HALF + 0.006 - held
        over = np.array([*self.pallet_xy, TABLE_Z + 0.15])
        yield from move(env, over, None, CLOSED, tolerance=0.01)
        yield from move(env, np.array([*self.pallet_xy, release_z]), None, CLOSED, tolerance=0.004, speed=0.5)
        yield from hold(env, OPEN, 8)
        yield from move(env, np.array([*self.pallet_xy, TABLE_Z + 0.2]), None, OPEN, tolerance=0.01, speed=0.6)

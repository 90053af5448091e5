"""Build Domino Line: red, orange, yellow and green dominoes picked in that order and stood upright in a
straight line (Table I: Top, Wrist; the paper's long-horizon task).

Dominoes: 2 x 5 x 8 cm (thin, wide, tall). Layout per seed: the four stand upright at uniform places at
least 9 cm apart in the near half of the table (x in [-0.17, -0.03], y in [-0.2, 0.2]), each with a yaw
in [-90, 90] degrees. The expert builds the line across the far half (x = 0.1, y = -0.09 .. 0.09, 6 cm
apart, red at -y), faces across the line; the predicate accepts any line that meets the tolerances.

Success (simulator state):
  - upright: every domino's long axis within 10 degrees of the vertical and its centre 4 cm +- 1 cm
    above the table (standing on the table, not on another domino);
  - straight: every centre within 1.5 cm of the least-squares line through the four;
  - spacing: neighbours along the line 4 to 10 cm apart (centre to centre);
  - facing: each domino's thin axis within 25 degrees of the line's direction (a domino line);
  - order: along the line the colours read red, orange, yellow, green (from either end), and the
    dominoes were first lifted off the table (2 cm above where they stood) in that order;
  - none touches the robot, all at rest.

Caption (ours): per domino, red to green, whether it stands or lies and its cell on a 3 x 3 grid over the table's
working area (x in [-0.17, 0.13], y in [-0.2, 0.2]: the near half where they start, the far half where the line
goes); the gripper.
"""

from __future__ import annotations

import numpy as np

from ..scene import TABLE_Z
from ..task import (
    Task,
    at_rest,
    body_yaw,
    box_body,
    document,
    gripper_phrase,
    hold,
    move,
    sample_apart,
    set_free_pose,
    table_height,
    tilt,
    where,
)

HALF = (0.01, 0.025, 0.04)
COLOURS = {
    "red": (0.85, 0.1, 0.1, 1),
    "orange": (0.95, 0.5, 0.08, 1),
    "yellow": (0.95, 0.85, 0.1, 1),
    "green": (0.15, 0.65, 0.2, 1),
}
DOMINOES = tuple(f"domino_{c}" for c in COLOURS)
LINE_X, LINE_Y = 0.1, (-0.09, -0.03, 0.03, 0.09)
UPRIGHT, HEIGHT_TOLERANCE, STRAIGHT, FACING = np.radians(10), 0.01, 0.015, np.radians(25)
SPACING = (0.04, 0.10)
LIFTED = 0.02  # a domino counts as picked up once its centre is this far above where it stood
HALF_OPEN = 0.0  # the expert's open gripper: 4 cm between the fingers (full opening could touch a neighbour)


def line_fit(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre, unit direction, perpendicular distances) of the least-squares line through 2-D points."""
    centre = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centre)
    direction = vt[0]
    normal = np.array([-direction[1], direction[0]])
    return centre, direction, np.abs((points - centre) @ normal)


class DominoLine(Task):
    name = "domino_line"
    title = "Build Domino Line"
    instruction = (
        "Pick up the red, orange, yellow, and green blocks in that order, and place them upright in a straight line..."
    )
    cameras = ("top", "wrist")
    episode_length = 700
    objects = DOMINOES
    area = ((-0.17, -0.2), (0.13, 0.2))

    def xml(self) -> str:
        return document(*(box_body(n, HALF, rgba) for n, rgba in zip(DOMINOES, COLOURS.values(), strict=True)))

    def place(self, env, rng) -> None:
        spots = sample_apart(rng, 4, (-0.17, -0.2), (-0.03, 0.2), 0.09)
        for name, xy in zip(DOMINOES, spots, strict=True):
            set_free_pose(env, name, (*xy, table_height(HALF[2]) + 1e-4), float(rng.uniform(-np.pi / 2, np.pi / 2)))
        self.lifted: list[str] = []

    def after_settle(self, env) -> None:
        self.rest_z = {n: float(env.data.body(n).xpos[2]) for n in DOMINOES}

    def on_substeps(self, env) -> None:
        for name in DOMINOES:
            if name not in self.lifted and env.data.body(name).xpos[2] > self.rest_z[name] + LIFTED:
                self.lifted.append(name)

    def measure(self, env) -> dict:
        d = env.data
        centres = np.array([d.body(n).xpos[:2] for n in DOMINOES])
        _, direction, off_line = line_fit(centres)
        along = centres @ direction
        order = np.argsort(along)
        gaps = np.diff(np.sort(along))
        line_angle = np.arctan2(direction[1], direction[0])
        facing = [abs((body_yaw(env, n) - line_angle + np.pi / 2) % np.pi - np.pi / 2) for n in DOMINOES]
        return {
            "tilts": [tilt(env, n) for n in DOMINOES],
            "heights": [float(d.body(n).xpos[2] - TABLE_Z) for n in DOMINOES],
            "off_line": off_line.tolist(),
            "gaps": gaps.tolist(),
            "facing": facing,
            "line_order": [DOMINOES[i] for i in order],
            "lift_order": list(self.lifted),
            "touching_robot": any(env.touching_robot(n) for n in DOMINOES),
            "at_rest": at_rest(env, *DOMINOES),
        }

    def success(self, env) -> bool:
        m = self.measure(env)
        upright = max(m["tilts"]) <= UPRIGHT and all(abs(h - HALF[2]) <= HEIGHT_TOLERANCE for h in m["heights"])
        straight = max(m["off_line"]) <= STRAIGHT
        spaced = all(SPACING[0] <= g <= SPACING[1] for g in m["gaps"])
        faced = max(m["facing"]) <= FACING
        ordered = m["line_order"] in (list(DOMINOES), list(reversed(DOMINOES))) and m["lift_order"] == list(DOMINOES)
        return upright and straight and spaced and faced and ordered and not m["touching_robot"] and m["at_rest"]

    def caption(self, env) -> str:
        names = {n: f"the {n.removeprefix('domino_')} block" for n in DOMINOES}
        parts = []
        for name in DOMINOES:
            pose = "stands" if tilt(env, name) < np.radians(30) else "lies"
            parts.append(f"{names[name]} {pose} {where(env.data.body(name).xpos, self.area)}.")
        return " ".join([*parts, gripper_phrase(env, names, self.area)])

    def plan(self, env):
        d = env.data
        carry = TABLE_Z + 2 * HALF[2] + 0.1
        for name, y in zip(DOMINOES, LINE_Y, strict=True):
            grasp_yaw = body_yaw(env, name) - np.pi / 2  # the fingers close along the thin axis

            def over(height, name=name):
                return lambda: np.array([*d.body(name).xpos[:2], height])

            grasp_z = d.body(name).xpos[2] + 0.015
            yield from move(env, over(carry), grasp_yaw, HALF_OPEN, tolerance=0.01)
            yield from move(env, over(grasp_z + 0.05), grasp_yaw, HALF_OPEN, tolerance=0.004, speed=0.5)
            yield from move(env, over(grasp_z), grasp_yaw, HALF_OPEN, tolerance=0.003, speed=0.4)
            yield from hold(env, 1.0, 10)
            yield from move(env, np.array([*env.osc.goal_pos[:2], carry]), None, 1.0, tolerance=0.01, speed=0.6)
            held = d.body(name).xpos - env.osc.pos
            target = np.array([LINE_X, y]) - held[:2]
            yield from move(env, np.array([*target, carry]), 0.0, 1.0, tolerance=0.008)
            held = d.body(name).xpos - env.osc.pos  # again, after the turn
            target = np.array([LINE_X, y]) - held[:2]
            release = TABLE_Z + HALF[2] + 0.003 - held[2]
            yield from move(env, np.array([*target, release + 0.03]), 0.0, 1.0, tolerance=0.004, speed=0.5)
            yield from move(env, np.array([*target, release]), 0.0, 1.0, tolerance=0.003, speed=0.25)
            yield from hold(env, HALF_OPEN, 8)
            yield from move(env, np.array([*target, carry]), None, HALF_OPEN, tolerance=0.01, speed=0.6)

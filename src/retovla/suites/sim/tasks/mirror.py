"""Clean Marker on Mirror: pick up the eraser and erase the marker drawing from the mirror (Table I: Wrist only).

The mirror (30 x 20 cm, MuJoCo's planar reflection: `reflectance` on the face toward the robot) stands
upright across the far side of the table (its face at x = 0.145); the wrist camera, the only camera,
sees the mirror ahead and in it the table, the eraser and the arm itself. Layout per seed: six marker
dots (2 cm discs) along a random scribble on the mirror (y in [-0.1, 0.1], z 6 to 17 cm above the table),
and the eraser (8 x 3 x 2.4 cm) at a uniform place in x in [-0.15, -0.01], y in [-0.15, 0.15] with a yaw
in [-45, 45] degrees.

Erasing (simulator state, every 10 ms): while the eraser touches the mirror, every mark whose centre
lies inside the eraser's box grown by the mark's radius and 2 mm is erased (it disappears from the
images). Success: at least 80 % of the marks erased (5 of 6).
"""

from __future__ import annotations

import numpy as np

from ..scene import TABLE_Z
from ..task import CLOSED, OPEN, Task, body_yaw, document, fmt, hold, move, sample_apart, set_free_pose, table_height

MIRROR_X, MIRROR_HALF = 0.15, (0.1, 0.15, 0.005)  # centre x; half height (z), width (y), thickness (x)
MIRROR_Z = TABLE_Z + 0.005 + MIRROR_HALF[0]  # centre height (it stands on a 5 mm foot)
FACE_X = MIRROR_X - MIRROR_HALF[2]  # the reflective face, toward the robot
MARKS, MARK_RADIUS, ERASE_MARGIN, NEEDED = 6, 0.01, 0.002, 0.8
ERASER_HALF, GRASP_BACK = (0.04, 0.015, 0.012), 0.02  # grasped 2 cm behind its centre: the hand clears the mirror
INK, ERASER = (0.1, 0.1, 0.35, 1), (0.3, 0.6, 0.9, 1)
#: The mirror's body frame: local z (the reflective face's normal) along world -x, local x up.
MIRROR_QUAT = (0.7071068, 0.0, -0.7071068, 0.0)


def _mirror() -> str:
    hz, hy, hx = MIRROR_HALF
    marks = "".join(
        f'<geom name="mark_{i}" type="cylinder" size="{MARK_RADIUS} 0.0008" pos="0 0 {hx + 0.0009}" '
        f'rgba="{fmt(INK)}" contype="0" conaffinity="0" group="2"/>'
        for i in range(MARKS)
    )
    frame = "".join(
        f'<geom name="mirror_frame{i}" type="box" size="{fmt(size)}" pos="{fmt(pos)}" rgba=".25 .22 .2 1" '
        f'contype="0" conaffinity="0" group="2"/>'
        for i, (size, pos) in enumerate(
            [
                ((0.008, hy + 0.008, hx + 0.002), (hz + 0.008, 0, 0)),
                ((0.008, hy + 0.008, hx + 0.002), (-hz - 0.008, 0, 0)),
                ((hz, 0.008, hx + 0.002), (0, hy + 0.008, 0)),
                ((hz, 0.008, hx + 0.002), (0, -hy - 0.008, 0)),
            ]
        )
    )
    return (
        f'<body name="mirror" pos="{MIRROR_X} 0 {MIRROR_Z}" quat="{fmt(MIRROR_QUAT)}">'
        f'<geom name="mirror" type="box" size="{hz} {hy} {hx}" material="mirror"/>{frame}{marks}</body>'
    )


def _eraser() -> str:
    return (
        f'<body name="eraser" pos="0 0 -1"><freejoint name="eraser"/>'
        f'<geom name="eraser" type="box" size="{fmt(ERASER_HALF)}" rgba="{fmt(ERASER)}" density="300" '
        f'condim="4" friction="1 0.005 0.0001"/></body>'
    )


def scribble(rng: np.random.Generator) -> np.ndarray:
    """Six (y, z) points, 3 cm apart, turning by up to 60 degrees at each: a stroke of marker."""
    for _ in range(1000):
        point = np.array([rng.uniform(-0.06, 0.06), rng.uniform(TABLE_Z + 0.09, TABLE_Z + 0.14)])
        heading, points = rng.uniform(0, 2 * np.pi), [point]
        for _ in range(MARKS - 1):
            heading += rng.uniform(-np.pi / 3, np.pi / 3)
            points.append(points[-1] + 0.03 * np.array([np.cos(heading), np.sin(heading)]))
        p = np.array(points)
        if np.all(np.abs(p[:, 0]) <= 0.1) and np.all((p[:, 1] >= TABLE_Z + 0.06) & (p[:, 1] <= TABLE_Z + 0.17)):
            return p
    raise RuntimeError("no scribble fits the mirror")


class CleanMirror(Task):
    name = "mirror"
    title = "Clean Marker on Mirror"
    instruction = "Pick up the eraser using mirror reflection, erase drawing from mirror"
    cameras = ("wrist",)
    episode_length = 400
    objects = ("eraser",)
    reflections = True

    def xml(self) -> str:
        assets = '<material name="mirror" rgba=".25 .27 .3 1" reflectance="0.9" specular="0.3" shininess="0.9"/>'
        return document(_mirror(), _eraser(), assets=assets)

    def place(self, env, rng) -> None:
        self.marks = scribble(rng)  # (y, z) on the mirror face
        m = env.model
        for i, (y, z) in enumerate(self.marks):
            # mirror frame: local x = world z (about the centre), local y = world y
            m.geom(f"mark_{i}").pos[:2] = (z - MIRROR_Z, y)
        self.erased = np.zeros(MARKS, dtype=bool)
        (xy,) = sample_apart(rng, 1, (-0.15, -0.15), (-0.01, 0.15), 0.0)
        set_free_pose(env, "eraser", (*xy, table_height(ERASER_HALF[2])), float(rng.uniform(-np.pi / 4, np.pi / 4)))
        self._mirror_geom = m.geom("mirror").id
        self._eraser_geom = m.geom("eraser").id

    def touching_mirror(self, env) -> bool:
        d = env.data
        if d.ncon == 0:
            return False
        g1, g2 = d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon]
        pair = {self._mirror_geom, self._eraser_geom}
        return any({a, b} == pair for a, b in zip(g1, g2, strict=True))

    def mark_positions(self) -> np.ndarray:
        return np.array([[FACE_X, y, z] for y, z in self.marks])

    def on_substeps(self, env) -> None:
        if self.erased.all() or not self.touching_mirror(env):
            return
        body = env.data.body("eraser")
        local = (self.mark_positions() - body.xpos) @ body.xmat.reshape(3, 3)  # marks in the eraser's frame
        inside = np.all(np.abs(local) <= np.asarray(ERASER_HALF) + MARK_RADIUS + ERASE_MARGIN, axis=1)
        newly = inside & ~self.erased
        if newly.any():
            self.erased |= newly
            for i in np.flatnonzero(newly):
                env.model.geom(f"mark_{i}").rgba[3] = 0.0  # the ink is gone from the images too

    def measure(self, env) -> dict:
        return {"erased": self.erased.tolist(), "fraction": float(self.erased.mean())}

    def success(self, env) -> bool:
        return bool(self.erased.mean() >= NEEDED)

    def plan(self, env):
        d = env.data
        yaw = body_yaw(env, "eraser")

        def grasp_point(height):
            def point():
                body = d.body("eraser")
                back = body.xmat.reshape(3, 3)[:, 0] * -GRASP_BACK
                return np.array([*(body.xpos[:2] + back[:2]), height])

            return point

        grasp_z = d.body("eraser").xpos[2]
        yield from move(env, grasp_point(grasp_z + 0.1), yaw, OPEN, tolerance=0.01)
        yield from move(env, grasp_point(grasp_z + 0.03), yaw, OPEN, tolerance=0.004, speed=0.5)
        yield from move(env, grasp_point(grasp_z), yaw, OPEN, tolerance=0.003, speed=0.4)
        yield from hold(env, CLOSED, 10)
        yield from move(env, np.array([*env.osc.goal_pos[:2], TABLE_Z + 0.12]), 0.0, CLOSED, tolerance=0.01)
        for i in np.argsort(self.marks[:, 0]):
            if self.erased[i]:
                continue
            body = d.body("eraser")
            axis = body.xmat.reshape(3, 3)[:, 0]  # the eraser's long axis, pointed at the mirror
            front = body.xpos + ERASER_HALF[0] * axis * np.sign(axis[0])
            offset = front - env.osc.pos  # the centre of its front face from the grip site
            y, z = self.marks[i]
            touch, x = np.array([FACE_X, y, z]) - offset, np.array([1.0, 0.0, 0.0])
            yield from move(env, touch - 0.04 * x, 0.0, CLOSED, tolerance=0.006, speed=0.7)
            yield from move(env, touch + 0.006 * x, 0.0, CLOSED, tolerance=0.003, speed=0.25, max_steps=25)
            yield from hold(env, CLOSED, 3)
            yield from move(env, touch - 0.03 * x, 0.0, CLOSED, tolerance=0.006, speed=0.5)

"""Clean Marker on Mirror: pick up the eraser and erase the marker drawing from the mirror (Table I: Wrist only).

The paper gives the instruction, the one camera (a wrist camera: "to minimize the use of visual inputs, we
restrict the agent to a single wrist-mounted camera and introduce a mirror as an auxiliary visual modality to
compensate for the limited viewpoint", Table I's note) and nothing else; the layout, sizes and rules below are
ours.

The mirror (30 x 20 cm, MuJoCo's planar reflection: `reflectance` on the face toward the robot) stands
upright across the far side of the table (its face at x = 0.145); the wrist camera, the only camera, looks
down and forward at it. Layout per seed (ours): the eraser (8 x 3 x 2.4 cm) at a uniform place in x in
[-0.30, -0.20], y in [-0.15, 0.15] with a yaw in [-45, 45] degrees, and six marker dots (2 cm discs) along a
random scribble on the mirror (y in [-0.1, 0.1], z 6 to 17 cm above the table).

Why the eraser is there (issue 35 item 6): at the start the wrist camera (at x = -0.167, 24 cm above the
table, pitched 42 degrees down, 75 degree field of view) sees the table directly only ahead of
x = -0.12 (the lower edge of its view), so an eraser whose centre is at x <= -0.20 (at most 4.3 cm from
its centre to a corner) lies under and behind the view: the camera sees it **only in the mirror**, where
the rays it sends to the upper half of the glass come back down to the table between the robot and the
mirror. The marks are drawn on the glass and so would hide the eraser's reflection: no mark's centre lies
within 4 cm of the point on the glass where the eraser's centre is seen at the start (`reflection_point`,
from the camera's start position `START_CAMERA`). tests/test_sim.py checks it from the renderer on 50
starts (training, validation and held-out seeds): with reflections off, the wrist image is the same pixel for
pixel with the eraser shown or hidden; with reflections on, it differs, where `reflection_point` says (5 to 13
pixels at 64 px over 600 starts, docs/sim.md). The marks
themselves are on the mirror and seen directly; once the hand moves, the eraser can come into direct view.

Erasing (simulator state, every 10 ms): while the eraser touches the mirror, every mark whose centre
lies inside the eraser's box grown by the mark's radius and 2 mm is erased (it disappears from the
images). Success: at least 80 % of the marks erased (5 of 6). The scripted expert (`plan`, ours, from
privileged state): over the eraser, down, grasp 2 cm behind its centre, lift, then press its front face
onto each mark left, lowest y first.

Caption (ours): the eraser's cell on a 3 x 3 grid over its placement area (or that the gripper holds it), how many
marks are left on the mirror, and the gripper.
"""

from __future__ import annotations

import numpy as np

from ..scene import TABLE_Z, mujoco_module
from ..task import (
    CLOSED,
    OPEN,
    Task,
    body_yaw,
    document,
    fmt,
    gripper_phrase,
    hold,
    move,
    sample_apart,
    set_free_pose,
    table_height,
    where,
)

MIRROR_X, MIRROR_HALF = 0.15, (0.1, 0.15, 0.005)  # centre x; half height (z), width (y), thickness (x)
MIRROR_Z = TABLE_Z + 0.005 + MIRROR_HALF[0]  # centre height (it stands on a 5 mm foot)
FACE_X = MIRROR_X - MIRROR_HALF[2]  # the reflective face, toward the robot
MARKS, MARK_RADIUS, ERASE_MARGIN, NEEDED = 6, 0.01, 0.002, 0.8
ERASER_HALF, GRASP_BACK = (0.04, 0.015, 0.012), 0.02  # grasped 2 cm behind its centre: the hand clears the mirror
INK, ERASER = (0.1, 0.1, 0.35, 1), (0.3, 0.6, 0.9, 1)
#: The eraser's start (its centre, x and y; yaw about the vertical): under and behind the wrist camera, where
#: the camera's direct view does not reach (its lower edge meets the table at x = -0.12) but the mirror shows.
ERASER_LOW, ERASER_HIGH, ERASER_YAW = (-0.30, -0.15), (-0.20, 0.15), np.pi / 4
#: The wrist camera's position at the start (the arm at INIT_QPOS, settled; tests/test_sim.py checks it).
START_CAMERA = (-0.1671, 0.0, 1.0416)
#: No mark's centre lies nearer than this to where the eraser's centre is seen in the mirror at the start
#: (the marks are on the glass: they would hide its reflection).
MARK_CLEARANCE = 0.04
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


def reflection_point(pos) -> np.ndarray:
    """(y, z) on the mirror's face where the wrist camera, at its start pose, sees the point `pos` reflected:
    the line from the camera to the point's mirror image (x -> 2 FACE_X - x) meets the face there."""
    camera, image = np.asarray(START_CAMERA, dtype=float), np.array(pos, dtype=float)
    image[0] = 2 * FACE_X - image[0]
    t = (FACE_X - camera[0]) / (image[0] - camera[0])
    return (camera + t * (image - camera))[1:]


def eraser_view(env, camera: str = "wrist") -> tuple[np.ndarray, np.ndarray]:
    """Where the eraser shows in `camera`'s image now, from the renderer: (direct, in_mirror), boolean masks of
    the pixels that change when the eraser is drawn rather than hidden (alpha 0), with MuJoCo's reflections off
    (the direct view) and on (what the policy gets). The env's settings are restored afterwards."""
    flags, flag = env._renderer.scene.flags, mujoco_module().mjtRndFlag.mjRND_REFLECTION
    rgba = env.model.geom_rgba[env.model.geom("eraser").id]  # a view: setting it hides the eraser
    alpha, on = float(rgba[3]), flags[flag]
    masks = []
    try:
        for reflections in (0, 1):
            flags[flag] = reflections
            images = []
            for drawn in (alpha, 0.0):
                rgba[3] = drawn
                images.append(env.render_camera(camera).astype(int))
            masks.append(np.abs(images[0] - images[1]).sum(-1) > 0)
    finally:
        rgba[3], flags[flag] = alpha, on
    return masks[0], masks[1]


def scribble(rng: np.random.Generator, avoid=None, clearance: float = 0.0) -> np.ndarray:
    """Six (y, z) points, 3 cm apart, turning by up to 60 degrees at each: a stroke of marker; with `avoid`
    ((y, z)), no point nearer to it than `clearance`."""
    for _ in range(1000):
        point = np.array([rng.uniform(-0.06, 0.06), rng.uniform(TABLE_Z + 0.09, TABLE_Z + 0.14)])
        heading, points = rng.uniform(0, 2 * np.pi), [point]
        for _ in range(MARKS - 1):
            heading += rng.uniform(-np.pi / 3, np.pi / 3)
            points.append(points[-1] + 0.03 * np.array([np.cos(heading), np.sin(heading)]))
        p = np.array(points)
        inside = np.all(np.abs(p[:, 0]) <= 0.1) and np.all((p[:, 1] >= TABLE_Z + 0.06) & (p[:, 1] <= TABLE_Z + 0.17))
        clear = avoid is None or np.all(np.linalg.norm(p - np.asarray(avoid), axis=1) >= clearance)
        if inside and clear:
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
    area = (ERASER_LOW, ERASER_HIGH)

    def xml(self) -> str:
        assets = '<material name="mirror" rgba=".25 .27 .3 1" reflectance="0.9" specular="0.3" shininess="0.9"/>'
        return document(_mirror(), _eraser(), assets=assets)

    def place(self, env, rng) -> None:
        (xy,) = sample_apart(rng, 1, ERASER_LOW, ERASER_HIGH, 0.0)
        eraser = (*xy, table_height(ERASER_HALF[2]))
        set_free_pose(env, "eraser", eraser, float(rng.uniform(-ERASER_YAW, ERASER_YAW)))
        self.eraser_in_mirror = reflection_point(eraser)  # where the wrist camera sees it at the start
        self.marks = scribble(rng, self.eraser_in_mirror, MARK_CLEARANCE)  # (y, z) on the mirror face
        m = env.model
        for i, (y, z) in enumerate(self.marks):
            # mirror frame: local x = world z (about the centre), local y = world y
            m.geom(f"mark_{i}").pos[:2] = (z - MIRROR_Z, y)
        self.erased = np.zeros(MARKS, dtype=bool)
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

    def caption(self, env) -> str:
        left = int(MARKS - self.erased.sum())
        marks = {0: "no marks are", 1: "1 mark is"}.get(left, f"{left} marks are")
        gripper = gripper_phrase(env, {"eraser": "the eraser"}, self.area)
        eraser = (
            ""
            if gripper.startswith("the gripper holds")
            else f"the eraser is {where(env.data.body('eraser').xpos, self.area)}. "
        )
        return f"{eraser}{marks} on the mirror. {gripper}"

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

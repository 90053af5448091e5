"""The scene every task shares, as one MJCF model: robosuite 1.4's Panda (its arm, mount and parallel
gripper models) on a table, lights, and the three cameras of the paper's Table I.

robosuite is used as a model library here (`robosuite.models`: the Panda's XML, meshes and gripper,
merged by robosuite's own MJCF tools); the simulation, controller and rendering are this folder's
(`env.py`, `control.py`), on MuJoCo directly, which keeps a control step at a few milliseconds.

World frame: the table top is the plane z = TABLE_Z, centred on x = y = 0; the robot stands at
x = ROBOT_X facing +x. Cameras:

  top    above the table, looking straight down (the robot at the bottom of the image)
  side   at the robot's left (+y), looking across the table just above it (heights, stacking order)
  wrist  on the hand behind the fingers, looking down and forward (it sees the fingers and what is
         in front of them; in the mirror task, the mirror and what it reflects)
"""

from __future__ import annotations

import functools
import os
import warnings
import xml.etree.ElementTree as ET

import numpy as np

TABLE_Z = 0.8  # height of the table top
TABLE_HALF = (0.4, 0.5)  # half extent of the table top in x and y
ROBOT_X = -0.56  # the robot's base (robosuite's placement for a 0.8 m table)
#: Physics time step (seconds). robosuite uses 2 ms; 4-5 ms keeps the same grasps and stacks (the experts'
#: success did not change) at 2.5x less physics time per control step (a Jenga tower has ~100 contacts).
TIMESTEP = 0.005
CAMERAS = ("top", "side", "wrist")
#: The Panda's joint angles at reset (robosuite's `Panda.init_qpos`): the gripper above the table, pointing down.
INIT_QPOS = np.array([0.0, np.pi / 16.0, 0.0, -np.pi / 2.0 - np.pi / 3.0, 0.0, np.pi - 0.2, np.pi / 4])

ROBOT_PREFIX, GRIPPER_PREFIX = "robot0_", "gripper0_"
ARM_JOINTS = tuple(f"{ROBOT_PREFIX}joint{i}" for i in range(1, 8))
ARM_ACTUATORS = tuple(f"{ROBOT_PREFIX}torq_j{i}" for i in range(1, 8))
FINGER_JOINTS = (f"{GRIPPER_PREFIX}finger_joint1", f"{GRIPPER_PREFIX}finger_joint2")
FINGER_ACTUATORS = (f"{GRIPPER_PREFIX}gripper_finger_joint1", f"{GRIPPER_PREFIX}gripper_finger_joint2")
FINGER_PADS = (f"{GRIPPER_PREFIX}finger1_pad_collision", f"{GRIPPER_PREFIX}finger2_pad_collision")
GRIP_SITE = f"{GRIPPER_PREFIX}grip_site"
HAND_BODY = f"{ROBOT_PREFIX}right_hand"


def mujoco_module():
    """MuJoCo, rendering headless through EGL unless MUJOCO_GL says otherwise. MUJOCO_GL is read when MuJoCo
    is first imported, so nothing in this folder imports MuJoCo at module level: everything calls this."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco  # only after MUJOCO_GL is set (see above)

    return mujoco


def check_headless_rendering(mujoco) -> None:
    """Raise a clear error when MuJoCo cannot render here: it picks its OpenGL backend once, at its first
    import, so a module that imported MuJoCo before MUJOCO_GL was set (Meta-World does, through
    `lerobot.envs.metaworld`) leaves it on GLFW, which needs a display this machine may not have."""
    backend = getattr(mujoco.gl_context, "GLContext", None)
    module = getattr(backend, "__module__", "")
    headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if module.startswith("mujoco.glfw") and headless:
        raise RuntimeError(
            "MuJoCo was imported before MUJOCO_GL was set, so it renders through GLFW, which needs a display "
            "and there is none. Set MUJOCO_GL=egl (or osmesa) in the environment before starting Python."
        )


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF `xyaxes` of a camera at `position` looking at `target` (image up as close to `up` as it can be)."""
    position, target, up = (np.asarray(v, dtype=float) for v in (position, target, up))
    back = position - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-6:  # looking along `up`: image up is world +x
        right = np.cross((1.0, 0.0, 0.0), back)
    right /= np.linalg.norm(right)
    image_up = np.cross(back, right)
    return " ".join(f"{v:.6f}" for v in (*right, *image_up))


#: Fixed cameras: position and the point they look at.
TOP_CAMERA, TOP_TARGET = (0.32, 0.0, TABLE_Z + 1.05), (-0.03, 0.0, TABLE_Z)
SIDE_CAMERA, SIDE_TARGET = (0.0, 0.62, TABLE_Z + 0.27), (0.0, 0.0, TABLE_Z + 0.04)


def fmt3(v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def arena_xml() -> str:
    """Floor, table, lights and the two fixed cameras (MJCF worldbody and assets of `<mujoco>`)."""
    hx, hy = TABLE_HALF
    top = look_at(TOP_CAMERA, TOP_TARGET, up=(-1.0, 0.0, 0.0))
    side = look_at(SIDE_CAMERA, SIDE_TARGET)
    return f"""<mujoco>
  <asset>
    <texture name="sky" type="skybox" builtin="flat" rgb1=".7 .72 .75" rgb2=".7 .72 .75" width="8" height="8"/>
    <material name="floor" rgba=".42 .42 .45 1"/>
    <material name="table" rgba=".6 .55 .48 1" specular="0.1"/>
  </asset>
  <default>
    <geom conaffinity="{OBJECT_CONAFFINITY}"/>
  </default>
  <visual>
    <headlight ambient=".3 .3 .3" diffuse=".35 .35 .35" specular=".05 .05 .05"/>
  </visual>
  <worldbody>
    <light name="key" pos="0.3 0.4 2.6" dir="-0.1 -0.15 -1" directional="true" diffuse=".45 .45 .45"
           specular=".1 .1 .1" castshadow="false"/>
    <light name="fill" pos="-1 -1 2.5" dir="0.3 0.3 -1" directional="true" diffuse=".15 .15 .15" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor" contype="0" conaffinity="0"/>
    <body name="table" pos="0 0 {TABLE_Z / 2}">
      <geom name="table" type="box" size="{hx} {hy} {TABLE_Z / 2}" material="table" friction="1 0.005 0.0001"/>
    </body>
    <camera name="top" mode="fixed" pos="{fmt3(TOP_CAMERA)}" xyaxes="{top}" fovy="42"/>
    <camera name="side" mode="fixed" pos="{fmt3(SIDE_CAMERA)}" xyaxes="{side}" fovy="45"/>
  </worldbody>
</mujoco>"""


#: The wrist camera, in the hand's frame (z along the fingers): behind the fingers, tilted forward.
WRIST_CAMERA = '<camera name="wrist" mode="fixed" pos="-0.065 0 0.065" xyaxes="0 1 0 0.707 0 -0.707" fovy="75"/>'


@functools.cache
def robot_xml() -> str:
    """robosuite's Panda with its mount and gripper, merged into robosuite's base world, placed at ROBOT_X."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # robosuite (and MuJoCo, through it): loaded when the scene is first composed
        from robosuite.models import MujocoWorldBase
        from robosuite.models.grippers import PandaGripper
        from robosuite.models.mounts import mount_factory
        from robosuite.models.robots import Panda

    world, robot = MujocoWorldBase(), Panda()
    robot.add_mount(mount_factory(robot.default_mount, idn=0))
    robot.add_gripper(PandaGripper(idn=0))
    robot.set_base_xpos(np.array([ROBOT_X, 0.0, 0.0]))
    world.merge(robot)
    return world.get_xml()


def compose(*parts: str) -> str:
    """One MJCF document: the robot world plus each part's `<asset>`, `<worldbody>`, `<default>`,
    `<contact>` and `<equality>` children (parts are `<mujoco>` documents), and the wrist camera."""
    root = ET.fromstring(robot_xml())
    for part in (arena_xml(), *parts):
        for section in ET.fromstring(part):
            target = root.find(section.tag)
            if target is None:
                target = ET.SubElement(root, section.tag)
            target.extend(list(section))
    root.find("option").set("timestep", str(TIMESTEP))
    hand = root.find(f".//body[@name='{HAND_BODY}']")
    hand.append(ET.fromstring(WRIST_CAMERA))
    _draw_robot_with_collision_meshes(root)
    return ET.tostring(root, encoding="unicode")


#: Collision bits: the robot's geoms have contype 2 and conaffinity 0, every other geom contype 1 and
#: conaffinity 3 (the default class below), so objects touch objects and the robot, and the robot's links
#: are never tested against each other (that testing was two thirds of a physics step).
ROBOT_CONTYPE, OBJECT_CONAFFINITY = 2, 3

#: Colours of the robot as drawn (its collision geoms): links, hand and fingers, finger pads, mount.
ROBOT_RGBA = {"robot0_": ".93 .93 .95 1", "gripper0_": ".25 .25 .27 1", "mount0_": ".2 .2 .2 1"}


def _draw_robot_with_collision_meshes(root: ET.Element) -> None:
    """Drop the robot's, gripper's and mount's visual meshes (182k triangles: about 19 frames/s in software
    GL, against about 220 without them) and draw their collision geoms instead, coloured by part."""
    for parent in root.iter():
        for geom in [g for g in parent if g.tag == "geom"]:
            name = geom.get("name", "")
            prefix = next((p for p in ROBOT_RGBA if name.startswith(p)), None)
            if prefix is None:
                continue
            if geom.get("group") == "1":
                parent.remove(geom)
            else:
                geom.set("rgba", ROBOT_RGBA[prefix])
                geom.attrib.pop("material", None)
                geom.set("contype", str(ROBOT_CONTYPE))  # touches objects, never itself
                geom.set("conaffinity", "0")
    used = {g.get("mesh") for g in root.iter("geom")} | {g.get("material") for g in root.iter("geom")}
    asset = root.find("asset")
    for element in [e for e in asset if e.tag in ("mesh", "material")]:
        if element.get("name") not in used:
            asset.remove(element)

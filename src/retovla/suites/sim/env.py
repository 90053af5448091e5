"""`SimEnv`: one task of the suite as a Gymnasium env with LeRobot's observation layout.

Observations: `pixels` = {camera: HxWx3 uint8} (LeRobot's `preprocess_observation` makes them
`observation.images.<camera>`) and `agent_pos` = the arm's proprioception only: grip site position
(3, metres, world frame), gripper yaw (1, radians) and the two finger positions (2, metres), never an
object pose (`STATE_NAMES`). Actions: 5 numbers in [-1, 1] (`control.py`). One step is 50 ms
(20 Hz): 25 physics steps of 2 ms, the controller's torques recomputed every 5 (`control.py`).

Cameras: a task renders the cameras Table I gives it (or a subset); `blank_cameras` are cameras of
other tasks that the observation carries as black frames, so that tasks with different cameras share
one dataset's features (`SimSuite`: the union of the selected tasks' cameras).

Rendering: headless MuJoCo (MUJOCO_GL defaults to egl when an env is first built; importing this
module sets nothing), fast settings: no shadows, no multisampling, the robot drawn with its collision
meshes (`scene.py`), reflections only where the task has a mirror.

Seeds: episode i of the training data starts from seed TRAIN_SEED_BASE + i, validation episodes from
VALIDATION_SEED_BASE + i, held-out test episodes from EVAL_SEED_BASE + i; the frames the VLM is pretrained on
(`retovla.vlm_pretrain`) from PRETRAIN_SEED_BASE + i and its held-out frames from PRETRAIN_HELDOUT_SEED_BASE + i;
the ranges never meet.
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .control import ACTION_DIM, ACTION_NAMES, OSC, TORQUE_HOLD
from .scene import ARM_JOINTS, CAMERAS, INIT_QPOS, TIMESTEP, check_headless_rendering, compose, mujoco_module
from .tasks import get_task

TRAIN_SEED_BASE = 0
VALIDATION_SEED_BASE = 500_000
EVAL_SEED_BASE = 1_000_000
#: The VLM's pretraining frames (`retovla.vlm_pretrain`): starts of their own, none a demonstration's, validation's
#: or test's (the test starts would reach it after a million episodes), so a pretrained VLM has seen none of the
#: starts a policy trains or is judged on; its held-out frames (the caption loss that says whether it learned to
#: see) from another range again, PRETRAIN_HELDOUT_SEED_BASE + i (i < 500,000).
PRETRAIN_SEED_BASE = 2_000_000
PRETRAIN_HELDOUT_SEED_BASE = 2_500_000
FPS = 20
SUBSTEPS = round(1.0 / FPS / TIMESTEP)  # physics steps per control step
SETTLE_STEPS = round(0.2 / TIMESTEP)  # physics steps the objects settle for after placement (0.2 s), the arm held
STATE_NAMES = ("grip_x", "grip_y", "grip_z", "grip_yaw", "finger_left", "finger_right")
STATE_DIM = len(STATE_NAMES)
#: Image sizes the renderer takes: at least 8 px, at most MuJoCo's default offscreen framebuffer height.
MIN_IMAGE_SIZE, MAX_IMAGE_SIZE = 8, 480


def check_image_size(image_size) -> int:
    if isinstance(image_size, bool) or not isinstance(image_size, int | np.integer):
        raise ValueError(f"image_size must be a whole number of pixels; got {image_size!r}.")
    if not MIN_IMAGE_SIZE <= image_size <= MAX_IMAGE_SIZE:
        raise ValueError(
            f"image_size {image_size} is outside what the renderer takes: {MIN_IMAGE_SIZE} to {MAX_IMAGE_SIZE} px "
            f"(MuJoCo's offscreen framebuffer is 640 x {MAX_IMAGE_SIZE}; images are square)."
        )
    return int(image_size)


def check_cameras(task, cameras) -> tuple[str, ...]:
    """`cameras` (None: the task's Table I cameras) checked against the task's own."""
    if cameras is None:
        return tuple(task.cameras)
    cameras = tuple(cameras)
    unknown = [c for c in cameras if c not in CAMERAS]
    lacking = [c for c in cameras if c in CAMERAS and c not in task.cameras]
    if unknown or not cameras:
        raise ValueError(f"unknown camera(s) {unknown or list(cameras)}: the suite's cameras are {', '.join(CAMERAS)}.")
    if lacking:
        raise ValueError(
            f"the task {task.name!r} ({task.title}) has no {', '.join(lacking)} camera: its cameras are "
            f"{', '.join(task.cameras)} (the paper's Table I)."
        )
    if len(set(cameras)) != len(cameras):
        raise ValueError(f"cameras are named twice in {cameras}.")
    return cameras


def _mujoco():
    return mujoco_module()


_MODELS: dict[str, object] = {}


def task_model(task):
    """The compiled MjModel of a task (compiled once per process; each env gets its own copy)."""
    mujoco = _mujoco()
    if task.name not in _MODELS:
        model = mujoco.MjModel.from_xml_string(compose(task.xml()))
        model.vis.quality.shadowsize = 0  # fast rendering: no shadow maps, no multisampling
        model.vis.quality.offsamples = 0
        _MODELS[task.name] = model
    return _MODELS[task.name].__copy__()


class SimEnv(gym.Env):
    """One task of the suite (see the module docstring)."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        task: str,
        image_size: int = 64,
        cameras: tuple[str, ...] | None = None,
        blank_cameras: tuple[str, ...] = (),
        episode_length: int | None = None,
    ):
        super().__init__()
        self.spec_task = get_task(task)
        self.task = self.spec_task.name
        self.task_description = self.spec_task.instruction
        self.image_size = check_image_size(image_size)
        self.cameras = check_cameras(self.spec_task, cameras)
        blank = tuple(c for c in blank_cameras if c not in self.cameras)
        unknown = [c for c in blank if c not in CAMERAS]
        if unknown:
            raise ValueError(f"unknown camera(s) {unknown}: the suite's cameras are {', '.join(CAMERAS)}.")
        self.blank_cameras = blank
        self.observed_cameras = tuple(c for c in CAMERAS if c in self.cameras or c in blank)
        self._max_episode_steps = int(episode_length or self.spec_task.episode_length)
        if self._max_episode_steps < 1:
            raise ValueError(f"episode_length must be >= 1; got {self._max_episode_steps}.")
        self.render_mode = "rgb_array"
        image = spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Dict({c: image for c in self.observed_cameras}),
                "agent_pos": spaces.Box(-10.0, 10.0, (STATE_DIM,), np.float64),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.model = None  # built on first reset (MuJoCo and the renderer are loaded then)
        self.steps, self.seed_used, self._plan, self._last_success = 0, None, None, False

    # -- building -------------------------------------------------------------------------------
    def _build(self) -> None:
        mujoco = _mujoco()
        check_headless_rendering(mujoco)
        model = task_model(self.spec_task)
        try:
            self._renderer = mujoco.Renderer(model, self.image_size, self.image_size)
        except ValueError as err:  # the framebuffer refuses the size
            raise ValueError(f"the renderer refuses image_size {self.image_size}: {err}") from None
        self.model = model  # set once rendering works: a failed build is retried by the next reset
        self.data = mujoco.MjData(self.model)
        self._default_body_pos = self.model.body_pos.copy()
        self._default_body_quat = self.model.body_quat.copy()
        self._default_geom_rgba = self.model.geom_rgba.copy()
        self._arm_qpos = np.array([self.model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self._init_qpos = INIT_QPOS
        self.osc = OSC(self.model, self.data, INIT_QPOS)
        self._scene_option = mujoco.MjvOption()
        self._scene_option.sitegroup[:] = 0  # robosuite's marker sites stay invisible
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(self.spec_task.reflections)
        self._blank = np.zeros((self.image_size, self.image_size, 3), np.uint8)
        names = [self.model.body(int(b)).name for b in self.model.geom_bodyid]
        self._robot_geoms = np.array([n.startswith(("robot0_", "gripper0_", "mount0_")) for n in names])

    # -- gym API ------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self.model is None:
            self._build()
        mujoco = _mujoco()
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        m.body_pos[:] = self._default_body_pos
        m.body_quat[:] = self._default_body_quat
        m.geom_rgba[:] = self._default_geom_rgba
        d.qpos[self._arm_qpos] = self._init_qpos
        self.seed_used = seed
        rng = np.random.default_rng(seed)
        self.spec_task.place(self, rng)
        mujoco.mj_forward(m, d)
        self.osc.reset_goal()
        self.osc.set_action(np.array([0.0, 0.0, 0.0, 0.0, -1.0]))
        self._physics(SETTLE_STEPS, hooks=False)
        self.osc.reset_goal()
        self.spec_task.after_settle(self)
        self.steps, self._plan, self._last_success = 0, None, False
        return self._observation(), {"is_success": False}

    def step(self, action):
        success = self.advance(action)
        truncated = self.steps >= self._max_episode_steps
        return self._observation(), float(success), success, truncated, {"is_success": success}

    def advance(self, action) -> bool:
        """One control step without rendering an observation (`step` is this and the observation); returns
        whether the task has succeeded."""
        if self.model is None:
            raise RuntimeError("call reset() before step().")
        self.osc.set_action(np.asarray(action, dtype=np.float64))
        self._physics(SUBSTEPS)
        self.steps += 1
        self._last_success = bool(self.spec_task.success(self))
        return self._last_success

    def _physics(self, count: int, hooks: bool = True) -> None:
        """`count` physics steps: torques every TORQUE_HOLD steps, then the task's `on_substeps`."""
        mujoco = _mujoco()
        m, d, osc = self.model, self.data, self.osc
        for _ in range(count // TORQUE_HOLD):
            osc.apply()
            mujoco.mj_step(m, d, TORQUE_HOLD)
            if hooks:
                self.spec_task.on_substeps(self)

    def state(self) -> np.ndarray:
        """The arm's proprioception (`STATE_NAMES`)."""
        return np.concatenate([self.osc.pos, [self.osc.yaw], self.osc.fingers()])

    def render_camera(self, camera: str) -> np.ndarray:
        self._renderer.update_scene(self.data, camera=camera, scene_option=self._scene_option)
        return self._renderer.render()

    def _observation(self) -> dict:
        pixels = {c: self.render_camera(c) if c in self.cameras else self._blank for c in self.observed_cameras}
        return {"pixels": pixels, "agent_pos": self.state()}

    def render(self) -> np.ndarray:
        if self.model is None:
            self.reset()
        return self.render_camera(self.cameras[0])

    def close(self) -> None:
        renderer = getattr(self, "_renderer", None)
        if renderer is not None:
            renderer.close()
            self._renderer = None

    # -- the scripted expert and the predicate ---------------------------------------------------
    def expert_action(self) -> np.ndarray:
        """The scripted expert's next action (it reads object poses: privileged, never an observation)."""
        if self._plan is None:
            self._plan = self.spec_task.plan(self)
        action = next(self._plan, None)
        if action is None:  # the plan is done: stay, gripper as it is
            action = np.array([0.0, 0.0, 0.0, 0.0, self.osc.grip])
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def touching_robot(self, body: str) -> bool:
        """Whether any geom of `body` is in contact with a geom of the robot (arm, gripper or mount)."""
        d, target = self.data, self.model.body(body).id
        if d.ncon == 0:
            return False
        geom1, geom2 = d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon]
        bodies = self.model.geom_bodyid
        robot = self._robot_geoms
        return bool(np.any(((bodies[geom1] == target) & robot[geom2]) | ((bodies[geom2] == target) & robot[geom1])))

    def gripper_object_distance(self) -> float:
        """min over the task's `objects` of ||p_grip - p_object|| (m): grip site to body centre, privileged state."""
        grip = self.osc.pos
        return float(min(np.linalg.norm(self.data.body(name).xpos - grip) for name in self.spec_task.objects))

    def measure(self) -> dict:
        """What the task's success predicate decided on at this state."""
        return self.spec_task.measure(self)

    def forward(self) -> None:
        """Recompute derived state after setting qpos directly (tests)."""
        _mujoco().mj_forward(self.model, self.data)


def settings(task: str, groups: dict[str, dict[int, dict]], fps: int = FPS) -> dict:
    """LeRobot sim settings of `groups`, {group: {task id: `SimEnv` arguments}}, under the name `task` (the
    `retovla_sim` integration, `lerobot_env.py`, makes their envs)."""
    names = {"state_names": STATE_NAMES, "action_names": ACTION_NAMES, "robot_type": "panda"}
    return {
        "type": "retovla_sim",
        "task": task,
        "fps": fps,
        "control_mode": "delta",
        "kwargs": {"envs": groups},
    } | names

"""The offline spatial benchmark on Meta-World v3: suite, seeds, cameras, fast rendering, scripted experts.

Built on LeRobot's own Meta-World env (`lerobot.sim.integrations.metaworld.MetaworldEnv`): `FastMetaworldEnv`
subclasses it to render at a chosen resolution, from one or two cameras, with shadows and
multisampling off, and to expose the scripted expert. Observations keep LeRobot's layout
(`pixels` -> `observation.image` for one camera or `observation.images.<camera>` for two, and
`agent_pos` -> `observation.state`), so datasets recorded here and LeRobot's evaluation agree.

Seeds: training episode i of a task starts from seed `TRAIN_SEED_BASE + i`, evaluation episode i from
`EVAL_SEED_BASE + i`; the two ranges never meet (at most `EVAL_SEED_BASE` training episodes per task).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

TRAIN_SEED_BASE = 0
VALIDATION_SEED_BASE = 500_000  # choosing a checkpoint: never a training or test seed
EVAL_SEED_BASE = 1_000_000

#: Cameras whose image LeRobot flips (corner2 renders upside down) and the flip that rights it.
FLIPS: dict[str, tuple[int, ...]] = {"corner2": (0, 1)}
CAMERAS = ("corner2", "topview")

#: Evaluation conditions away from the training distribution (`EvalRun.shift`; the demonstrations never use one).
SHIFTS: dict[str, str] = {
    "placement": "object placements outside the training range: Meta-World's reset box (the positions of the "
    "task's objects and goal) widened 1.5x about its centre, draws inside the training box rejected",
    "camera": "every camera orbited 5 degrees about the vertical through the table's centre (0, 0.6, 0)",
}
PLACEMENT_WIDENING = 1.5
CAMERA_ORBIT_DEG = 5.0
ORBIT_PIVOT = (0.0, 0.6, 0.0)

#: Named task suites (frames and what decides success in each task: docs/benchmark.md).
#: "spatial": object placement varies per episode and the object that decides success is plainly
#: visible in corner2 and topview at 64 px. "spatial-96" adds tasks whose goal is a marker of 1 px at
#: 64 px and 2-3 px at 96 px (push, pick-place, reach): use them at 96 px or more.
SUITES: dict[str, tuple[str, ...]] = {
    "spatial": ("button-press-topdown-v3", "drawer-close-v3", "drawer-open-v3", "door-open-v3"),
    "spatial-96": (
        "button-press-topdown-v3",
        "drawer-close-v3",
        "drawer-open-v3",
        "door-open-v3",
        "push-v3",
        "pick-place-v3",
        "reach-v3",
    ),
    "spatial-mini": ("button-press-topdown-v3", "drawer-close-v3"),
    # the difficulty map's candidates (docs/benchmark.md, "The difficulty map"): placements randomised, seen
    # only in the image, and each task needs the hand at a small object or slot
    "precision-map": (
        "pick-place-v3",
        "peg-insert-side-v3",
        "shelf-place-v3",
        "assembly-v3",
        "pick-out-of-hole-v3",
        "bin-picking-v3",
        "stick-pull-v3",
        "hammer-v3",
        "push-v3",
        "sweep-into-v3",
    ),
    # the four the map found SmolVLA furthest off the floor on (15-30% at 20 demos, 10,000 steps, 64 px)
    "precision": ("pick-out-of-hole-v3", "stick-pull-v3", "bin-picking-v3", "peg-insert-side-v3"),
}


def suite_tasks(name_or_tasks: str) -> tuple[str, ...]:
    """A suite name, or a comma-separated list of Meta-World v3 task names."""
    descriptions = _lerobot_metaworld().TASK_DESCRIPTIONS
    if name_or_tasks in SUITES:
        return SUITES[name_or_tasks]
    tasks = tuple(t.strip() for t in name_or_tasks.split(",") if t.strip())
    unknown = [t for t in tasks if t not in descriptions]
    if not tasks or unknown:
        raise ValueError(
            f"Unknown Meta-World task(s) {unknown or [name_or_tasks]}: give a suite ({', '.join(SUITES)}) "
            "or v3 task names such as push-v3 (see lerobot/sim/integrations/metaworld_config.json)."
        )
    return tasks


def camera_keys(cameras: tuple[str, ...]) -> list[str]:
    """Dataset/policy keys of the cameras, as LeRobot's `preprocess_observation` names them."""
    if len(cameras) == 1:
        return ["observation.image"]
    return [f"observation.images.{cam}" for cam in cameras]


@dataclass
class EnvSettings:
    """How the benchmark renders and runs (recorded in datasets and evaluation results)."""

    cameras: tuple[str, ...] = ("corner2",)
    image_size: int = 64
    episode_length: int = 200
    fast_render: bool = True  # shadows and multisampling off (about 6x faster, same scene)
    shift: str | None = None  # one of SHIFTS: an evaluation away from the training distribution

    def __post_init__(self):
        if self.shift is not None and self.shift not in SHIFTS:
            raise ValueError(f"Unknown Meta-World shift {self.shift!r}; choose one of {', '.join(SHIFTS)}.")


@functools.cache
def fast_env_class() -> type:
    """`FastMetaworldEnv`: LeRobot's `MetaworldEnv` with `_FastRendering` mixed in. Made on first use, after
    MUJOCO_GL defaults to headless EGL (it must be set before MuJoCo is first imported; importing this
    module sets nothing)."""
    return type("FastMetaworldEnv", (_FastRendering, _lerobot_metaworld().MetaworldEnv), {})


def _lerobot_metaworld():
    """LeRobot's Meta-World module; MuJoCo renders headless through EGL unless MUJOCO_GL says otherwise."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import lerobot.sim.integrations.metaworld  # Meta-World, MuJoCo: only after MUJOCO_GL is set

    return lerobot.sim.integrations.metaworld


class _FastRendering:
    """LeRobot's `MetaworldEnv` at a chosen size, from one or two cameras, rendering fast."""

    def __init__(
        self,
        task: str,
        cameras: tuple[str, ...] = ("corner2",),
        image_size: int = 64,
        episode_length: int = 200,
        fast_render: bool = True,
        shift: str | None = None,
    ):
        EnvSettings(shift=shift)  # an unknown shift fails here
        unknown = [c for c in cameras if c not in CAMERAS]
        if not 1 <= len(cameras) <= 2 or unknown:
            raise ValueError(f"cameras must be one or two of {CAMERAS}; got {cameras}.")
        super().__init__(
            task=task,
            camera_name=cameras[0],
            obs_type="pixels_agent_pos",
            observation_width=image_size,
            observation_height=image_size,
        )
        self.cameras = tuple(cameras)
        self.image_size = image_size
        self.fast_render = fast_render
        self.shift = shift
        self._max_episode_steps = episode_length
        self.last_raw_obs: np.ndarray | None = None
        image = spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        pixels = image if len(cameras) == 1 else spaces.Dict({c: image for c in cameras})
        self.observation_space = spaces.Dict(
            {"pixels": pixels, "agent_pos": spaces.Box(-1000.0, 1000.0, (4,), np.float64)}
        )

    def _ensure_env(self) -> None:
        if self._env is not None:
            return
        super()._ensure_env()
        renderer = self._env.mujoco_renderer
        renderer.width = renderer.height = self.image_size
        if self.fast_render:
            self._env.model.vis.quality.shadowsize = 0
            self._env.model.vis.quality.offsamples = 0
        import mujoco  # MuJoCo: loaded with the simulator, after MUJOCO_GL is set

        self._camera_ids = {c: mujoco.mj_name2id(self._env.model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in self.cameras}
        if self.shift == "placement":
            self._env._get_state_rand_vec = functools.partial(placements_outside, self._env, PLACEMENT_WIDENING)
        elif self.shift == "camera":
            for camera_id in self._camera_ids.values():
                orbit_camera(self._env.model, camera_id, CAMERA_ORBIT_DEG, ORBIT_PIVOT)

    def _render_camera(self, camera: str) -> np.ndarray:
        self._env.mujoco_renderer.camera_id = self._camera_ids[camera]
        image = self._env.mujoco_renderer.render("rgb_array")
        if camera in FLIPS:
            image = np.flip(image, FLIPS[camera])
        return np.ascontiguousarray(image)

    def render(self) -> np.ndarray:
        self._ensure_env()
        return self._render_camera(self.cameras[0])

    def _format_raw_obs(self, raw_obs: np.ndarray) -> dict:
        self.last_raw_obs = raw_obs
        images = {c: self._render_camera(c) for c in self.cameras}
        pixels = images[self.cameras[0]] if len(self.cameras) == 1 else images
        return {"pixels": pixels, "agent_pos": np.asarray(raw_obs[:4], dtype=np.float64)}

    def gripper_object_distance(self) -> float:
        """||tcp_center - p_obj|| (m): the gripper's centre between its fingers to the task's first object
        (`_get_pos_objects()[:3]`: the button, drawer or door handle, the puck), as Meta-World's own rewards
        compute `tcp_to_obj` (privileged state, for analysis only)."""
        self._ensure_env()
        env = self._env
        return float(np.linalg.norm(env._get_pos_objects()[:3] - env.tcp_center))

    def expert_action(self) -> np.ndarray:
        """The scripted expert's action (4,) for the current state (it reads object positions)."""
        return np.clip(self.expert_policy.get_action(self.last_raw_obs), -1.0, 1.0).astype(np.float32)


def placements_outside(env, widening: float) -> np.ndarray:
    """Meta-World's reset vector (`_get_state_rand_vec`: the object's position, then the goal's or a second
    object's, as the task defines it) drawn with the env's seeded RNG from its reset box widened `widening`
    times about the centre, redrawn until some coordinate lies outside the training box."""
    space = env._random_reset_space
    centre, half = (space.high + space.low) / 2, (space.high - space.low) / 2
    if not (half > 0).any():
        raise ValueError(f"{type(env).__name__} places everything at fixed positions: it has no placement shift.")
    while True:
        vec = env.np_random.uniform(centre - widening * half, centre + widening * half)
        if ((vec < space.low) | (vec > space.high)).any():
            env._last_rand_vec = vec
            return vec


def orbit_camera(model, camera_id: int, degrees: float, pivot: tuple[float, float, float]) -> None:
    """Turn a fixed camera about the vertical axis through `pivot`: its position and its orientation (x' = R x)."""
    import mujoco  # MuJoCo: loaded with the simulator, after MUJOCO_GL is set

    half = np.deg2rad(degrees) / 2
    turn = np.array([np.cos(half), 0.0, 0.0, np.sin(half)])  # the rotation about z, as MuJoCo's (w, x, y, z)
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, turn)
    centre = np.asarray(pivot)
    model.cam_pos[camera_id] = rotation.reshape(3, 3) @ (model.cam_pos[camera_id] - centre) + centre
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, turn, model.cam_quat[camera_id].copy())
    model.cam_quat[camera_id] = quat


def make_env(task: str, settings: EnvSettings):
    """A `FastMetaworldEnv` of `task` rendering as `settings` say."""
    return fast_env_class()(
        task,
        cameras=tuple(settings.cameras),
        image_size=settings.image_size,
        episode_length=settings.episode_length,
        fast_render=settings.fast_render,
        shift=settings.shift,
    )

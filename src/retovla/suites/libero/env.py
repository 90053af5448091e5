"""LIBERO on LeRobot's own env (`lerobot.sim.integrations.libero.LiberoEnv`), offline, with optional fast rendering.

Protocol (the paper's benchmark, made explicit):
- Suites: libero_spatial, libero_object, libero_goal, libero_10 (10 tasks each).
- Evaluation: LIBERO's 50 fixed init states per task (`init_states=True`, episode i starts from init
  state i), the same for every policy; episodes are cut at LeRobot's per-suite limit
  (`TASK_SUITE_MAX_STEPS`: 280 Spatial/Object, 300 Goal, 520 LIBERO-10).
- Training demos recorded here never use those init states: they start from LIBERO's own random
  placement (`init_states=False`, `env.reset(seed=TRAIN_SEED_BASE + i)`), so the benchmark's init
  states stay held out.
- Images: LIBERO renders them rotated 180 degrees; LeRobot's LIBERO integration rights them at
  evaluation (`canonical_observation`, which also builds the 8-D state), and the recorder rights them
  before writing, as in LeRobot's LIBERO datasets.

`fast_render` (off by default, so hub-trained checkpoints see LIBERO's standard images) turns off
multisampling and reflections: about 2.4x faster on this CPU (0.19 -> 0.08 s per step with two
128 px cameras), slightly different images. Training and evaluation must use the same setting.
"""

from __future__ import annotations

import functools

from .setup import configure

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
TRAIN_SEED_BASE = 0
CAMERAS = ("agentview_image", "robot0_eye_in_hand_image")
#: keys LeRobot's LIBERO datasets use for the two cameras (LeRobot's default camera_name_mapping)
CAMERA_KEYS = {"agentview_image": "observation.images.image", "robot0_eye_in_hand_image": "observation.images.image2"}


def check_suite(name: str) -> str:
    if name not in SUITES:
        raise ValueError(f"Unknown LIBERO suite {name!r}: choose one of {', '.join(SUITES)}.")
    return name


def _lerobot_libero():
    """LeRobot's LIBERO module, imported after `configure()` (offline assets, this install's config.yaml):
    hf-libero reads its config when first imported, so nothing here imports it at module level."""
    configure()
    import lerobot.sim.integrations.libero  # hf-libero, robosuite: only after configure()

    return lerobot.sim.integrations.libero


def task_suite(name: str):
    """hf-libero's task suite object (10 tasks with `.language`, `.name`, `.bddl_file`)."""
    return _lerobot_libero()._get_suite(check_suite(name))


def task_languages(suite: str) -> list[str]:
    s = task_suite(suite)
    return [s.get_task(i).language for i in range(len(s.tasks))]


def task_goals(suite: str) -> list[list[list[str]]]:
    """Each task's BDDL goal predicates (`[["on", "akita_black_bowl_1", "plate_1"]]`), read by LIBERO's own
    parser from the task's BDDL file: no simulator is built."""
    _lerobot_libero()  # configure() first, then LIBERO's modules (its parser lives in libero.libero.envs)
    from libero.libero.envs.bddl_utils import robosuite_parse_problem  # hf-libero: only after configure()

    s = task_suite(suite)
    return [robosuite_parse_problem(s.get_task_bddl_file_path(i))["goal_state"] for i in range(len(s.tasks))]


def max_steps(suite: str) -> int:
    return _lerobot_libero().TASK_SUITE_MAX_STEPS[check_suite(suite)]


@functools.cache
def fast_env_class() -> type:
    """`FastLiberoEnv`, LeRobot's `LiberoEnv` subclassed once it can be imported (see `_lerobot_libero`)."""
    return type("FastLiberoEnv", (_FastRendering, _lerobot_libero().LiberoEnv), {})


class _FastRendering:
    """LeRobot's `LiberoEnv`, optionally rendering without multisampling and reflections.

    Reset rebuilds robosuite's model and renderer, so the settings are applied again after every reset.
    Each step first makes the env's own GL context current, so several envs in one process render correctly.
    """

    def __init__(self, *args, fast_render: bool = False, init_state_from_seed: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.fast_render = fast_render
        #: with fixed init states, `reset(seed=s)` starts from init state s (the toolkit's batches), instead of
        #: LeRobot's episode index and stride (`lerobot-eval`: states 0, 1, 2, ... whatever the seeds)
        self.init_state_from_seed = init_state_from_seed
        self.used_init_states: list[int] = []  # the init state of every reset, in order

    def _note_init_state(self) -> None:
        if self.init_states and self._init_states is not None:  # LeRobot has advanced init_state_id by its stride
            self.used_init_states.append((self.init_state_id - self._reset_stride) % len(self._init_states))

    def _make_current(self) -> None:
        """Make this env's GL context current: robosuite renders into whichever context is current, so
        with several envs in one process (a SyncVectorEnv) each would otherwise render into the last one made."""
        context = None if self._env is None else self._env.sim._render_context_offscreen
        if context is not None:
            context.gl_ctx.make_current()

    def step(self, action):
        self._make_current()
        return super().step(action)

    def render(self):
        """LeRobot's frame of the first camera (its videos), read from this env's own context."""
        self._make_current()
        return super().render()

    def reset(self, seed=None, **kwargs):
        if self.init_state_from_seed and seed is not None:
            self.init_state_id = int(seed)
        self._make_current()
        observation, info = super().reset(seed=seed, **kwargs)
        self._note_init_state()
        if self.fast_render:
            self._apply_fast_render()
            observation = self._format_raw_obs(self._env.env._get_observations(force_update=True))
        return observation, info

    def _apply_fast_render(self) -> None:
        import mujoco  # MuJoCo: loaded with the simulator

        sim = self._env.sim
        context = sim._render_context_offscreen
        if context is None:
            return
        if sim.model.vis.quality.offsamples != 0:
            sim.model.vis.quality.offsamples = 0
            context.gl_ctx.make_current()
            context.con.free()
            context._set_mujoco_context_and_buffers()
        context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    @property
    def problem(self):
        """LIBERO's problem env (robosuite env with `sim`, `objects_dict`, `parsed_problem`, `check_success`)."""
        self._ensure_env()
        return self._env.env


def make_env(
    suite: str,
    task_id: int,
    image_size: int = 256,
    init_states: bool = True,
    episode_index: int = 0,
    fast_render: bool = False,
    episode_length: int | None = None,
    n_envs: int = 1,
):
    """One LIBERO task env with LeRobot's observation layout (two cameras, `pixels_agent_pos`).

    With `init_states`, its first reset takes init state `episode_index` and every later reset the one
    `n_envs` further on (LeRobot's stride), so `n_envs` envs of a vector env with episode indices
    0..n_envs-1 cover the init states 0, 1, 2, ... once each."""
    return fast_env_class()(
        task_suite(suite),
        task_id,
        suite,
        obs_type="pixels_agent_pos",
        observation_height=image_size,
        observation_width=image_size,
        init_states=init_states,
        episode_index=episode_index,
        episode_length=episode_length,
        n_envs=n_envs,
        fast_render=fast_render,
    )

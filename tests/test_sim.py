"""The paper's simulation tasks (`--suite sim`, issue 15): builds, deterministic resets, predicates that reject
wrong outcomes (set in the simulator directly), the experts through the evaluation harness, the dataset, a
tiny policy through the suite, and one clear error for each bad input. CPU, offline, tiny images."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset

from conftest import policy_fields
from retovla.suites import DataBudget, EvalRun, get_suite
from retovla.suites.sim.env import EVAL_SEED_BASE, STATE_DIM, SimEnv
from retovla.suites.sim.scene import TABLE_Z
from retovla.suites.sim.task import set_free_pose
from retovla.suites.sim.tasks import TASKS

SIZE = 16


@pytest.fixture(scope="module")
def envs():
    made = {task: SimEnv(task, image_size=SIZE) for task in TASKS}
    yield made
    for env in made.values():
        env.close()


def settled(env, seed: int = 3):
    env.reset(seed=seed)
    return env.spec_task


def place(env, name, pos, yaw=0.0, quat=None):
    set_free_pose(env, name, pos, yaw)
    if quat is not None:
        q = env.model.joint(name).qposadr[0]
        env.data.qpos[q + 3 : q + 7] = quat
    env.forward()


def tilted(angle: float) -> np.ndarray:
    """A quaternion tilting a body by `angle` about the world x axis."""
    return np.array([np.cos(angle / 2), np.sin(angle / 2), 0.0, 0.0])


# -- building and resetting ------------------------------------------------------------------------


def test_every_task_builds_and_resets_deterministically(envs):
    for task, env in envs.items():
        first, _ = env.reset(seed=7)
        qpos = env.data.qpos.copy()
        again, _ = env.reset(seed=7)
        assert np.array_equal(qpos, env.data.qpos), task
        assert np.array_equal(first["agent_pos"], again["agent_pos"]), task
        for cam in env.cameras:
            assert first["pixels"][cam].shape == (SIZE, SIZE, 3) and first["pixels"][cam].dtype == np.uint8
            assert np.array_equal(first["pixels"][cam], again["pixels"][cam]), (task, cam)
        env.reset(seed=8)
        assert not np.allclose(qpos, env.data.qpos), task  # another seed, another layout
        assert first["agent_pos"].shape == (STATE_DIM,)
        assert env.task_description == env.spec_task.instruction


def test_mujoco_imported_before_mujoco_gl_is_one_clear_error_and_the_env_stays_retryable():
    """MuJoCo fixes its OpenGL backend at its first import: imported with MUJOCO_GL unset (as
    `lerobot.envs.metaworld` does) and no display, it is on GLFW and cannot render. Each reset says so."""
    code = (
        "import mujoco\n"  # first import, MUJOCO_GL unset: GLFW
        "from retovla.suites.sim.env import SimEnv\n"
        "env = SimEnv('pick_place', image_size=16)\n"
        "for _ in range(2):\n"
        "    try:\n"
        "        env.reset(seed=0)\n"
        "    except RuntimeError as err:\n"
        "        print('ERR', err)\n"
    )
    drop = {"MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM"}
    env = {k: v for k, v in os.environ.items() if k not in drop}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    lines = [line for line in out.stdout.splitlines() if line.startswith("ERR")]
    assert len(lines) == 2, out.stdout + out.stderr
    assert all("imported before MUJOCO_GL was set" in line and "MUJOCO_GL=egl" in line for line in lines)


def test_instructions_and_cameras_are_table_one():
    expected = {
        "pick_place": ("Pick up the red cube and place it on the pallet", ("top", "side")),
        "stack_by_size": (
            "Pick up the red cubes and stack them on the fixed blue platform in order from largest to smallest...",
            ("top", "side"),
        ),
        "jenga": (
            "Pull out the protruding blue Jenga block from the tower carefully, and place it on top of the stack",
            ("top", "wrist"),
        ),
        "domino_line": (
            "Pick up the red, orange, yellow, and green blocks in that order, and place them upright in a "
            "straight line...",
            ("top", "wrist"),
        ),
        "mirror": ("Pick up the eraser using mirror reflection, erase drawing from mirror", ("wrist",)),
    }
    from retovla.suites.sim.tasks import get_task

    for task, (instruction, cameras) in expected.items():
        spec = get_task(task)
        assert (spec.instruction, spec.cameras) == (instruction, cameras), task


def test_state_is_the_arms_proprioception_and_missing_cameras_are_black(envs):
    """The state does not move when only the objects do; a task's missing cameras of the union are black."""
    env = envs["pick_place"]
    a, _ = env.reset(seed=1)
    b, _ = env.reset(seed=2)
    assert np.allclose(a["agent_pos"], b["agent_pos"], atol=1e-9)
    assert not np.array_equal(a["pixels"]["top"], b["pixels"]["top"])
    suite = get_suite("sim")
    assert suite.cameras == ("top", "side", "wrist")
    mirror = SimEnv(**suite.env_kwargs("mirror", SIZE))
    try:
        obs, _ = mirror.reset(seed=0)
        assert list(obs["pixels"]) == ["top", "side", "wrist"]
        assert not obs["pixels"]["top"].any() and not obs["pixels"]["side"].any() and obs["pixels"]["wrist"].any()
    finally:
        mirror.close()


# -- success predicates reject wrong outcomes --------------------------------------------------------


def test_pick_place_predicate(envs):
    from retovla.suites.sim.tasks.pick_place import CUBE_HALF, PALLET_TOP

    env = envs["pick_place"]
    task = settled(env)
    on = (*task.pallet_xy, TABLE_Z + PALLET_TOP + CUBE_HALF)
    place(env, "cube", on, task.pallet_yaw)
    assert task.success(env)
    place(env, "cube", (task.pallet_xy[0], task.pallet_xy[1] + 0.1, TABLE_Z + CUBE_HALF))  # beside the pallet
    assert not task.success(env)
    place(env, "cube", (*on[:2], on[2] + 0.03))  # above it, not on it
    assert not task.success(env)
    place(env, "cube", on, quat=tilted(np.radians(30)))  # on an edge
    assert not task.success(env)


def test_stack_predicate_rejects_the_wrong_order_and_a_toppled_tower(envs):
    from retovla.suites.sim.tasks.stack_by_size import CUBES, PLATFORM_TOP

    env = envs["stack_by_size"]
    task = settled(env)
    xy = task.platform_xy

    def stack(order):
        z = TABLE_Z + PLATFORM_TOP
        for name in order:
            half = dict(CUBES)[name]
            place(env, name, (*xy, z + half))
            z += 2 * half

    stack(["cube_large", "cube_medium", "cube_small"])
    assert task.success(env)
    stack(["cube_medium", "cube_large", "cube_small"])  # wrong order
    assert not task.success(env)
    stack(["cube_small", "cube_medium", "cube_large"])  # upside down
    assert not task.success(env)
    for i, (name, half) in enumerate(CUBES):  # toppled: all three on the table by the platform
        place(env, name, (xy[0] + 0.08, xy[1] - 0.08 + 0.07 * i, TABLE_Z + half), quat=tilted(np.pi / 2))
    assert not task.success(env)
    stack(["cube_large", "cube_medium", "cube_small"])
    place(env, "cube_small", env.data.body("cube_small").xpos.copy(), quat=tilted(np.radians(25)))
    assert not task.success(env)  # the top cube leaning


def test_jenga_predicate_rejects_a_fallen_tower(envs):
    from retovla.suites.sim.tasks.jenga import BLOCK_HALF, BLUE_HALF, LAYERS

    env = envs["jenga"]
    task = settled(env)
    top = TABLE_Z + LAYERS * 2 * BLOCK_HALF[2]
    on_top = (*task.to_world((0.0, 0.0)), top + BLUE_HALF[2] + 2e-4)
    place(env, "blue_block", on_top, task.yaw)
    assert task.success(env), task.measure(env)
    place(env, "blue_block", (*task.to_world((-0.2, 0.0)), TABLE_Z + BLUE_HALF[2]), task.yaw)  # on the table
    assert not task.success(env)
    place(env, "blue_block", on_top, task.yaw)
    block = task.layers[1][0]
    start = task.start[block]
    place(env, block, start, task.yaw + np.pi / 2, quat=tilted(np.pi / 2))  # fallen over
    assert not task.success(env)
    place(env, block, start + np.array([0.03, 0.0, 0.0]), task.yaw + np.pi / 2)  # dragged 3 cm
    assert not task.success(env)
    place(env, block, start, task.yaw + np.pi / 2)
    assert task.success(env)


def test_domino_predicate_checks_upright_line_spacing_and_order(envs):
    from retovla.suites.sim.tasks.domino_line import DOMINOES, HALF, LINE_X, LINE_Y

    env = envs["domino_line"]

    def build(order=DOMINOES, lifted=DOMINOES, ys=LINE_Y, xs=(LINE_X,) * 4, lying=None):
        task = settled(env)
        for name in lifted:  # lift each off the table, in this order, as the physics hooks see it
            place(env, name, env.data.body(name).xpos + np.array([0.0, 0.0, 0.05]))
            task.on_substeps(env)
        for name, x, y in zip(order, xs, ys, strict=True):
            if name == lying:
                place(env, name, (x, y, TABLE_Z + HALF[0]), np.pi / 2, quat=[0.5, 0.5, 0.5, 0.5])
            else:
                place(env, name, (x, y, TABLE_Z + HALF[2]), np.pi / 2)
        return task

    assert build().success(env), env.measure()
    assert build(order=tuple(reversed(DOMINOES))).success(env)  # read from the other end
    swapped = (DOMINOES[0], DOMINOES[2], DOMINOES[1], DOMINOES[3])
    assert not build(order=swapped).success(env)  # out of order along the line
    assert not build(lifted=swapped).success(env)  # picked out of order
    assert not build(lifted=DOMINOES[:3]).success(env)  # green never picked up
    assert not build(lying=DOMINOES[2]).success(env)  # lying down
    assert not build(xs=(LINE_X, LINE_X, LINE_X + 0.03, LINE_X)).success(env)  # off the line
    assert not build(ys=(-0.15, -0.03, 0.03, 0.09)).success(env)  # a gap of 12 cm


def test_mirror_marks_are_erased_on_contact_and_marks_left_fail(envs):
    from retovla.suites.sim.tasks.mirror import ERASER_HALF, FACE_X, MARKS

    env = envs["mirror"]
    task = settled(env)
    assert not task.success(env) and not task.erased.any()
    q = env.model.joint("eraser").qposadr[0]
    before, start = env.render_camera("wrist"), env.data.qpos[q : q + 7].copy()
    order = np.argsort(task.marks[:, 0])
    for count, i in enumerate(order[:5], start=1):
        y, z = task.marks[i]
        place(env, "eraser", (FACE_X - ERASER_HALF[0] + 0.001, y, z))  # pressed against the mirror on mark i
        task.on_substeps(env)
        assert task.erased[i] and task.erased.sum() >= count
        assert task.success(env) == (task.erased.mean() >= 0.8)
        if count == 3:
            assert not task.success(env)  # marks left
    assert task.success(env) and task.erased.sum() >= 5 and MARKS == 6
    assert all(env.model.geom(f"mark_{i}").rgba[3] == 0 for i in np.flatnonzero(task.erased))
    place(env, "eraser", start[:3], quat=start[3:])  # back where it started: only the ink differs
    assert not np.array_equal(before, env.render_camera("wrist"))  # the ink is gone from the image
    task = settled(env)
    place(env, "eraser", (FACE_X - ERASER_HALF[0] - 0.01, *task.marks[0]))  # 1 cm short of the mirror
    task.on_substeps(env)
    assert not task.erased.any()


def wrist_pixel(env, point) -> np.ndarray:
    """(column, row) where the wrist camera images the world point `point` (MuJoCo's pinhole: the camera looks
    along its frame's -z, image x right and y up; row 0 at the top)."""
    cam = env.data.cam("wrist")
    x, y, z = cam.xmat.reshape(3, 3).T @ (np.asarray(point) - cam.xpos)
    focal = env.image_size / 2 / np.tan(np.deg2rad(env.model.cam("wrist").fovy[0]) / 2)
    return env.image_size / 2 + focal * np.array([x, -y]) / -z


def test_mirror_eraser_is_seen_at_the_start_only_in_the_mirror():
    """Issue 35 item 6, from the renderer, on 50 starts (20 training seeds, 15 validation, 15 held-out): at the
    start the wrist image (64 px, the suite's size) is the same pixel for pixel with the eraser shown or hidden
    when MuJoCo's reflections are off, and differs when they are on, where `reflection_point` says the mirror
    shows it (the marks keep clear of that place): the camera sees the eraser only in the mirror. The check can
    fail: an eraser in the camera's direct view changes the image with reflections off."""
    from retovla.suites.sim.env import VALIDATION_SEED_BASE
    from retovla.suites.sim.task import table_height
    from retovla.suites.sim.tasks.mirror import ERASER_HALF, FACE_X, MARK_CLEARANCE, START_CAMERA, eraser_view

    env = SimEnv("mirror")
    seeds = [*range(20), *(VALIDATION_SEED_BASE + i for i in range(15)), *(EVAL_SEED_BASE + i for i in range(15))]
    seen = {}
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            task = env.spec_task
            assert np.allclose(env.data.cam("wrist").xpos, START_CAMERA, atol=1e-3), seed
            direct, in_mirror = eraser_view(env)
            assert not direct.any(), seed  # not in the direct view
            seen[seed] = int(in_mirror.sum())
            where = wrist_pixel(env, (FACE_X, *task.eraser_in_mirror))
            assert np.abs(np.argwhere(in_mirror)[:, ::-1].mean(0) - where).max() < 3, (seed, where)  # seen there
            assert np.linalg.norm(task.marks - task.eraser_in_mirror, axis=1).min() >= MARK_CLEARANCE
            assert np.array_equal(obs["pixels"]["wrist"], env.render_camera("wrist")), seed  # settings restored
        assert min(seen.values()) >= 3, seen  # in the mirror (5 to 13 pixels over 600 starts when written)
        set_free_pose(env, "eraser", (0.0, 0.0, table_height(ERASER_HALF[2])))  # ahead of the hand
        env.forward()
        assert eraser_view(env)[0].any()
    finally:
        env.close()


# -- the experts, the data and a policy through the suite ------------------------------------------------


def test_experts_solve_a_held_out_seed_of_every_task_through_the_harness():
    suite = get_suite("sim")
    policy, pre, post = suite.expert()
    results = suite.evaluate(policy, pre, post, EvalRun(episodes=1, image_size=SIZE))
    assert [e["task"] for e in results["episodes"]] == list(TASKS)
    assert all(e["start"] == EVAL_SEED_BASE for e in results["episodes"])
    assert all(e["success"] for e in results["episodes"]), results["episodes"]


def test_gripper_object_distance_is_the_grip_site_to_the_nearest_object_picked_up(envs):
    """The gate trace's distance (`Suite.gripper_object_distances`): every task names bodies it has; along the
    expert's approach the distance to them shrinks; the suite gives it per env of the open batch, else None."""
    from retovla.suites.sim.evaluation import vector_env

    for task, env in envs.items():
        env.reset(seed=EVAL_SEED_BASE)
        grip = env.data.site(env.osc.site).xpos
        by_hand = min(np.linalg.norm(env.data.body(name).xpos - grip) for name in env.spec_task.objects)
        assert env.spec_task.objects and env.gripper_object_distance() == pytest.approx(by_hand), task
        start = env.gripper_object_distance()
        for _ in range(30):
            env.step(env.expert_action())
        assert env.gripper_object_distance() < start - 0.02, task  # the expert goes for the object first
    suite = get_suite("sim:pick_place")
    assert suite.gripper_object_distances() is None  # no batch open
    vec = suite._envs.get("batch", lambda: vector_env(2, **suite.env_kwargs("pick_place", SIZE)))
    try:
        vec.reset(seed=[EVAL_SEED_BASE, EVAL_SEED_BASE + 1])
        distances = suite.gripper_object_distances()
        assert distances == [e.unwrapped.gripper_object_distance() for e in vec.envs] and distances[0] != distances[1]
    finally:
        suite.close()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim") / "ds"
    report = get_suite("sim:pick_place").build_data(root, DataBudget(episodes_per_task=2, image_size=SIZE))
    return root, report


def test_dataset_round_trip(dataset):
    root, report = dataset
    ds = LeRobotDataset("local/retovla_sim", root=root)
    info = report["tasks"]["pick_place"]
    assert ds.num_episodes == 2 == info["successes"] and info["seeds"] == [0, 1] and len(ds) == info["frames"]
    keys = {k for k in ds.meta.features if k.startswith("observation.")}
    assert keys == {"observation.images.top", "observation.images.side", "observation.state"}
    assert ds.meta.features["observation.state"]["shape"] == (STATE_DIM,)
    assert ds.meta.features["action"]["shape"] == (5,)
    assert ds.fps == 20 and (root / "retovla_generation.json").is_file()
    frame = ds[0]
    assert frame["task"] == "Pick up the red cube and place it on the pallet"
    env = SimEnv("pick_place", image_size=SIZE)
    try:
        obs, _ = env.reset(seed=0)
        for cam in ("top", "side"):
            image = torch.from_numpy(obs["pixels"][cam]).permute(2, 0, 1).float() / 255
            assert torch.allclose(frame[f"observation.images.{cam}"], image, atol=1e-6), cam
        assert torch.allclose(frame["observation.state"], torch.from_numpy(obs["agent_pos"]).float())
        assert torch.allclose(frame["action"], torch.from_numpy(env.expert_action()))
    finally:
        env.close()
    second = ds[int(ds.meta.episodes["dataset_from_index"][1])]
    assert torch.allclose(frame["observation.state"], second["observation.state"], atol=1e-6)  # no object in it


def tiny_policy(tiny_vlm, keys):
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_policy_retovla import RetoVLAConfig, make_retovla_pre_post_processors
    from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy

    fields = policy_fields(tiny_vlm, chunk_size=2, n_action_steps=2, num_steps=2)
    fields["input_features"] = {k: PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)) for k in keys}
    fields["input_features"]["observation.state"] = PolicyFeature(FeatureType.STATE, (STATE_DIM,))
    fields["output_features"] = {"action": PolicyFeature(FeatureType.ACTION, (5,))}
    config = RetoVLAConfig(**fields)
    torch.manual_seed(0)
    stats = {
        "observation.state": {"mean": torch.zeros(STATE_DIM), "std": torch.ones(STATE_DIM)},
        "action": {"mean": torch.zeros(5), "std": torch.ones(5)},
    }
    return RetoVLAPolicy(config), *make_retovla_pre_post_processors(config, stats)


def test_a_tiny_policy_evaluates_on_every_task_through_the_suite(tiny_vlm):
    suite = get_suite("sim")
    assert suite.observation_keys == ("observation.images.top", "observation.images.side", "observation.images.wrist")
    policy, pre, post = tiny_policy(tiny_vlm, suite.observation_keys)
    run = EvalRun(episodes=2, episode_length=2, batch_size=2)
    results = suite.evaluate(policy, pre, post, run)
    assert [(e["task"], e["start"]) for e in results["episodes"]] == [
        (t, EVAL_SEED_BASE + i) for t in TASKS for i in range(2)
    ]
    assert not any(e["success"] for e in results["episodes"])  # 2 steps solve nothing
    assert results["protocol"]["image_size"] == SIZE and set(results["protocol"]["episode_length"].values()) == {2}
    with pytest.raises(ValueError, match="the policy takes images"):
        get_suite("sim:pick_place").evaluate(policy, pre, post, run)  # trained with a wrist camera it lacks


def test_env_type_features_are_the_datasets():
    """(That importing the env type loads no simulator is test_env_types' discovery test, for every type.)"""
    from lerobot.envs.utils import env_to_policy_features
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from retovla.suites.sim.demos import dataset_features
    from retovla.suites.sim.lerobot_env import SimEnvConfig

    config = SimEnvConfig(task="pick_place", image_size=SIZE)
    assert env_to_policy_features(config) == dataset_to_policy_features(dataset_features(("top", "side"), SIZE))
    assert set(env_to_policy_features(SimEnvConfig())) >= {f"observation.images.{c}" for c in ("top", "side", "wrist")}
    from lerobot.envs import make_env

    envs = make_env(config, n_envs=1)  # LeRobot 0.7's LocalVectorEnv: observations under LeRobot's keys
    try:
        obs, _ = envs["pick_place"][0].reset(seed=[EVAL_SEED_BASE])
        assert obs["observation.images.top"].shape == (1, SIZE, SIZE, 3)
    finally:
        envs["pick_place"][0].close()


# -- bad input -----------------------------------------------------------------------------------------


def test_bad_inputs_are_one_clear_error_each():
    from retovla.suites.sim.lerobot_env import SimEnvConfig

    with pytest.raises(ValueError, match=r"Unknown sim task\(s\) \['stack'\]: choose from pick_place"):
        get_suite("sim:stack")
    with pytest.raises(ValueError, match=r"'pick_place' .* has no wrist camera: its cameras are top, side"):
        SimEnv("pick_place", cameras=("wrist",))
    with pytest.raises(ValueError, match=r"'mirror' .* has no top camera"):
        get_suite("sim", {"cameras": "top"})
    with pytest.raises(ValueError, match=r"'jenga' .* has no side camera"):
        SimEnvConfig(task="jenga", cameras="side")
    with pytest.raises(ValueError, match=r"unknown camera\(s\) \['front'\]"):
        SimEnv("jenga", cameras=("front",))
    for size in (4, 1000):
        with pytest.raises(ValueError, match=f"image_size {size} is outside what the renderer takes: 8 to 480 px"):
            SimEnv("pick_place", image_size=size)
    with pytest.raises(ValueError, match="image_size must be a whole number of pixels"):
        SimEnv("pick_place", image_size=64.5)
    with pytest.raises(ValueError, match="this suite's options are: cameras, episode_length"):
        get_suite("sim", {"camera": "top"})
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step"):
        SimEnv("pick_place").step(np.zeros(5))

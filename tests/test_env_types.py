"""The suites as LeRobot env types: stock `lerobot-eval` / `lerobot-train --env.type=retovla_*` (issues 14, 32).

LeRobot finds the types through the `lerobot_env_retovla` distribution (installed by setup.sh), and builds
their envs through the suites' simulator integrations (`lerobot.sim.integrations.retovla_*`) in its own
`LocalVectorEnv`; the commands run as a user types them, in a subprocess, on tiny checkpoints trained on
the suites' own datasets (the session's Meta-World demos of conftest and test_lerobot_tools' toy demos).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from lerobot.envs import descriptor_features, env_to_policy_features, make_env, make_task_env
from lerobot.envs.utils import prepare_canonical_observation
from lerobot.sim import LocalVectorEnv
from lerobot.utils.feature_utils import dataset_to_policy_features

from conftest import IMG, train_policy
from lerobot_env_retovla import ENV_TYPES  # the plugin LeRobot imports: registers the types
from retovla.suites.toy.lerobot_env import ToyEnvConfig
from retovla.suites.toy.task import features as toy_features
from retovla.suites.toy.task import rollout_success
from retovla.training import lerobot_train_command, run_lerobot_train
from test_lerobot_tools import toy_dataset  # noqa: F401  (a fixture)
from test_metaworld import SMALL, TASK

BIN = Path(sys.executable).parent
TYPES = {"retovla_metaworld", "retovla_libero", "retovla_toy", "retovla_sim"}


def stock_train(dataset_root, out: Path, repo_id: str, vlm, env: dict, log: Path) -> Path:
    """`lerobot-train` (the console script) for 2 steps with an env evaluation at step 2; the checkpoint."""
    extra = {f"env.{k}": v for k, v in env.items()} | {"env_eval_freq": 2, "eval.n_episodes": 1, "eval.batch_size": 1}
    policy = train_policy(vlm, chunk=4)
    args = lerobot_train_command(dataset_root, out, policy, repo_id=repo_id, steps=2, batch_size=2, extra=extra)
    args = [str(BIN / "lerobot-train"), *args[3:]]  # the console script, not `python -m`
    ckpt = run_lerobot_train(args, log_file=log)
    text = log.read_text()
    assert "Eval policy at step 2" in text and "'pc_success'" in text, text[-3000:]
    return ckpt


def stock_eval(ckpt: Path, out: Path, env: dict, *extra: str) -> dict:
    """`lerobot-eval --policy.path=CKPT --env.type=...`; its eval_info.json."""
    cmd = [str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", f"--output_dir={out}", "--policy.device=cpu"]
    cmd += [f"--env.{k}={v}" for k, v in env.items()] + list(extra)
    done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads((out / "eval_info.json").read_text())


def test_lerobot_discovers_the_env_types_without_loading_a_simulator():
    """LeRobot's own plugin discovery (what lerobot-eval/-train run before parsing) registers the four types
    and their simulator integrations; the import loads no simulator and sets no MUJOCO_GL."""
    code = (
        "import os, sys\n"
        "os.environ.pop('MUJOCO_GL', None)\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "register_third_party_plugins()\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "known = sorted(k for k in EnvConfig.get_known_choices() if k.startswith('retovla_'))\n"
        "loaded = sorted(m for m in ('mujoco', 'metaworld', 'libero', 'robosuite') if m in sys.modules)\n"
        "sims = sorted(m.rpartition('.')[2] for m in sys.modules if m.startswith('lerobot.sim.integrations.retovla'))\n"
        "print(known, loaded, os.environ.get('MUJOCO_GL'), known == sims)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().splitlines()[-1] == f"{sorted(TYPES)} [] None True"


def described(config) -> dict:
    """The policy features of the env LeRobot builds for `config` (its descriptor, images channel first), as
    lerobot-eval checks a checkpoint against them; the envs are built, their simulators not loaded."""
    vec = make_task_env(config)
    try:
        assert isinstance(vec, LocalVectorEnv)
        features = descriptor_features(vec.descriptor)
    finally:
        vec.close()
    channels_first = {k: type(f)(f.type, (f.shape[2], *f.shape[:2])) for k, f in features.items() if len(f.shape) == 3}
    return features | channels_first


def test_env_features_are_the_datasets():
    """The policy features LeRobot derives from each env type (the envs' descriptors, and the features the
    configs declare) are the ones the suite's datasets record."""
    assert set(ENV_TYPES) == TYPES
    from retovla.suites.libero.demos import dataset_features as libero_features
    from retovla.suites.libero.lerobot_env import LiberoEnvConfig
    from retovla.suites.metaworld.demos import dataset_features as metaworld_features
    from retovla.suites.metaworld.env import EnvSettings
    from retovla.suites.metaworld.lerobot_env import MetaWorldEnvConfig

    for cameras in (("corner2",), ("corner2", "topview"), ("topview",)):
        config = MetaWorldEnvConfig(task=TASK, cameras=",".join(cameras), image_size=48)
        recorded = dataset_to_policy_features(metaworld_features(EnvSettings(cameras=cameras, image_size=48)))
        assert env_to_policy_features(config) == recorded == described(config), cameras
    config = ToyEnvConfig(cameras="top,side", image_size=32)
    recorded = dataset_to_policy_features(toy_features(32, ("top", "side")))
    assert env_to_policy_features(config) == recorded == described(config)
    libero = described(LiberoEnvConfig(observation_height=48, observation_width=48, task_ids=[0]))
    recorded = dataset_to_policy_features(libero_features(48))
    assert libero == {k: recorded[k] for k in libero}  # LeRobot's LIBERO mapping: upright images, the 8-D state
    assert set(libero) == {"observation.images.image", "observation.images.image2", "observation.state", "action"}
    with pytest.raises(ValueError, match="cameras must be at most 2 of corner2, topview"):
        MetaWorldEnvConfig(cameras="corner2,topview,corner2")
    with pytest.raises(ValueError, match="cameras must be at most 2 of corner2, topview"):
        MetaWorldEnvConfig(cameras="corner3")


def test_toy_env_is_the_toy_rollout():
    """`ToyEnv` from seed s, in the vector env lerobot-eval builds (`make_env`: LeRobot's `LocalVectorEnv`,
    in this process or in worker processes), is episode 0 of `rollout_success(seed=s)`: what the policy is
    fed (LeRobot's `prepare_canonical_observation`) and the success."""
    seeds, pushes = [10_000, 10_001, 10_002], np.array([(0.15, -0.15), (0.0, 0.05), (-0.15, 0.15)])
    actions = np.concatenate([pushes, np.tile([0.0, 1.0], (3, 1))], axis=1).astype(np.float32)
    seen, won = [], []
    for seed, action in zip(seeds, actions, strict=True):
        seen.append([])
        won += rollout_success(lambda obs, a=action: seen[-1].append(obs) or a, 1, 6, IMG, ("top", "side"), seed)
    config = ToyEnvConfig(cameras="top,side", image_size=IMG, frames=6)
    for use_async in (False, True):
        vec = make_env(config, n_envs=3, use_async_envs=use_async)["toy"][0]
        try:
            obs, _ = vec.reset(seed=seeds)
            for step in range(6):
                batch = prepare_canonical_observation(obs)
                for j in range(3):
                    for key in ("observation.images.top", "observation.images.side", "observation.state"):
                        assert torch.equal(batch[key][j], seen[j][step][key]), (use_async, j, step, key)
                obs, _, terminated, truncated, info = vec.step(actions)
            assert truncated.all() and not terminated.any() and info["is_success"].tolist() == won, use_async
            assert list(vec.call("task_description")) == ["reach the red square"] * 3
        finally:
            vec.close()


def test_stock_lerobot_train_and_eval_on_metaworld(metaworld_dataset, tiny_vlm, tmp_path):
    """lerobot-train evaluates on `retovla_metaworld` during training; lerobot-eval evaluates the checkpoint."""
    root, _ = metaworld_dataset
    env = {"type": "retovla_metaworld", "task": TASK, "cameras": ",".join(SMALL.cameras), "image_size": IMG}
    env["episode_length"] = 4
    ckpt = stock_train(root, tmp_path / "train", "local/retovla_metaworld", tiny_vlm, env, tmp_path / "train.log")
    assert (tmp_path / "train" / "eval").is_dir()  # its videos of the evaluation at step 2
    info = stock_eval(ckpt, tmp_path / "eval", env, "--eval.n_episodes=1", "--eval.batch_size=1", "--seed=1000000")
    assert set(info["per_group"]) == {TASK}
    overall = info["overall"]
    assert overall["n_episodes"] == 1 and 0.0 <= overall["pc_success"] <= 100.0
    assert list((tmp_path / "eval" / "videos").rglob("*.mp4"))


def test_stock_lerobot_train_and_eval_on_the_toy_task(toy_dataset, tiny_vlm, tmp_path):  # noqa: F811
    """lerobot-train evaluates on `retovla_toy` during training; lerobot-eval runs the checkpoint on two envs
    in LeRobot's worker processes (its default `use_async_envs`), episode i from seed 10,000 + i."""
    env = {"type": "retovla_toy", "cameras": "top,side", "image_size": IMG, "frames": 4}
    ckpt = stock_train(toy_dataset, tmp_path / "train", "local/retovla_toy", tiny_vlm, env, tmp_path / "train.log")
    info = stock_eval(ckpt, tmp_path / "eval", env, "--eval.n_episodes=2", "--eval.batch_size=2", "--seed=10000")
    assert set(info["per_group"]) == {"toy"} and info["overall"]["n_episodes"] == 2
    (task,) = info["per_task"]
    assert (task["task_group"], task["task_id"]) == ("toy", 0)
    assert [e["seed"] for e in task["metrics"]["per_episode"]] == [10_000, 10_001]
    descriptions = json.loads((tmp_path / "eval" / "task_descriptions.json").read_text())
    assert descriptions == {"toy_0": "reach the red square"}


def test_libero_env_type_builds_the_suites_fast_envs():
    """`retovla_libero` (construction only: a LIBERO reset takes about a minute here, too slow for a stock
    rollout in the tests): LeRobot's LIBERO config, this suite's `FastLiberoEnv` at 64 px with fast rendering
    in LeRobot's `LocalVectorEnv` (no auto-reset), env i of a vector env from init state i with LeRobot's
    stride; the toolkit's envs take the init state of their reset seed instead."""
    from lerobot.envs.configs import LiberoEnvConfig as LeRobotLiberoConfig
    from lerobot.envs.factory import make_env_config

    from retovla.suites.libero.evaluation import vector_env

    config = make_env_config("retovla_libero", task_ids=[0, 3], episode_length=5)
    assert isinstance(config, LeRobotLiberoConfig) and config.type == "retovla_libero"
    assert config.task == "libero_spatial" and config.fast_render and not config.init_state_from_seed
    assert (config.observation_height, config.observation_width) == (64, 64)
    assert config.get_env_processors()[0].steps == []  # LeRobot's LIBERO mapping is the integration's
    envs = make_env(config, n_envs=2)
    try:
        assert list(envs) == ["libero_spatial"] and list(envs["libero_spatial"]) == [0, 3]
        vec = envs["libero_spatial"][3]
        assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.DISABLED
        vec.call("_max_episode_steps")  # builds the envs (not their simulators)
        inner = vec._envs
        assert [type(env).__name__ for env in inner] == ["FastLiberoEnv"] * 2
        assert [(env.task_id, env.init_state_id, env._reset_stride) for env in inner] == [(3, 0, 2), (3, 1, 2)]
        assert all(env.fast_render and env.observation_height == 64 and env._max_episode_steps == 5 for env in inner)
        assert not any(env.init_state_from_seed for env in inner)
        assert vec.single_observation_space["observation.images.image"].shape == (64, 64, 3)
    finally:
        for group in envs.values():
            for each in group.values():
                each.close()
    ours = vector_env("libero_spatial", 3, 2, 48, True, 7, fixed=True)
    try:
        assert all(env.init_state_from_seed and env.init_states and env.task_id == 3 for env in ours.envs)
        assert ours.descriptor.max_episode_steps == 7
        assert ours.single_observation_space["observation.state"].shape == (8,)
    finally:
        ours.close()
    with pytest.raises(ValueError, match=r"task_ids \[12\] are not tasks of libero_spatial"):
        make_env(make_env_config("retovla_libero", task_ids=[12]), n_envs=1)

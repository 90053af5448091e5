"""The offline Meta-World benchmark: recorded demonstrations, no state leak, and the evaluation harness."""

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.sim.integrations.metaworld import TASK_DESCRIPTIONS

from conftest import IMG, MW_TASK, train_policy
from retovla.checkpoint_evaluation import load_checkpoint
from retovla.suites import EvalRun, get_suite
from retovla.suites.metaworld.demos import generate_dataset
from retovla.suites.metaworld.env import EVAL_SEED_BASE, SUITES, EnvSettings, make_env, suite_tasks
from retovla.suites.metaworld.evaluation import ScriptedExpertPolicy, settings_for_policy
from retovla.suites.rollout import identity_processors
from retovla.training import lerobot_train_command, run_lerobot_train

TASK = MW_TASK
SMALL = EnvSettings(cameras=("corner2", "topview"), image_size=IMG, episode_length=150)


def evaluate(policy, pre, post, tasks, episodes, settings, seed=None, batch_size=1):
    """The suite's evaluation of `tasks` (serial, in this process)."""
    suite = get_suite("metaworld:" + ",".join(tasks), {"cameras": settings.cameras})
    run = EvalRun(episodes, seed, settings.episode_length, settings.image_size, batch_size)
    return suite.evaluate(policy, pre, post, run)


def successes(results, task):
    return sum(e["success"] for e in results["episodes"] if e["task"] == task)


@pytest.fixture(scope="module")
def dataset(metaworld_dataset):
    """The session's shared demos (conftest): TASK, cameras and size as SMALL says."""
    return metaworld_dataset


def test_generated_dataset_round_trips(dataset):
    root, report = dataset
    ds = LeRobotDataset("local/retovla_metaworld", root=root)
    info = report.tasks[TASK]
    assert ds.num_episodes == 2 == info["successes"] and info["seeds"] == [0, 1]
    assert len(ds) == info["frames"] > 20
    assert set(ds.meta.features) >= {"observation.images.corner2", "observation.images.topview"}
    frame = ds[0]
    assert frame["task"] == TASK_DESCRIPTIONS[TASK]
    # frame 0 is exactly what the env shows (and the expert does) after reset(seed=0)
    env = make_env(TASK, SMALL)
    obs, _ = env.reset(seed=0)
    for cam in SMALL.cameras:
        image = torch.from_numpy(obs["pixels"][cam]).permute(2, 0, 1).float() / 255
        assert torch.allclose(frame[f"observation.images.{cam}"], image, atol=1e-6), cam
    assert torch.allclose(frame["action"], torch.from_numpy(env.expert_action()))
    assert torch.allclose(frame["observation.state"], torch.from_numpy(obs["agent_pos"]).float())
    env.close()


def test_state_is_proprioception_only(dataset):
    root, _ = dataset
    ds = LeRobotDataset("local/retovla_metaworld", root=root)
    observation_keys = {k for k in ds.meta.features if k.startswith("observation.")}
    assert observation_keys == {"observation.state", "observation.images.corner2", "observation.images.topview"}
    assert ds.meta.features["observation.state"]["shape"] == (4,)
    first = [ds[int(i)] for i in ds.meta.episodes["dataset_from_index"]]
    # the object moves between episodes, the starting state does not: the state carries no object position
    assert torch.allclose(first[0]["observation.state"], first[1]["observation.state"], atol=1e-6)
    assert not torch.equal(first[0]["observation.images.topview"], first[1]["observation.images.topview"])
    env = make_env(TASK, SMALL)
    env.reset(seed=0)
    raw = env.last_raw_obs
    env.close()
    assert np.allclose(first[0]["observation.state"].numpy(), raw[:4], atol=1e-6)
    object_pos = raw[4:7]
    assert not np.isclose(first[0]["observation.state"].numpy()[:3], object_pos, atol=1e-3).all()


def test_scripted_expert_through_the_harness_reaches_its_success_rate():
    settings = EnvSettings(cameras=("corner2",), image_size=32, episode_length=150)
    results = evaluate(ScriptedExpertPolicy(), *identity_processors(), (TASK, "drawer-close-v3"), 3, settings)
    assert [r["start"] for r in results["episodes"][:3]] == [EVAL_SEED_BASE + i for i in range(3)]
    assert successes(results, TASK) == 3 and successes(results, "drawer-close-v3") == 3


class Still(ScriptedExpertPolicy):
    def select_action(self, batch, **kwargs):
        return torch.zeros(len(self.envs), 4)


def test_harness_reports_failure_of_a_policy_that_does_nothing():
    settings = EnvSettings(cameras=("corner2",), image_size=32, episode_length=30)
    results = evaluate(Still(), *identity_processors(), (TASK,), 2, settings)
    assert successes(results, TASK) == 0 and len(results["episodes"]) == 2


def test_evaluation_seed_sets_where_episodes_start():
    """`seed` is the first episode's env seed (a validation range is another base), not only the policy noise:
    the episodes start from seed, seed + 1, ... and the scene differs from the default range (issue 14)."""

    class FirstFrames(Still):  # the first image of every episode
        def reset(self):
            self.frames, self.first = getattr(self, "frames", []), True

        def select_action(self, batch, **kwargs):
            if self.first:
                self.frames.append(batch["observation.image"].clone())
                self.first = False
            return super().select_action(batch)

    settings = EnvSettings(cameras=("corner2",), image_size=32, episode_length=2)
    base, other = FirstFrames(), FirstFrames()
    base_results = evaluate(base, *identity_processors(), (TASK,), 2, settings)
    other_results = evaluate(other, *identity_processors(), (TASK,), 2, settings, seed=EVAL_SEED_BASE + 50)
    assert [r["start"] for r in base_results["episodes"]] == [EVAL_SEED_BASE, EVAL_SEED_BASE + 1]
    assert [r["start"] for r in other_results["episodes"]] == [EVAL_SEED_BASE + 50, EVAL_SEED_BASE + 51]
    assert len(base.frames) == len(other.frames) == 2
    assert not torch.equal(base.frames[0], other.frames[0])  # another scene: the seed reached the env


@pytest.fixture(scope="module")
def checkpoint(dataset, tiny_vlm, tmp_path_factory):
    """A RetoVLA checkpoint trained by lerobot-train for 2 steps on the two-camera demos."""
    root, _ = dataset
    out = tmp_path_factory.mktemp("train")
    policy = train_policy(tiny_vlm, chunk=5)
    args = lerobot_train_command(root, out / "out", policy, repo_id="local/retovla_metaworld", steps=2, batch_size=2)
    return run_lerobot_train(args, log_file=out / "train.log")


def test_trained_checkpoint_evaluates_without_renaming(checkpoint):
    policy, pre, post = load_checkpoint(checkpoint, n_action_steps=2)
    assert policy.config.n_action_steps == 2
    settings = settings_for_policy(policy, episode_length=12)
    assert settings.cameras == ("corner2", "topview") and settings.image_size == IMG
    results = evaluate(policy, pre, post, (TASK,), 1, settings)
    assert len(results["episodes"]) == 1 and results["episodes"][0]["start"] == EVAL_SEED_BASE


def test_bad_inputs_are_clear_errors(tmp_path, dataset):
    with pytest.raises(ValueError, match=r"Unknown Meta-World task\(s\) \['push-v2'\]"):
        suite_tasks("push-v2")
    assert suite_tasks("spatial") == SUITES["spatial"]
    with pytest.raises(ValueError, match="cameras must be one or two of"):
        make_env(TASK, EnvSettings(cameras=("nope",)))
    root, _ = dataset
    with pytest.raises(FileExistsError, match="exists; choose a new folder"):
        generate_dataset(root, (TASK,), 1, SMALL, progress=False)
    with pytest.raises(FileNotFoundError, match="not a policy checkpoint folder"):
        load_checkpoint(tmp_path)


def test_cli_evaluates_a_checkpoint_in_a_fresh_process_with_video(checkpoint, tmp_path):
    """`retovla evaluate` finds the plugin policy type on its own (as lerobot-eval does) and saves videos."""
    import json
    import subprocess
    import sys

    ckpt = checkpoint
    out = tmp_path / "eval" / "eval.json"
    cmd = [
        sys.executable,
        "-m",
        "retovla.cli",
        "evaluate",
        str(ckpt),
        "--suite",
        f"metaworld:{TASK}",
        "--episodes",
        "1",
        "--workers",
        "1",
    ]
    cmd += ["--episode-length", "10", "--videos", "1", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"| {TASK} | 0/1" in done.stdout or f"| {TASK} | 1/1" in done.stdout
    results = json.loads(out.read_text())
    assert results["checkpoint"] == str(ckpt) and len(results["episodes"]) == 1 and results["split"] == "test"
    assert list((tmp_path / "eval" / "videos" / TASK).rglob("*.mp4"))


def test_workers_and_shards_give_the_serial_episodes(checkpoint, tmp_path):
    """`--workers 2` and shards 0/2 + 1/2 merged give the serial run's episode records, down to the summed
    reward (issue 14 part 3); a batch does not depend on the batches before it (its noise is seeded by its start)."""
    import json

    from retovla.checkpoint_evaluation import PolicySource, evaluate_checkpoint, merge_shards, save_results
    from retovla.cli import main

    suite = get_suite(f"metaworld:{TASK},drawer-close-v3")
    run, source = EvalRun(2, episode_length=8), PolicySource(str(checkpoint), n_action_steps=2)
    serial = evaluate_checkpoint(suite, source, run, workers=1)
    parallel = evaluate_checkpoint(suite, source, run, workers=2)
    shards = [evaluate_checkpoint(suite, source, run, workers=1, shard=(i, 2)) for i in range(2)]
    paths = [save_results(s, tmp_path / f"shard{i}.json") for i, s in enumerate(shards)]
    main(["merge", str(paths[1]), str(paths[0]), "--out", str(tmp_path / "merged.json")])
    merged = json.loads((tmp_path / "merged.json").read_text())

    def same(r):  # as JSON stores it
        return json.loads(json.dumps([r["episodes"], r["protocol"], r["tasks"], r["checkpoint"], r["split"]]))

    assert parallel["workers"] == 2 and same(parallel) == same(serial) == same(merged) == same(merge_shards(shards))
    assert [len(s["episodes"]) for s in shards] == [2, 2] and len(serial["episodes"]) == 4
    assert len({e["extra"]["sum_reward"] for e in serial["episodes"]}) > 1  # a fingerprint that could differ
    later = evaluate_checkpoint(suite, source, EvalRun(1, start=EVAL_SEED_BASE + 1, episode_length=8), workers=1)
    assert later["episodes"] == [e for e in serial["episodes"] if e["start"] > EVAL_SEED_BASE]
    with pytest.raises(ValueError, match=r"needs 0..1 once each"):
        merge_shards(shards[:1])
    with pytest.raises(ValueError, match="different evaluations"):
        merge_shards([shards[0], {**shards[1], "checkpoint": "other"}])
    with pytest.raises(ValueError, match=r"different evaluations \(they differ in \['split'\]"):
        merge_shards([shards[0], {**shards[1], "split": "validation"}])


def test_one_pool_serves_several_evaluations_as_their_own_pools_do(checkpoint):
    """The main job's one `EvalPool` for all its evaluations: each gives the records of a pool of its own, also
    when its workers switch policies in between (two sources: 2 and 1 actions executed per chunk)."""
    import json

    from retovla.checkpoint_evaluation import PolicySource, evaluate_checkpoint
    from retovla.parallel import EvalPool

    suite, run = get_suite(f"metaworld:{TASK}"), EvalRun(2, episode_length=8)
    a, b = PolicySource(str(checkpoint), n_action_steps=2), PolicySource(str(checkpoint), n_action_steps=1)
    alone = [evaluate_checkpoint(suite, s, run, workers=2) for s in (a, b)]
    with EvalPool(suite, 2) as pool:
        shared = [evaluate_checkpoint(suite, s, run, pool=pool) for s in (a, b, a)]

    def records(results):  # as JSON stores them
        return json.loads(json.dumps([[r["episodes"], r["protocol"], r["workers"]] for r in results]))

    assert records(shared) == records([*alone, alone[0]])
    assert records(alone[:1]) != records(alone[1:])  # the two sources' episodes differ: a switch could show


def test_gripper_object_distance_is_the_envs_own():
    """The suite's distance hook gives ||tcp_center - p_obj|| as Meta-World's reward computes tcp_to_obj, per
    env of the open batch, along a moving arm; suites without privileged state say None."""
    from retovla.suites.metaworld.evaluation import vector_env

    suite = get_suite(f"metaworld:{TASK}")
    assert suite.gripper_object_distances() is None  # no batch open
    vec = suite._envs.get("batch", lambda: vector_env(TASK, 2, EnvSettings(image_size=IMG, episode_length=20)))
    try:
        vec.reset(seed=[EVAL_SEED_BASE, EVAL_SEED_BASE + 1])
        seen = []
        for _ in range(4):
            env = vec.envs[0]._env  # Meta-World's SawyerXYZEnv
            action = np.array([0.5, -0.5, -0.5, 0.0], dtype=np.float32)
            own = env.compute_reward(action, vec.envs[0].last_raw_obs)[1]  # button-press's v2 tcp_to_obj
            fingers = (env.data.site("rightEndEffector").xpos + env.data.site("leftEndEffector").xpos) / 2
            obs_object = vec.envs[0].last_raw_obs[4:7]  # the object's position in the state vector
            distances = suite.gripper_object_distances()
            assert distances[0] == pytest.approx(own, abs=1e-9)
            assert distances[0] == pytest.approx(float(np.linalg.norm(obs_object - fingers)), abs=1e-6)
            assert distances[1] == pytest.approx(vec.envs[1].gripper_object_distance(), abs=1e-12)
            seen.append(distances[0])
            vec.step(np.stack([action, action]))
        assert len(set(seen)) == 4  # the arm moves, so does the distance
    finally:
        suite.close()
    assert get_suite("toy").gripper_object_distances() is None


def test_placement_shift_draws_outside_the_training_box_from_the_same_seeds():
    for task in ("pick-place-v3", "assembly-v3"):  # assembly: its nut is fixed, its peg (the goal) moves
        shifted, trained = make_env(task, EnvSettings(shift="placement")), make_env(task, EnvSettings())
        for seed in range(EVAL_SEED_BASE, EVAL_SEED_BASE + 4):
            vectors = []
            for env in (shifted, trained, shifted):
                env.reset(seed=seed)
                vectors.append(env._env._last_rand_vec.copy())
            space = trained._env._random_reset_space
            assert ((vectors[0] < space.low - 1e-9) | (vectors[0] > space.high + 1e-9)).any()
            assert ((vectors[1] >= space.low - 1e-9) & (vectors[1] <= space.high + 1e-9)).all()
            assert np.array_equal(vectors[0], vectors[2])  # the seed decides it, as without a shift
        shifted.close()
        trained.close()


def test_camera_shift_moves_the_image_not_the_scene():
    shifted, trained = make_env(MW_TASK, EnvSettings(shift="camera")), make_env(MW_TASK, EnvSettings())
    (a, _), (b, _) = shifted.reset(seed=EVAL_SEED_BASE), trained.reset(seed=EVAL_SEED_BASE)
    assert np.array_equal(a["agent_pos"], b["agent_pos"])
    assert np.array_equal(shifted._env._last_rand_vec, trained._env._last_rand_vec)
    changed = np.abs(a["pixels"].astype(int) - b["pixels"].astype(int)).max(axis=-1) > 30
    assert 0.05 < changed.mean() < 0.9  # a few degrees: the view moves, the scene stays in it
    shifted.close()
    trained.close()


def test_an_unknown_shift_is_refused_with_the_choices():
    with pytest.raises(ValueError, match="placement, camera"):
        EnvSettings(shift="lighting")
    with pytest.raises(ValueError, match="placement, camera"):
        get_suite("metaworld:spatial-mini").batches(EvalRun(1, shift="lighting"))
    with pytest.raises(ValueError, match="offers: none"):
        get_suite("toy").batches(EvalRun(1, shift="placement"))

"""Scripted LIBERO demonstrations -> a LeRobotDataset in the layout of LeRobot's LIBERO datasets.

Layout (as HuggingFaceVLA/libero, so one training command works on both): two cameras
`observation.images.image` (agentview) and `observation.images.image2` (wrist), upright (LIBERO's
renders rotated 180 degrees, as LeRobot's `LiberoProcessorStep` rights them at evaluation);
`observation.state` (8) = eef position (3), eef axis-angle (3), gripper joint positions (2);
`action` (7) = OSC_POSE deltas and gripper; the task's language as `task`; 20 fps.

Frames are built by LeRobot's own evaluation pipeline (`preprocess_observation`, then
`LiberoProcessorStep`), so a recorded frame is exactly what a policy sees in `lerobot-eval`.

Episodes start from LIBERO's random placement with the training seeds `TRAIN_SEED_BASE + i`, never
from the 50 benchmark init states used for evaluation. Only episodes that LIBERO's own predicate
scores as successful are kept; a task the expert can not do (a goal predicate with no primitive) is
skipped and reported, never faked. The executed action adds N(0, action_noise) to the arm dimensions (DART-style
coverage of off-path states); the recorded action is the expert's.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..demos import image_features
from .env import TRAIN_SEED_BASE, make_env, max_steps, task_suite
from .expert import TaskExpert, UnsupportedTaskError

FPS = 20  # LIBERO's control frequency (LeRobot's LiberoEnv config)
META_FILE = "retovla_generation.json"
STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_ax", "eef_ay", "eef_az", "gripper_left", "gripper_right"]
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
IMAGE_KEYS = ("observation.images.image", "observation.images.image2")


@dataclass
class LiberoDemoSettings:
    suite: str = "libero_spatial"
    task_ids: list[int] | None = None  # None: every task of the suite
    episodes: int = 10  # successful episodes per task
    image_size: int = 256
    fast_render: bool = False
    action_noise: float = 0.0
    max_attempts_factor: int = 2  # give up on a task after factor * episodes attempts
    episode_length: int | None = None  # None: the suite's LeRobot limit


@dataclass
class LiberoGenerationReport:
    settings: dict
    tasks: dict[int, dict] = field(default_factory=dict)  # id -> language, attempts, successes, seeds, frames
    skipped: dict[int, str] = field(default_factory=dict)  # id -> why the expert can not do it
    seconds: float = 0.0

    @property
    def episodes(self) -> int:
        return sum(t["successes"] for t in self.tasks.values())


def dataset_features(image_size: int) -> dict:
    return {
        **image_features(IMAGE_KEYS, image_size),
        "observation.state": {"dtype": "float32", "shape": (8,), "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": (7,), "names": ACTION_NAMES},
    }


def policy_frame(obs: dict) -> dict:
    """One env observation through LeRobot's eval pipeline: {image keys: (H, W, 3) uint8, state: (8,) float32}."""
    # heavy (LeRobot's env pipeline, torch): loaded when a frame is recorded
    import torch
    from lerobot.envs.utils import preprocess_observation
    from lerobot.processor.env_processor import LiberoProcessorStep

    batched = {
        "pixels": {k: v[None] for k, v in obs["pixels"].items()},
        "robot_state": _batch_nested(obs["robot_state"]),
    }
    processed = LiberoProcessorStep()._process_observation(preprocess_observation(batched))
    frame = {}
    for key in IMAGE_KEYS:
        chw = processed[key][0]
        frame[key] = (chw.permute(1, 2, 0) * 255.0).round().clamp(0, 255).to(torch.uint8).numpy()
    frame["observation.state"] = processed["observation.state"][0].numpy().astype(np.float32)
    return frame


def _batch_nested(tree):
    if isinstance(tree, dict):
        return {k: _batch_nested(v) for k, v in tree.items()}
    return np.asarray(tree)[None]


def run_expert_episode(env, seed: int, rng: np.random.Generator | None = None, action_noise: float = 0.0):
    """One scripted episode from LIBERO's random placement `seed`: (frames, actions, success, steps).

    Raises UnsupportedTaskError when a goal predicate of the task has no primitive.
    """
    obs, _ = env.reset(seed=seed)
    expert = TaskExpert(env.problem)
    frames, actions, success = [], [], False
    for _ in range(env._max_episode_steps):
        eef = obs["robot_state"]["eef"]
        action = expert.act(eef["pos"], eef["mat"])
        frames.append(policy_frame(obs))
        actions.append(action)
        executed = action.copy()
        if action_noise > 0 and rng is not None:
            executed[:6] = np.clip(executed[:6] + rng.normal(0.0, action_noise, size=6), -1.0, 1.0)
        obs, _, terminated, _, info = env.step(executed)
        if info.get("is_success"):
            success = True
            break
        if terminated or expert.done:
            break
    return frames, actions, success, len(actions)


def generate_libero_dataset(
    root: str | Path,
    settings: LiberoDemoSettings | None = None,
    repo_id: str = "local/retovla_libero",
    progress: bool = True,
):
    """Write scripted demonstrations to `root` (must not exist); return (dataset, report)."""
    from lerobot.datasets import LeRobotDataset  # heavy (LeRobot's datasets): loaded when data is written
    from tqdm import tqdm

    settings = settings or LiberoDemoSettings()
    if settings.episodes < 1:
        raise ValueError(f"episodes must be at least 1; got {settings.episodes}.")
    if Path(root).exists():
        raise FileExistsError(f"{root} exists; choose a new folder (nothing there was changed).")
    suite = task_suite(settings.suite)
    task_ids = list(range(len(suite.tasks))) if settings.task_ids is None else list(settings.task_ids)
    bad = [t for t in task_ids if not 0 <= t < len(suite.tasks)]
    if bad:
        raise ValueError(f"task ids {bad} are not in {settings.suite} (0..{len(suite.tasks) - 1}).")
    started = time.perf_counter()
    ds = LeRobotDataset.create(
        repo_id,
        fps=FPS,
        features=dataset_features(settings.image_size),
        root=root,
        use_videos=False,
        robot_type="panda",
    )
    report = LiberoGenerationReport(settings=asdict(settings))
    bar = tqdm(total=settings.episodes * len(task_ids), desc="expert episodes", unit="ep", disable=not progress)
    for task_id in task_ids:
        env = make_env(
            settings.suite,
            task_id,
            image_size=settings.image_size,
            init_states=False,
            fast_render=settings.fast_render,
            episode_length=settings.episode_length or max_steps(settings.suite),
        )
        language = env.task_description
        kept, attempts, frames_total, lengths = [], 0, 0, []
        seed = TRAIN_SEED_BASE
        try:
            while len(kept) < settings.episodes and attempts < settings.max_attempts_factor * settings.episodes:
                rng = np.random.default_rng(seed)
                frames, actions, success, steps = run_expert_episode(env, seed, rng, settings.action_noise)
                attempts += 1
                if success:
                    for frame, action in zip(frames, actions, strict=True):
                        ds.add_frame({**frame, "action": action.astype(np.float32), "task": language})
                    ds.save_episode()
                    kept.append(seed)
                    frames_total += len(frames)
                    lengths.append(steps)
                    bar.update(1)
                seed += 1
        except UnsupportedTaskError as why:
            report.skipped[task_id] = f"{language}: {why}"
            bar.total -= settings.episodes
            continue
        finally:
            env.close()
        report.tasks[task_id] = {
            "language": language,
            "attempts": attempts,
            "successes": len(kept),
            "success_rate": len(kept) / attempts,
            "seeds": kept,
            "frames": frames_total,
            "mean_length": float(np.mean(lengths)) if lengths else None,
        }
    bar.close()
    ds.finalize()
    report.seconds = time.perf_counter() - started
    if report.episodes == 0:
        raise RuntimeError(
            f"The scripted expert kept no episode of {settings.suite} tasks {task_ids}: "
            f"skipped {report.skipped or 'none'}; see {root} for the empty dataset."
        )
    (Path(root) / META_FILE).write_text(json.dumps(asdict(report), indent=2))
    return ds, report


def generation_table(report: LiberoGenerationReport | dict) -> str:
    """Markdown table of the expert's success per task (successes / attempts)."""
    data = asdict(report) if isinstance(report, LiberoGenerationReport) else report
    lines = ["| Task | Instruction | Expert success | Mean steps |", "|---|---|---|---|"]
    for task_id, r in sorted(data["tasks"].items(), key=lambda kv: int(kv[0])):
        rate = f"{r['successes']}/{r['attempts']} ({100 * r['success_rate']:.0f}%)"
        length = "-" if r["mean_length"] is None else f"{r['mean_length']:.0f}"
        lines.append(f"| {task_id} | {r['language']} | {rate} | {length} |")
    for task_id, why in sorted(data["skipped"].items(), key=lambda kv: int(kv[0])):
        lines.append(f"| {task_id} | {why} | not scripted | - |")
    return "\n".join(lines)

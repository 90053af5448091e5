"""Frames of the sim tasks for docs/sim.md: each task's cameras along one scripted-expert episode.

    .venv/bin/python benchmarks/sim_frames.py --out docs/img/sim [--tasks mirror]

Writes <task>.png (one row per camera of Table I, columns: the start, a third, two thirds and the end of
the episode from held-out seed 1,000,000) and, with the mirror task, mirror_reflection.png (the wrist view at
the start with MuJoCo's reflection on, what the policy sees, and off, and the scene from outside: where the
eraser is).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from retovla.suites.sim.env import EVAL_SEED_BASE, SimEnv
from retovla.suites.sim.tasks import task_names


def label(image: np.ndarray, text: str) -> Image.Image:
    img = Image.fromarray(image)
    draw = ImageDraw.Draw(img)
    draw.rectangle((0, 0, 6 * len(text) + 4, 11), fill=(0, 0, 0))
    draw.text((2, 0), text, fill=(255, 255, 255))
    return img


def episode_frames(task: str, size: int, seed: int) -> tuple[dict[str, list], list[int], bool]:
    env = SimEnv(task, image_size=size)
    obs, _ = env.reset(seed=seed)
    frames, info = [obs["pixels"]], {"is_success": False}
    for _ in range(env._max_episode_steps):
        obs, _, terminated, truncated, info = env.step(env.expert_action())
        frames.append(obs["pixels"])
        if terminated or truncated:
            break
    env.close()
    last = len(frames) - 1
    picks = [0, last // 3, 2 * last // 3, last]
    return {cam: [frames[i][cam] for i in picks] for cam in env.cameras}, picks, bool(info["is_success"])


def task_sheet(task: str, size: int, seed: int) -> tuple[Image.Image, bool]:
    rows, picks, success = episode_frames(task, size, seed)
    sheet = Image.new("RGB", (size * len(picks), size * len(rows)))
    for r, (cam, images) in enumerate(rows.items()):
        for c, (image, step) in enumerate(zip(images, picks, strict=True)):
            sheet.paste(label(image, f"{cam} t={step}"), (c * size, r * size))
    return sheet, success


def mirror_sheet(size: int, seed: int) -> Image.Image:
    from retovla.suites.sim.scene import mujoco_module

    mujoco = mujoco_module()
    env = SimEnv("mirror", image_size=size)
    env.reset(seed=seed)
    renderer, flag = env._renderer, mujoco.mjtRndFlag.mjRND_REFLECTION
    images = []
    for on in (1, 0):
        renderer.scene.flags[flag] = on
        images.append(label(env.render_camera("wrist"), f"wrist t=0, reflection {'on' if on else 'off'}"))
    renderer.scene.flags[flag] = 1
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:], camera.distance, camera.azimuth, camera.elevation = (-0.03, 0.0, 0.88), 1.05, 30.0, -30.0
    renderer.update_scene(env.data, camera=camera, scene_option=env._scene_option)
    images.append(label(renderer.render(), "outside t=0"))
    env.close()
    sheet = Image.new("RGB", (size * len(images), size))
    for i, image in enumerate(images):
        sheet.paste(image, (i * size, 0))
    return sheet


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/img/sim")
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--seed", type=int, default=EVAL_SEED_BASE)
    parser.add_argument("--tasks", default="all", help="comma-separated tasks (default: all)")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = task_names(args.tasks)
    for task in tasks:
        sheet, success = task_sheet(task, args.size, args.seed)
        sheet.save(out / f"{task}.png", optimize=True)
        print(task, "success" if success else "FAILED", flush=True)
    if "mirror" in tasks:
        mirror_sheet(2 * args.size, args.seed).save(out / "mirror_reflection.png", optimize=True)


if __name__ == "__main__":
    main()

"""Renders the first frame of two training seeds per suite task, from each camera, into one PNG.

    .venv/bin/python benchmarks/suite_frames.py --suite spatial --size 64 --out docs/img/spatial_frames_64.png

Rows: tasks; columns: seed 0 and seed 1, each camera side by side (images shown at 2x).
"""

from __future__ import annotations

import argparse

import numpy as np
from PIL import Image

from retovla.suites.metaworld.env import CAMERAS, EnvSettings, make_env, suite_tasks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--out", default="docs/img/spatial_frames_64.png")
    args = parser.parse_args()
    settings = EnvSettings(cameras=CAMERAS, image_size=args.size)
    rows = []
    for task in suite_tasks(args.suite):
        env = make_env(task, settings)
        row = []
        for seed in (int(s) for s in args.seeds.split(",")):
            obs, _ = env.reset(seed=seed)
            row += [obs["pixels"][cam] for cam in CAMERAS]
        env.close()
        rows.append(np.concatenate(row, axis=1))
        print(task)
    grid = np.concatenate(rows, axis=0)
    Image.fromarray(grid).resize((grid.shape[1] * 2, grid.shape[0] * 2), Image.NEAREST).save(args.out)
    print(f"{args.out}: rows {list(suite_tasks(args.suite))}; columns per seed: {CAMERAS}")


if __name__ == "__main__":
    main()

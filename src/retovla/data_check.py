"""`retovla check-data`: problems of a LeRobotDataset (v3) folder that would spoil a training run.

Checks what LeRobot loads lazily and would only fail on (or silently learn from) mid-run: the
metadata is there and parses, every episode `meta/info.json` counts has frames in `data/`, the frame
count matches, and the float features (action, state) hold no NaN or inf. Returns one line per
problem, each with its fix; reads only, never writes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def check_dataset(root: str | Path) -> list[str]:
    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        return [f"{root}: no meta/info.json; pass a LeRobotDataset v3 folder (the one holding meta/ and data/)."]
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as err:
        return [f"{info_path} is not valid JSON ({err}); the dataset's metadata is damaged: rebuild or re-download it."]
    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        return [f"{root / 'data'} holds no parquet files; the dataset has no frames (unfinished recording?)."]
    import pandas as pd  # pandas: loaded when a dataset is checked

    problems = []
    frames = []
    for f in files:
        try:
            frames.append(pd.read_parquet(f))
        except Exception as err:  # truncated or corrupted file
            problems.append(f"{f} cannot be read ({type(err).__name__}: {err}); re-create that file or the dataset.")
    if not frames:
        return problems
    data = pd.concat(frames, ignore_index=True)
    expected = int(info.get("total_episodes", 0))
    present = set(int(e) for e in data["episode_index"].unique())
    missing = sorted(set(range(expected)) - present)
    if missing:
        problems.append(
            f"episodes {missing[:20]}{' ...' if len(missing) > 20 else ''} are counted in meta/info.json "
            f"(total_episodes={expected}) but have no frames in data/: the dataset lost or never finished them; "
            "re-record them, or rebuild the dataset without them (LeRobot's dataset tools can delete episodes)."
        )
    if int(info.get("total_frames", len(data))) != len(data):
        problems.append(
            f"meta/info.json says total_frames={info['total_frames']} but data/ holds {len(data)} frames; "
            "the metadata and the data disagree: rebuild the metadata or the dataset."
        )
    for key, feature in info.get("features", {}).items():
        if feature.get("dtype") not in ("float32", "float64") or key not in data:
            continue
        values = np.stack([np.asarray(v, dtype=np.float64).reshape(-1) for v in data[key]])
        bad = ~np.isfinite(values).all(axis=1)
        if bad.any():
            rows = data[bad]
            episodes = sorted(set(int(e) for e in rows["episode_index"]))
            problems.append(
                f"{key} has NaN or inf in {int(bad.sum())} frames (episodes {episodes[:20]}, first frame index "
                f"{int(rows['frame_index'].iloc[0])}); training on them gives a NaN loss: fix or drop those episodes."
            )
    return problems

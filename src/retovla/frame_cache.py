"""Every frame decoded once: lerobot-train's batches served from memory, identical to LeRobot's loader.

LeRobot 0.7's `DatasetReader` reads each batch from Arrow: the rows' PNG images are decoded again on
every access and the action chunk is gathered through the `datasets` formatter (measured in
docs/performance.md, "Training throughput"). `FrameCacheReader` is that reader with one method changed,
`get_items`: at start it reads the whole dataset once through LeRobot's own reader, keeps each column as
one tensor (images as uint8 (N, H, W, 3), turned into float (3, H, W) per batch by the same operations as
LeRobot's `ToTensor`), and then serves rows, delta windows (LeRobot's `delta_window`), padding masks,
image transforms and task strings by indexing. Same sampler, same indices, same tensors (tests/test_frame_cache.py
compares hundreds of batches bit for bit).

    python -m retovla.frame_cache --dataset.repo_id=... --policy.type=retovla ...   # lerobot-train's arguments

Datasets it does not cover (video or depth cameras, language columns, streaming or another storage format,
frames that would take more than `MAX_FRACTION` of the free memory) keep LeRobot's reader, with a log line
saying why; a non-RGB image feature is refused while filling, with the fix (LeRobot's own `lerobot-train`).
"""

from __future__ import annotations

import logging
import os

import numpy as np
import torch
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.utils import delta_window, task_name
from lerobot.datasets.video_utils import apply_rgb_transforms, convert_image_depth_units
from lerobot.utils.constants import LANGUAGE_COLUMNS

logger = logging.getLogger(__name__)

#: The frames may take at most this fraction of the memory available when the cache is built.
MAX_FRACTION = 0.4
#: Rows read from Arrow at a time while the cache is filled.
FILL_CHUNK = 512


def uncovered(dataset: LeRobotDataset) -> str | None:
    """Why `dataset` keeps LeRobot's reader (None: the cache covers it)."""
    meta = dataset.meta
    if not isinstance(getattr(dataset, "reader", None), DatasetReader):
        return "a streaming dataset, or a storage format with its own reader"
    if meta.video_keys or meta.depth_keys:
        return "video or depth cameras are decoded by LeRobot's video path"
    if any(key in LANGUAGE_COLUMNS for key in meta.features):
        return "language columns are served by LeRobot's collate"
    frames = sum(int(np.prod(meta.features[key]["shape"])) for key in meta.camera_keys) * dataset.num_frames
    available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    if frames > MAX_FRACTION * available:
        return f"its frames take {frames / 2**30:.1f} GiB of {available / 2**30:.1f} GiB available"
    return None


class FrameCacheReader(DatasetReader):
    """LeRobot's `DatasetReader` with every column held in memory; `get_items` indexes instead of reading.

    Columns: `_frames[key]` uint8 (N, H, W, 3) per camera, `_columns[key]` the row values LeRobot's
    `hf_transform_to_torch` gives, stacked (N, ...), in the dataset's column order; N = rows of the
    (episode-filtered) dataset."""

    @classmethod
    def from_reader(cls, reader: DatasetReader) -> FrameCacheReader:
        """The cache of `reader`'s dataset, with its settings (episodes, delta windows, transforms)."""
        cache = cls.__new__(cls)
        vars(cache).update(vars(reader))
        cache._fill()
        return cache

    def _fill(self) -> None:
        hf = self.hf_dataset if self.hf_dataset is not None else self.load_and_activate()
        cameras = set(self._meta.camera_keys)
        self._order = list(hf.column_names)
        tabular = hf.select_columns([k for k in self._order if k not in cameras])
        pictures = hf.select_columns([k for k in self._order if k in cameras]).with_format(None)
        parts: dict[str, list[torch.Tensor]] = {key: [] for key in self._order}
        for start in range(0, len(hf), FILL_CHUNK):
            rows = range(start, min(start + FILL_CHUNK, len(hf)))
            for key, values in tabular[rows].items():
                parts[key].append(torch.stack(values))
            for key, images in pictures[rows].items():
                parts[key].append(torch.from_numpy(np.stack([_rgb(key, image) for image in images])))
        self._frames = {key: torch.cat(parts[key]) for key in self._order if key in cameras}
        self._columns = {key: torch.cat(parts[key]) for key in self._order if key not in cameras}
        episodes = self._meta.episodes
        bounds = zip(episodes["dataset_from_index"], episodes["dataset_to_index"], strict=True)
        self._bounds = dict(enumerate(bounds))
        self._tasks = {i: task_name(self._meta.tasks, i) for i in range(len(self._meta.tasks))}

    def _gather(self, key: str, rows: list[int]) -> torch.Tensor:
        """Rows of one column: (len(rows), ...); camera frames as float (len(rows), 3, H, W) in [0, 1]."""
        index = torch.as_tensor(rows, dtype=torch.long)
        if key in self._frames:
            # LeRobot's ToTensor: HWC -> CHW, contiguous, then float and / 255 (the same elementwise ops)
            return self._frames[key][index].permute(0, 3, 1, 2).contiguous().to(torch.float32).div(255)
        return self._columns[key][index]

    def get_items(self, indices: list[int]) -> list[dict]:
        """LeRobot's items for relative rows `indices`, in order: the row, its delta windows and their
        `*_is_pad` masks, image transforms, and the task string."""
        if len(indices) == 0:
            return []
        base = {key: self._gather(key, list(indices)) for key in self._order}
        items = [{key: base[key][i] for key in self._order} for i in range(len(indices))]
        for item in items:
            if self.delta_indices is not None:
                start, end = self._bounds[int(item["episode_index"])]
                windows = {}
                for key, deltas in self.delta_indices.items():
                    rows, item[f"{key}_is_pad"] = delta_window(int(item["index"]), deltas, start, end)
                    windows[key] = self._gather(key, self._to_relative(rows))
                item.update(windows)
            apply_rgb_transforms(item, self._image_transforms, self._meta.camera_keys, self._meta.depth_keys)
            convert_image_depth_units(item, self._image_depth_units, self._depth_output_unit)
            item["task"] = self._tasks[int(item["task_index"])]
        return items


def _rgb(key: str, image) -> np.ndarray:
    """A PIL image as uint8 (H, W, 3), as LeRobot's ToTensor reads it; other modes are refused."""
    if image.mode != "RGB":
        raise ValueError(
            f"{key}: image mode {image.mode!r}; the frame cache holds RGB images only. Train with LeRobot's own "
            "`lerobot-train` (the same arguments) for this dataset."
        )
    return np.asarray(image)


def cache_frames(dataset: LeRobotDataset) -> LeRobotDataset:
    """`dataset` served by a `FrameCacheReader` (in place), or unchanged where the cache does not cover it."""
    reason = uncovered(dataset)
    if reason is not None:
        logger.info("Frame cache off for %s: %s; LeRobot's reader serves it.", dataset.repo_id, reason)
        return dataset
    dataset.reader = FrameCacheReader.from_reader(dataset.reader)
    logger.info("Frame cache on for %s: %d frames in memory.", dataset.repo_id, dataset.num_frames)
    return dataset


def main() -> None:
    """`lerobot-train` (same arguments, same run), its datasets served from the frame cache."""
    from lerobot.scripts import lerobot_train  # heavy (LeRobot's whole training stack): only as the entry point

    make = lerobot_train.make_train_eval_datasets

    def make_cached(cfg):
        train, held_out = make(cfg)
        return cache_frames(train), None if held_out is None else cache_frames(held_out)

    lerobot_train.make_train_eval_datasets = make_cached
    lerobot_train.main()


if __name__ == "__main__":
    main()

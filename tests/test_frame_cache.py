"""The frame cache (retovla.frame_cache) gives LeRobot's loader's batches bit for bit, and lerobot-train through
it the same run; datasets it does not cover keep LeRobot's reader."""

from __future__ import annotations

import pytest
import torch
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.sampler import EpisodeAwareSampler
from lerobot.transforms.transforms import ImageTransforms, ImageTransformsConfig
from safetensors.torch import load_file

from conftest import IMG, train_policy
from retovla import frame_cache
from retovla.suites.toy.task import make_toy_dataset
from retovla.training import lerobot_train_command, run_lerobot_train

REPO = "local/retovla_toy"
CAMERAS = ("observation.images.top", "observation.images.side")


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache") / "toy"
    make_toy_dataset(root, episodes=6, frames=10, image_size=IMG, cameras=("top", "side"), repo_id=REPO)
    return root


def dataset(root, episodes=None, deltas=None, transforms=None) -> LeRobotDataset:
    """As lerobot-train makes it (uint8 video frames asked for; these are image features)."""
    return LeRobotDataset(
        REPO, root=root, episodes=episodes, delta_timestamps=deltas, image_transforms=transforms, return_uint8=True
    )


def batches(ds: LeRobotDataset, n: int, seed: int = 1000) -> list[dict]:
    """`n` batches of 4 from lerobot-train's sampler and DataLoader for `seed` (cycling over epochs)."""
    sampler = EpisodeAwareSampler(
        ds.meta.episodes["dataset_from_index"], ds.meta.episodes["dataset_to_index"],
        episode_indices_to_use=ds.episodes, shuffle=True, seed=seed,
        absolute_to_relative_idx=ds.absolute_to_relative_idx,
    )  # fmt: skip
    loader = torch.utils.data.DataLoader(
        ds, batch_size=4, sampler=sampler, num_workers=0, generator=torch.Generator().manual_seed(seed)
    )
    out, epoch = [], 0
    while len(out) < n:
        sampler.set_epoch(epoch)
        out += list(loader)
        epoch += 1
    return out[:n]


def assert_same(ours: list[dict], theirs: list[dict]) -> None:
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs, strict=True):
        assert list(a) == list(b)  # the same keys in the same order
        for key in a:
            if isinstance(b[key], torch.Tensor):
                assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
                assert torch.equal(a[key], b[key]), key
            else:
                assert a[key] == b[key], key


@pytest.mark.parametrize(
    ("episodes", "deltas"),
    [
        (None, {"action": [i / 10 for i in range(6)]}),  # an action chunk, padded at episode ends
        ([1, 3, 4], {"action": [i / 10 for i in range(6)]}),  # a subset of episodes: relative rows
        (None, {CAMERAS[0]: [-0.1, 0.0], "observation.state": [-0.1, 0.0], "action": [0.0, 0.1]}),  # history
        (None, None),  # single frames
    ],
    ids=["chunk", "episode-subset", "image-history", "no-deltas"],
)
def test_the_cache_gives_lerobots_batches_bit_for_bit(toy, episodes, deltas):
    theirs = dataset(toy, episodes, deltas)
    ours = frame_cache.cache_frames(dataset(toy, episodes, deltas))
    assert isinstance(ours.reader, frame_cache.FrameCacheReader) and type(theirs.reader) is DatasetReader
    assert_same(batches(ours, 300), batches(theirs, 300))
    assert_same([ours[i] for i in (0, len(ours) - 1)], [theirs[i] for i in (0, len(theirs) - 1)])
    assert ours.__getitems__([]) == []


def test_random_image_transforms_draw_as_lerobots_do(toy):
    config = ImageTransformsConfig(enable=True, max_num_transforms=2, random_order=True)
    deltas = {"action": [i / 10 for i in range(6)]}
    torch.manual_seed(7)
    theirs = batches(dataset(toy, deltas=deltas, transforms=ImageTransforms(config)), 40)
    ours_ds = frame_cache.cache_frames(dataset(toy, deltas=deltas, transforms=ImageTransforms(config)))
    torch.manual_seed(7)
    assert_same(batches(ours_ds, 40), theirs)


def test_a_dataset_too_large_for_memory_keeps_lerobots_reader(toy, monkeypatch, caplog):
    monkeypatch.setattr(frame_cache, "MAX_FRACTION", 0.0)
    ds = dataset(toy)
    with caplog.at_level("INFO", logger="retovla.frame_cache"):
        assert frame_cache.cache_frames(ds) is ds
    assert type(ds.reader) is DatasetReader
    assert "GiB" in caplog.text and "LeRobot's reader" in caplog.text


def test_lerobot_train_through_the_cache_is_the_same_run(toy, tiny_vlm, tmp_path):
    """The same command through `python -m retovla.frame_cache` and LeRobot's own script: the same weights."""
    weights = {}
    for runner in ("retovla.frame_cache", "lerobot.scripts.lerobot_train"):
        args = lerobot_train_command(toy, tmp_path / runner, train_policy(tiny_vlm, num_register_tokens=2), steps=4)
        args[2] = runner
        run_lerobot_train(args, log_file=tmp_path / f"{runner}.log")
        weights[runner] = load_file(tmp_path / runner / "checkpoints/last/pretrained_model/model.safetensors")
    assert "Frame cache on" in (tmp_path / "retovla.frame_cache.log").read_text()
    ours, theirs = weights.values()
    assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)


def test_a_reader_of_another_storage_format_is_kept(toy):
    ds = dataset(toy)
    other = object()  # what a streaming dataset or a Lance-format reader would hold instead of a DatasetReader
    ds.reader = other
    assert "own reader" in frame_cache.uncovered(ds) and frame_cache.cache_frames(ds).reader is other

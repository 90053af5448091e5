"""Broken files (issue 8, part 2): damaged weights and configs, other policy types, damaged datasets.
Each is a clear error naming the file and the fix, and nothing already saved is changed."""

import hashlib
import json
import shutil

import pandas as pd
import pytest
import torch

from conftest import policy_fields
from lerobot_policy_retovla import RetoVLAConfig
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
from retovla.data_check import check_dataset
from retovla.suites.toy.task import make_toy_dataset


def digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def saved(tiny_vlm, tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "pretrained_model"
    torch.manual_seed(0)
    RetoVLAPolicy(RetoVLAConfig(**policy_fields(tiny_vlm))).save_pretrained(path)
    return path


def damaged(saved, tmp_path, name, change):
    copy = tmp_path / "ckpt"
    shutil.copytree(saved, copy)
    change(copy / name)
    return copy


@pytest.mark.parametrize(
    ("name", "change", "message"),
    [
        (
            "model.safetensors",
            lambda p: p.write_bytes(b"\xff" * 64 + p.read_bytes()[64:]),
            "Could not load policy weights",
        ),
        (
            "model.safetensors",
            lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 3]),
            "Could not load policy weights",
        ),
        ("model.safetensors", lambda p: p.unlink(), "model.safetensors"),
        ("config.json", lambda p: p.write_text(p.read_text()[:40]), "config.json|JSON|Expecting"),
        (
            "config.json",
            lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "num_registers": 2})),
            "num_registers",
        ),
        (
            "config.json",
            lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "num_register_tokens": "two"})),
            "num_register_tokens",
        ),
        (
            "config.json",
            lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "chunk_size": [1]})),
            "chunk_size",
        ),
    ],
    ids=[
        "corrupt-header",
        "truncated",
        "no-weights",
        "truncated-config",
        "unknown-field",
        "wrong-type",
        "wrong-type-2",
    ],
)
def test_damaged_checkpoints_are_clear_errors_and_stay_untouched(saved, tmp_path, name, change, message):
    folder = damaged(saved, tmp_path, name, change)
    before = digest(folder)
    with pytest.raises(Exception, match=message) as err:
        RetoVLAPolicy.from_pretrained(folder)
    assert not isinstance(err.value, (AttributeError, KeyError, IndexError)), err.value
    assert digest(folder) == before and digest(saved) != {}  # reading never writes


def test_saving_over_a_checkpoint_is_whole_or_nothing(saved, tmp_path, monkeypatch):
    """A save that dies half-way through the weights (a full disk, say) leaves the old files as they were."""
    import safetensors.torch as st

    folder = tmp_path / "ckpt"
    shutil.copytree(saved, folder)
    before = digest(folder)
    policy = RetoVLAPolicy.from_pretrained(folder)
    original = st.save_file

    def disk_full(tensors, filename, metadata=None):
        original(tensors, filename, metadata)
        with open(filename, "r+b") as f:
            f.truncate(1000)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(st, "save_file", disk_full)
    with pytest.raises(OSError, match="No space"):
        policy.save_pretrained(folder)
    assert digest(folder) == before
    RetoVLAPolicy.from_pretrained(folder)  # still the whole previous checkpoint


@pytest.fixture
def toy(tmp_path):
    root = tmp_path / "toy"
    make_toy_dataset(root, episodes=3, frames=6, image_size=32, cameras=("top",))
    return root


def rewrite(root, change):
    for f in sorted((root / "data").glob("*/*.parquet")):
        f.write_bytes(change(pd.read_parquet(f)).to_parquet())


def test_a_sound_dataset_has_no_problems(toy):
    assert check_dataset(toy) == []


def test_nan_actions_are_found_with_their_episode(toy):
    def poison(df):
        actions = [a.copy() for a in df["action"]]
        actions[8][1] = float("nan")  # episode 1 (6 frames per episode)
        df["action"] = actions
        return df

    rewrite(toy, poison)
    (problem,) = check_dataset(toy)
    assert "action has NaN or inf in 1 frames (episodes [1]" in problem and "fix or drop" in problem


def test_a_missing_episode_and_damaged_files_are_found(toy):
    rewrite(toy, lambda df: df[df["episode_index"] != 1])
    problems = check_dataset(toy)
    assert any("episodes [1] are counted in meta/info.json" in p for p in problems)
    assert any("total_frames=18 but data/ holds 12 frames" in p for p in problems)
    f = next((toy / "data").glob("*/*.parquet"))
    f.write_bytes(f.read_bytes()[:100])
    assert any("cannot be read" in p for p in check_dataset(toy))
    (toy / "meta" / "info.json").write_text("{")
    assert "is not valid JSON" in check_dataset(toy)[0]
    assert "no meta/info.json" in check_dataset(toy / "data")[0]


def test_check_data_command(toy, capsys):
    from retovla.cli import main

    main(["check-data", str(toy)])
    assert "no problems found" in capsys.readouterr().out
    rewrite(toy, lambda df: df[df["episode_index"] != 2])
    with pytest.raises(SystemExit) as exit_:
        main(["check-data", str(toy)])
    assert exit_.value.code == 1 and "episodes [2]" in capsys.readouterr().out

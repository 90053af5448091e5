"""Interrupted training (issue 8, parts 3 and 5): a real `kill -9` of lerobot-train, a kill in the middle
of a checkpoint save, and LeRobot's resume; the loss curve and the final weights are those of an
uninterrupted run, and two runs with the same seed and data are identical on CPU."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from safetensors.torch import load_file

from conftest import train_policy
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
from retovla.suites.toy.task import make_toy_dataset
from retovla.training import lerobot_train_command, run_lerobot_train

STEPS, SAVE = 12, 4
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}

#: Runs lerobot-train and dies by SIGKILL half-way through writing the second checkpoint's weights.
KILL_IN_SAVE = """
import os, signal, sys
import safetensors.torch as st
original, saves = st.save_file, []
def save_then_die(tensors, filename, metadata=None):
    if str(filename).endswith("model.safetensors"):
        saves.append(filename)
        if len(saves) == 2:
            original(tensors, filename, metadata)
            with open(filename, "r+b") as f:
                f.truncate(os.path.getsize(filename) // 2)
            os.kill(os.getpid(), signal.SIGKILL)
    return original(tensors, filename, metadata)
st.save_file = save_then_die
from lerobot.scripts.lerobot_train import main
sys.argv = ["lerobot-train", *sys.argv[1:]]
main()
"""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "toy"
    make_toy_dataset(root, episodes=4, frames=10, image_size=64, cameras=("top",))
    return root


def command(dataset, out, vlm):
    policy = train_policy(vlm, num_register_tokens=2, scheduler_warmup_steps=3, scheduler_decay_steps=STEPS)
    return lerobot_train_command(dataset, out, policy, steps=STEPS, batch_size=4, save_freq=SAVE, log_freq=1)


def curve(*logs: Path) -> dict[int, tuple[str, str]]:
    """{step: (loss, lr)} as lerobot-train logs them; later logs override (a resumed run redoes steps)."""
    points = {}
    for log in logs:
        for step, loss, lr in re.findall(r"step:(\d+) .*?loss:(\S+) .*?lr:(\S+)", log.read_text()):
            points[int(step)] = (loss, lr)
    return points


def resume(out: Path, log: Path) -> None:
    """The documented way: the saved train_config.json and --resume=true, nothing else (same --steps)."""
    config = out / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    args = [sys.executable, "-m", "lerobot.scripts.lerobot_train", f"--config_path={config}", "--resume=true"]
    with open(log, "w") as f:
        assert subprocess.run(args, env=ENV, stdout=f, stderr=subprocess.STDOUT).returncode == 0, log.read_text()[
            -3000:
        ]


def final_weights(out: Path) -> dict:
    return load_file(out / "checkpoints" / f"{STEPS:06d}" / "pretrained_model" / "model.safetensors")


@pytest.fixture(scope="module")
def uninterrupted(dataset, tiny_vlm, tmp_path_factory):
    out = tmp_path_factory.mktemp("a") / "run"
    run_lerobot_train(command(dataset, out, tiny_vlm), log_file=out.parent / "train.log")
    return out, curve(out.parent / "train.log")


def test_same_seed_and_data_give_the_same_loss_curve(dataset, tiny_vlm, uninterrupted, tmp_path):
    out, points = uninterrupted
    assert sorted(points) == list(range(1, STEPS + 1))
    again = tmp_path / "run"
    run_lerobot_train(command(dataset, again, tiny_vlm), log_file=tmp_path / "train.log")
    assert curve(tmp_path / "train.log") == points
    first, second = final_weights(out), final_weights(again)
    assert all((first[k] == second[k]).all() for k in first)


def test_kill_9_mid_training_then_resume_continues_as_if_uninterrupted(dataset, tiny_vlm, uninterrupted, tmp_path):
    reference_out, reference = uninterrupted
    out, log = tmp_path / "run", tmp_path / "train.log"
    with open(log, "w") as f:
        proc = subprocess.Popen(command(dataset, out, tiny_vlm), env=ENV, stdout=f, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if (out / "checkpoints" / f"{SAVE:06d}").is_dir() and re.search(rf"step:{SAVE + 2} ", log.read_text()):
            break
        time.sleep(0.05)
    assert proc.poll() is None, "training ended before it could be killed: " + log.read_text()[-2000:]
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    killed_at = max(curve(log))
    assert SAVE < killed_at < STEPS
    resume(out, tmp_path / "resume.log")
    text = (tmp_path / "resume.log").read_text()
    assert "Resuming data order at epoch" in text
    # steps SAVE+1.. redone from the checkpoint: same losses and learning rates as without the kill
    assert curve(log, tmp_path / "resume.log") == reference
    assert min(curve(tmp_path / "resume.log")) == SAVE + 1
    ours, theirs = final_weights(out), final_weights(reference_out)
    assert all((ours[k] == theirs[k]).all() for k in theirs)


def test_kill_during_a_checkpoint_save_leaves_no_checkpoint_that_loads(dataset, tiny_vlm, uninterrupted, tmp_path):
    _, reference = uninterrupted
    out, log = tmp_path / "run", tmp_path / "train.log"
    wrapper = tmp_path / "kill_in_save.py"
    wrapper.write_text(KILL_IN_SAVE)
    args = [sys.executable, str(wrapper), *command(dataset, out, tiny_vlm)[3:]]
    with open(log, "w") as f:
        assert subprocess.run(args, env=ENV, stdout=f, stderr=subprocess.STDOUT).returncode == -signal.SIGKILL
    broken = out / "checkpoints" / f"{2 * SAVE:06d}" / "pretrained_model"
    assert (broken / ".partial" / "model.safetensors").is_file()  # the half-written file, set aside
    assert not (broken / "model.safetensors").exists() and not (broken / "config.json").exists()
    with pytest.raises((FileNotFoundError, ValueError, OSError)):
        RetoVLAPolicy.from_pretrained(broken)
    last = (out / "checkpoints" / "last").resolve()
    assert last.name == f"{SAVE:06d}"  # `last` still names the whole checkpoint before
    RetoVLAPolicy.from_pretrained(last / "pretrained_model")
    resume(out, tmp_path / "resume.log")
    assert curve(log, tmp_path / "resume.log") == reference

"""The tiny VLM pretrained on the sim suite's own frames (`retovla.vlm_pretrain`): captions from simulator state,
the caption loss, the saved folder, and a policy that starts from it (issue 34 item 2)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from conftest import make_batch, policy_fields
from retovla.suites.sim.env import (
    EVAL_SEED_BASE,
    PRETRAIN_HELDOUT_SEED_BASE,
    PRETRAIN_SEED_BASE,
    VALIDATION_SEED_BASE,
    SimEnv,
)
from retovla.suites.sim.task import relation, set_fixed_pos, set_free_pose, table_height, where
from retovla.vlm_pretrain import (
    PretrainSettings,
    caption_loss,
    collate,
    collect_frames,
    encode,
    evaluate,
    frame_steps,
    load_processor,
    shuffled_images,
    train,
)

SMALL = PretrainSettings(image_size=32, frames_per_episode=3, max_expert_steps=30, batch_size=6, steps=30, lr=3e-3)


def test_pretraining_seeds_are_their_own():
    assert EVAL_SEED_BASE < PRETRAIN_SEED_BASE < PRETRAIN_HELDOUT_SEED_BASE
    assert VALIDATION_SEED_BASE < EVAL_SEED_BASE


def test_grid_and_relations_are_seen_from_the_robot():
    area = ((-0.1, -0.3), (0.2, 0.3))  # x away from the robot, y to its left
    assert where((-0.09, 0.25), area) == "at the front left"
    assert where((0.19, -0.25), area) == "at the back right"
    assert where((0.05, 0.0), area) == "in the middle"
    assert where((0.05, 9.0), area) == "at the left"  # outside: the nearest cell
    assert relation((0.0, 0.1), (0.0, -0.1)) == "left of"
    assert relation((0.2, 0.0), (0.0, 0.05)) == "behind"
    assert relation((-0.2, 0.0), (0.0, 0.05)) == "in front of"


def test_pick_place_caption_follows_the_cube():
    env = SimEnv("pick_place", image_size=16)
    try:
        env.reset(seed=PRETRAIN_SEED_BASE)
        task = env.spec_task
        task.pallet_xy = np.array([0.1, -0.15])
        set_fixed_pos(env, "pallet", (*task.pallet_xy, 0.8), task.pallet_yaw)
        set_free_pose(env, "cube", (-0.1, 0.17, table_height(0.02)))
        env.forward()
        left = task.caption(env)
        assert left.startswith(
            "the red cube is at the front left, left of the pallet. the pallet is at the back right."
        )
        set_free_pose(env, "cube", (-0.1, -0.18, table_height(0.02)))
        env.forward()
        right = task.caption(env)
        assert right.startswith("the red cube is at the front right, in front of the pallet.")
        assert "the gripper is open" in right
    finally:
        env.close()


@pytest.fixture(scope="module")
def frames():
    """(training, held-out) frames of two tasks at 32 px: 6 and 4."""
    tasks = ("pick_place", "mirror")
    return collect_frames(tasks, 6, PRETRAIN_SEED_BASE, SMALL), collect_frames(
        tasks, 4, PRETRAIN_HELDOUT_SEED_BASE, SMALL
    )


def test_frames_are_deterministic_and_captioned(frames):
    training, heldout = frames
    steps = frame_steps(PRETRAIN_SEED_BASE, 3, SMALL.max_expert_steps)
    assert steps[0] == 0 and steps == sorted(set(steps)) and steps[-1] <= SMALL.max_expert_steps
    assert [(f.task, f.seed, f.step) for f in training[:3]] == [("pick_place", PRETRAIN_SEED_BASE, t) for t in steps]
    assert [len(f.images) for f in training] == [2, 2, 2, 1, 1, 1]  # pick_place: top, side; mirror: wrist
    assert all(image.shape == (32, 32, 3) for f in training for image in f.images)
    assert all(f.seed >= PRETRAIN_HELDOUT_SEED_BASE for f in heldout)
    again = collect_frames(("pick_place",), 3, PRETRAIN_SEED_BASE, SMALL)
    assert [f.caption for f in again] == [f.caption for f in training[:3]]
    assert all(
        np.array_equal(a, b)
        for x, y in zip(again, training, strict=False)
        for a, b in zip(x.images, y.images, strict=True)
    )
    # the expert moved between the frames of an episode: the gripper's words change, the images too
    assert len({f.caption for f in training[:3]}) > 1
    assert not np.array_equal(training[0].images[0], training[2].images[0])


def test_only_caption_tokens_are_trained_on_and_the_loss_goes_down(frames, tiny_vlm):
    from transformers import AutoModelForImageTextToText

    training, heldout = frames
    processor = load_processor(tiny_vlm, SMALL.image_size)
    items = [encode(f, processor, SMALL.image_size) for f in training]
    tokenizer, first = processor.tokenizer, items[0]
    caption = [*tokenizer(" " + training[0].caption, add_special_tokens=False).input_ids, tokenizer.eos_token_id]
    scored = first["labels"] != -100
    assert first["labels"][scored].tolist() == caption  # the caption and its end, nothing else
    assert first["input_ids"][-len(caption) :].tolist() == caption
    image_token = tokenizer.convert_tokens_to_ids("<image>")
    assert int((first["input_ids"] == image_token).sum()) == 2 * processor.image_seq_len == 2 * 4  # 32 px: 4 each
    batch = collate(items, tokenizer.pad_token_id)
    assert batch["pixel_values"].shape == (6, 2, 3, 32, 32)
    assert not batch["pixel_values"][3:, 1].any()  # the mirror has one camera: the second image is padding

    model = AutoModelForImageTextToText.from_pretrained(tiny_vlm, dtype=torch.float32)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as `pretrain_vlm` trains (on a busy machine more threads are slower)
    try:
        before = evaluate(model, items, tokenizer.pad_token_id)
        losses = train(model, items, SMALL, tokenizer.pad_token_id)
        after = evaluate(model, items, tokenizer.pad_token_id)
    finally:
        torch.set_num_threads(threads)
    assert len(losses) == SMALL.steps
    assert after["loss"] < before["loss"] - 1.5, (before, after)
    assert after["token_accuracy"] > before["token_accuracy"] + 0.3
    _, count, _ = caption_loss(model, batch)
    assert count == int(batch["labels"].ne(-100).sum())  # every caption token is scored, from the tokens before it
    heldout_items = [encode(f, processor, SMALL.image_size) for f in heldout]
    control = shuffled_images(heldout_items, heldout)
    assert all(torch.equal(c["input_ids"], h["input_ids"]) for c, h in zip(control, heldout_items, strict=True))
    assert not torch.equal(control[0]["pixel_values"], heldout_items[0]["pixel_values"])


def test_a_policy_starts_from_the_pretrained_folder_and_its_checkpoint_reloads(tiny_vlm, tmp_path):
    from transformers import AutoModelForImageTextToText

    from lerobot_policy_retovla.configuration_retovla import RetoVLAConfig
    from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
    from retovla.experiment import policy_fields as arm_fields
    from retovla.experiment import preset
    from retovla.vlm_pretrain import RECORD_FILE, check_vlm_folder, pretrain_vlm

    out = tmp_path / "vlm"
    s = PretrainSettings(
        suite="sim:pick_place", frames=4, heldout_frames=2, frames_per_episode=2, max_expert_steps=10, image_size=32
    )
    record = pretrain_vlm(PretrainSettings(**{**s.__dict__, "steps": 3, "batch_size": 2}), out, progress=False)
    assert record["frames"] == {"train": 4, "heldout": 2}
    assert set(record["after"]) == {"train", "heldout", "heldout_shuffled_images"}
    assert (out / RECORD_FILE).is_file() and (out / "model.safetensors").is_file()
    assert check_vlm_folder(out) == out.resolve()
    with pytest.raises(FileNotFoundError, match="retovla pretrain-vlm"):
        check_vlm_folder(tmp_path / "nowhere")

    def weight(model):  # one VLM weight: the first text layer's query projection
        return model.model.text_model.layers[0].self_attn.q_proj.weight.detach()

    pretrained = weight(AutoModelForImageTextToText.from_pretrained(out))
    assert not torch.equal(pretrained, weight(AutoModelForImageTextToText.from_pretrained(tiny_vlm)))

    # the main job's arms: the folder and load_vlm_weights=true with --vlm, the fields of before without
    settings = preset("minimal", vlm=str(out))
    fields = arm_fields(settings, settings.vlm_folder(), 0)
    assert fields["vlm_model_name"] == str(out.resolve()) and fields["load_vlm_weights"] is True
    assert "load_vlm_weights" not in arm_fields(preset("minimal"), tiny_vlm, 2)

    policy = RetoVLAPolicy(RetoVLAConfig(**policy_fields(out, load_vlm_weights=True, num_register_tokens=2)))
    vlm = policy.model.vlm_with_expert.vlm
    assert torch.equal(weight(vlm).float(), pretrained.to(torch.bfloat16).float())  # LeRobot loads it in bfloat16
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    for step in range(2):
        loss, _ = policy.forward(make_batch(2, seed=step))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
    trained = weight(vlm).clone()
    assert not torch.equal(trained.float(), pretrained.to(torch.bfloat16).float())
    checkpoint = tmp_path / "checkpoint"
    policy.save_pretrained(checkpoint)
    reloaded = RetoVLAPolicy.from_pretrained(checkpoint)
    assert torch.equal(weight(reloaded.model.vlm_with_expert.vlm), trained)  # the checkpoint's own VLM weights

    shutil.move(out, tmp_path / "moved")  # the folder gone: an error that names the fix
    with pytest.raises((FileNotFoundError, ValueError), match="retovla pretrain-vlm"):
        RetoVLAPolicy.from_pretrained(checkpoint)

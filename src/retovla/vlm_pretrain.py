"""A tiny VLM that has learned to see before the policy trains: captioning pretraining on a suite's own frames.

SmolVLA starts from SmolVLM2, a VLM pretrained on images paired with text. The tiny VLM this project builds
(`lerobot_policy_retovla.tiny_vlm`) has random weights. This module pretrains it the way a VLM is pretrained,
at toy scale, on the sim suite's own rendered frames paired with text generated from simulator state, and saves
the result as a VLM folder that a policy starts from (`retovla run --vlm DIR`: both arms, `load_vlm_weights=true`).
Every choice here is ours:

- frames: each task of the suite reset from seeds PRETRAIN_SEED_BASE + i (`suites/sim/env.py`: no demonstration's,
  validation's or test's start), rendered from the task's own cameras at the policy's image size; besides the
  start, `frames_per_episode - 1` frames part-way through the scripted expert's episode (at steps drawn from the
  seed, up to `max_expert_steps`), so the gripper appears in varied places and holding things. Held-out frames
  come from PRETRAIN_HELDOUT_SEED_BASE + i.
- text: the task's `caption` (e.g. "the red cube is at the front left, right of the pallet. the pallet is at the
  back. the gripper is open in the middle."), after a prompt of the task's cameras' images and its instruction.
- training: the causal-LM loss on the caption tokens only (images, prompt and padding masked with -100), AdamW,
  a linear warmup then a cosine decay to a tenth, float32, one torch thread unless told.
- evidence that it learned to see: the held-out caption loss and next-token accuracy before and after, and the
  same with each caption shown another held-out frame of its task (shuffled images): only a model that reads the
  image does better with the right one.

    retovla pretrain-vlm --suite sim --frames 2000 --steps 2000 --image-size 64 --out runs/vlm_pretrain/sim64

(docs/sim.md, "A VLM pretrained on the suite's own frames", has the run measured so far and what it shows.)
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from . import machine
from .vlm_pretrain_settings import PretrainSettings

#: The record the pretraining writes into the VLM folder (its settings and measurements).
RECORD_FILE = "retovla_vlm_pretrain.json"
#: What a VLM folder needs for `load_vlm_weights=true` and the policy's tokenizer.
VLM_FILES = ("config.json", "model.safetensors", "tokenizer.json")


@dataclass
class Sample:
    """One frame: its task, seed and control step, each camera's image (H x W x 3 uint8), the prompt and caption."""

    task: str
    seed: int
    step: int
    images: list[np.ndarray]
    prompt: str
    caption: str


# ------------------------------------------------------------------------------------------- frames
def frame_steps(seed: int, count: int, max_step: int) -> list[int]:
    """The control steps of one episode's frames: 0 (the start) and `count - 1` distinct later steps in
    [1, max_step], drawn from `seed` (ascending)."""
    later = np.random.default_rng([seed, 1]).choice(np.arange(1, max_step + 1), size=count - 1, replace=False)
    return [0, *sorted(int(s) for s in later)]


def episode_frames(env, seed: int, steps: list[int]) -> list[Sample]:
    """Reset `env` (a `SimEnv`) from `seed` and take a frame at each of `steps` (ascending), the scripted expert
    acting in between (its actions without noise); a frame is each camera's image and the task's caption."""
    env.reset(seed=seed)
    task = env.spec_task
    samples = []
    for step in steps:
        while env.steps < step:
            env.advance(env.expert_action())
        images = [env.render_camera(camera) for camera in env.cameras]
        samples.append(Sample(task.name, seed, step, images, task.instruction, task.caption(env)))
    return samples


def collect_frames(tasks: tuple[str, ...], count: int, seed_base: int, s: PretrainSettings) -> list[Sample]:
    """`count` frames spread evenly over `tasks` (task i gets count // len(tasks), the first count % len(tasks)
    one more), episode j of each task from seed `seed_base + j`."""
    from .suites.sim.env import SimEnv  # the sim suite: loaded when its frames are rendered, not with the job

    samples = []
    for i, name in enumerate(tasks):
        wanted = count // len(tasks) + (i < count % len(tasks))
        env = SimEnv(name, s.image_size)
        try:
            episode, taken = 0, []
            while len(taken) < wanted:
                seed = seed_base + episode
                steps = frame_steps(seed, min(s.frames_per_episode, wanted - len(taken)), s.max_expert_steps)
                taken += episode_frames(env, seed, steps)
                episode += 1
        finally:
            env.close()
        samples += taken
    return samples


# ------------------------------------------------------------------------------------------- tokens
def load_processor(vlm: str | Path, image_size: int):
    """The VLM folder's processor, set for `image_size` px images, each one image (no splitting): its
    `image_seq_len` is the number of tokens the model makes of such an image, (size / patch)^2 / scale^2."""
    from transformers import AutoConfig, AutoProcessor  # heavy: transformers, loaded when a VLM is read

    config = AutoConfig.from_pretrained(vlm)
    processor = AutoProcessor.from_pretrained(vlm)
    processor.image_seq_len = (image_size // config.vision_config.patch_size) ** 2 // config.scale_factor**2
    return processor


def encode(sample: Sample, processor, image_size: int) -> dict[str, torch.Tensor]:
    """One sample as the model's inputs: input_ids (L) = the prompt (each camera's image tokens, then the
    instruction) followed by the caption and the end token; labels (L) = -100 over the prompt, the caption's ids
    after it; pixel_values (N_cameras x 3 x H x W, in [-1, 1] as SigLIP and SmolVLA normalise)."""
    size = {"longest_edge": image_size}
    prompt = processor(
        text=["<image>" * len(sample.images) + sample.prompt],
        images=[sample.images],
        return_tensors="pt",
        images_kwargs={"size": size, "max_image_size": size},
    )
    tokenizer = processor.tokenizer
    caption = tokenizer(" " + sample.caption, add_special_tokens=False, return_tensors="pt").input_ids[0]
    caption = torch.cat([caption, torch.tensor([tokenizer.eos_token_id])])
    ids = prompt.input_ids[0]
    labels = torch.cat([torch.full_like(ids, -100), caption])
    return {"input_ids": torch.cat([ids, caption]), "labels": labels, "pixel_values": prompt.pixel_values[0]}


def collate(items: list[dict[str, torch.Tensor]], pad_id: int) -> dict[str, torch.Tensor]:
    """A batch: input_ids, labels (-100 on padding), attention_mask (B x L_max, padded on the right) and
    pixel_values (B x N_max x 3 x H x W; missing cameras all zeros, which the model skips as padding images)."""
    length = max(len(item["input_ids"]) for item in items)
    cameras = max(len(item["pixel_values"]) for item in items)
    ids = torch.full((len(items), length), pad_id, dtype=torch.long)
    labels = torch.full((len(items), length), -100, dtype=torch.long)
    mask = torch.zeros((len(items), length), dtype=torch.long)
    pixels = torch.zeros((len(items), cameras, *items[0]["pixel_values"].shape[1:]))
    for i, item in enumerate(items):
        n = len(item["input_ids"])
        ids[i, :n], labels[i, :n], mask[i, :n] = item["input_ids"], item["labels"], 1
        pixels[i, : len(item["pixel_values"])] = item["pixel_values"]
    return {"input_ids": ids, "labels": labels, "attention_mask": mask, "pixel_values": pixels}


def shuffled_images(items: list[dict[str, torch.Tensor]], samples: list[Sample]) -> list[dict[str, torch.Tensor]]:
    """Each caption with the images of another frame of its task (the next one of that task, cyclically): the
    control that tells reading the image from knowing the captions' words. Needs two frames per task."""
    by_task: dict[str, list[int]] = {}
    for i, sample in enumerate(samples):
        by_task.setdefault(sample.task, []).append(i)
    out = list(items)
    for indices in by_task.values():
        if len(indices) < 2:
            raise ValueError("shuffled images need at least two held-out frames per task.")
        for i, j in zip(indices, indices[1:] + indices[:1], strict=True):
            out[i] = {**items[i], "pixel_values": items[j]["pixel_values"]}
    return out


# ------------------------------------------------------------------------------------------- training
def caption_loss(model, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, int, int]:
    """(summed token loss over the caption tokens, their count, how many of them the model's argmax predicts):
    the causal-LM cross-entropy, position t predicting token t + 1, only where labels are not -100."""
    logits = model(
        input_ids=batch["input_ids"], attention_mask=batch["attention_mask"], pixel_values=batch["pixel_values"]
    ).logits[:, :-1]
    target = batch["labels"][:, 1:]
    scored = target != -100
    loss = torch.nn.functional.cross_entropy(logits[scored].float(), target[scored], reduction="sum")
    correct = int((logits[scored].argmax(-1) == target[scored]).sum())
    return loss, int(scored.sum()), correct


@torch.no_grad()
def evaluate(model, items: list[dict[str, torch.Tensor]], pad_id: int, batch_size: int = 32) -> dict[str, float]:
    """{"loss": mean caption-token loss (nats), "token_accuracy": share of caption tokens predicted} over `items`."""
    was_training = model.training
    model.eval()
    total, count, correct = 0.0, 0, 0
    for start in range(0, len(items), batch_size):
        loss, n, right = caption_loss(model, collate(items[start : start + batch_size], pad_id))
        total, count, correct = total + float(loss), count + n, correct + right
    model.train(was_training)
    return {"loss": total / count, "token_accuracy": correct / count}


def schedule(step: int, steps: int) -> float:
    """The learning rate's factor at `step`: linear warmup over the first 5% (at least 1 step), then a cosine
    from 1 down to 0.1 at the last step."""
    warmup = max(1, steps // 20)
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, steps - warmup)
    return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress))


def train(model, items: list[dict[str, torch.Tensor]], s: PretrainSettings, pad_id: int) -> list[float]:
    """`s.steps` AdamW steps on batches of `s.batch_size` drawn without replacement (a new permutation of `items`
    each pass, from `s.seed`); returns each step's mean caption-token loss."""
    generator = torch.Generator().manual_seed(s.seed)
    optimizer = torch.optim.AdamW(model.parameters(), lr=s.lr, weight_decay=s.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: schedule(step, s.steps))
    order: list[int] = []
    losses = []
    model.train()
    for _ in range(s.steps):
        if len(order) < s.batch_size:
            order += torch.randperm(len(items), generator=generator).tolist()
        batch, order = [items[i] for i in order[: s.batch_size]], order[s.batch_size :]
        loss, count, _ = caption_loss(model, collate(batch, pad_id))
        loss = loss / count
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        scheduler.step()
        losses.append(loss.item())
    return losses


# ------------------------------------------------------------------------------------------- the whole run
def suite_tasks(suite: str) -> tuple[str, ...]:
    """The tasks of `sim[:<tasks>]` (the one suite whose simulator state this module can caption)."""
    from .suites.sim.tasks import task_names  # the sim suite: loaded when its frames are rendered

    name, _, selection = suite.partition(":")
    if name != "sim":
        raise ValueError(f"pretrain-vlm captions the sim suite's frames from its simulator state; got --suite {suite}.")
    return task_names(selection)


def pretrain_vlm(s: PretrainSettings, out: str | Path, progress: bool = True) -> dict:
    """Collect the frames, pretrain the tiny VLM `s.base` on their captions and save it to `out` as a VLM folder
    (config, weights as model.safetensors, processor and tokenizer files, RECORD_FILE, captions.json); return the
    record: settings, frame counts, train and held-out caption loss and accuracy before and after, seconds."""
    out, started = Path(out), time.perf_counter()
    if s.steps < 1 or s.batch_size < 1 or s.frames < 1 or s.frames_per_episode < 1:
        raise ValueError("steps, batch size, frames and frames per episode must be at least 1.")
    threads = torch.get_num_threads()
    torch.set_num_threads(s.threads or threads)  # and back afterwards: the caller's setting is its own
    try:
        return _pretrain(s, out, started, progress)
    finally:
        torch.set_num_threads(threads)


def _pretrain(s: PretrainSettings, out: Path, started: float, progress: bool) -> dict:
    """`pretrain_vlm`'s work, at the thread count it set."""
    # heavy (transformers; the plugin package loads LeRobot), and the sim suite: loaded when a pretraining runs
    from transformers import AutoModelForImageTextToText

    from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm

    from .suites.sim.env import PRETRAIN_HELDOUT_SEED_BASE, PRETRAIN_SEED_BASE

    tasks, base = suite_tasks(s.suite), ensure_tiny_vlm(s.base)
    say = print if progress else (lambda *_: None)
    train_samples = collect_frames(tasks, s.frames, PRETRAIN_SEED_BASE, s)
    heldout_samples = collect_frames(tasks, s.heldout_frames, PRETRAIN_HELDOUT_SEED_BASE, s)
    frames_seconds = time.perf_counter() - started
    say(f"{len(train_samples)} training and {len(heldout_samples)} held-out frames in {frames_seconds:.0f} s")
    processor = load_processor(base, s.image_size)
    pad_id = processor.tokenizer.pad_token_id
    train_items = [encode(x, processor, s.image_size) for x in train_samples]
    heldout_items = [encode(x, processor, s.image_size) for x in heldout_samples]
    control = shuffled_images(heldout_items, heldout_samples)
    model = AutoModelForImageTextToText.from_pretrained(base, dtype=torch.float32)
    probe = train_items[: len(heldout_items)]  # the training loss measured like the held-out one

    def measure() -> dict:
        return {
            "train": evaluate(model, probe, pad_id),
            "heldout": evaluate(model, heldout_items, pad_id),
            "heldout_shuffled_images": evaluate(model, control, pad_id),
        }

    before = measure()
    say(f"before: {json.dumps(before)}")
    trained = time.perf_counter()
    losses = train(model, train_items, s, pad_id)
    train_seconds = time.perf_counter() - trained
    after = measure()
    say(f"after {s.steps} steps ({train_seconds:.0f} s): {json.dumps(after)}")
    save_vlm(model, base, out)
    window = max(1, min(50, s.steps // 10))
    record = {
        "command": command(s, out),
        "settings": asdict(s),
        "tasks": list(tasks),
        "base_vlm": str(base),
        "frames": {"train": len(train_samples), "heldout": len(heldout_samples)},
        "seeds": {"train_from": PRETRAIN_SEED_BASE, "heldout_from": PRETRAIN_HELDOUT_SEED_BASE},
        "before": before,
        "after": after,
        "training_loss": {
            "first_steps": float(np.mean(losses[:window])),
            "last_steps": float(np.mean(losses[-window:])),
        },
        "training_loss_window": window,
        "seconds": {"frames": frames_seconds, "training": train_seconds, "total": time.perf_counter() - started},
        "machine": machine.describe(),
    }
    (out / RECORD_FILE).write_text(json.dumps(record, indent=2) + "\n")
    captions = [{"task": x.task, "seed": x.seed, "step": x.step, "caption": x.caption} for x in heldout_samples]
    (out / "captions.json").write_text(json.dumps(captions, indent=1) + "\n")
    return record


def command(s: PretrainSettings, out: str | Path) -> str:
    """The `retovla pretrain-vlm` command line that makes this run again."""
    flags = [f"--{name.replace('_', '-')} {value}" for name, value in asdict(s).items()]
    return " ".join(["retovla pretrain-vlm", *flags, f"--out {out}"])


def save_vlm(model, base: Path, out: Path) -> Path:
    """Write `model` and the base folder's processor, tokenizer and spec files to `out` (a VLM folder that
    `transformers` loads and `load_vlm_weights=true` starts a policy from; the weights as model.safetensors)."""
    out.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(out)
    for path in base.iterdir():  # processor, tokenizer and the tiny spec: the base's own, unchanged
        if path.is_file() and path.name not in ("config.json", "model.safetensors"):
            shutil.copy2(path, out / path.name)
    return out


def check_vlm_folder(path: str | Path) -> Path:
    """`path` as an absolute VLM folder a policy can start from (`retovla run --vlm`), or a FileNotFoundError
    naming what is missing and how to make one."""
    folder = Path(path).expanduser().resolve()
    missing = [name for name in VLM_FILES if not (folder / name).is_file()]
    if missing:
        raise FileNotFoundError(
            f"--vlm {path}: {folder} is not a VLM folder with weights (missing {', '.join(missing)}). Make one with "
            f"`retovla pretrain-vlm --suite sim --out {path}`, or give a folder that holds config.json, "
            "model.safetensors and the tokenizer files."
        )
    return folder

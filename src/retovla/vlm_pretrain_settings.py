"""`retovla pretrain-vlm`'s settings (`vlm_pretrain.PretrainSettings`), in a module of their own so that the
`retovla` parser, which shows their defaults, loads no torch (docs/architecture.md)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PretrainSettings:
    suite: str = "sim"  # the sim suite, `sim[:<tasks>]`
    frames: int = 2000  # training frames over all tasks (each: every camera of its task, one caption)
    heldout_frames: int = 250
    frames_per_episode: int = 3  # the start and this many minus one frames part-way through the expert's episode
    max_expert_steps: int = 120  # the latest control step a part-way frame is taken at
    image_size: int = 64
    steps: int = 2000
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 0.01
    seed: int = 0  # the torch seed of the batches' order (the weights start from the tiny VLM's own)
    threads: int = 1  # torch threads (the result depends on it)
    base: str = "tiny"  # the tiny VLM preset the weights start from (`vlm_home.ensure_tiny_vlm`)

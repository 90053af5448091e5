"""Where tiny VLM folders live, so that checkpoints made on them load on any machine.

A SmolVLA/RetoVLA checkpoint records its VLM as `vlm_model_name` (config.json) and as the
tokenizer's `tokenizer_name` (policy_preprocessor.json). For a hub model that is a repo id and
portable; for the offline tiny VLM it is a folder path, which breaks once the checkpoint moves.

The rule: tiny VLMs live at `$RETOVLA_HOME/tiny-vlm/<preset>` (RETOVLA_HOME defaults to
`~/.cache/retovla`). When a recorded path of that shape (`.../tiny-vlm/<preset>`) does not exist,
it is resolved to this machine's stable place and rebuilt there if missing. The build is
deterministic (config and tokenizer; the policy's own weights replace the VLM's), so the checkpoint
behaves identically. Any other missing absolute path (a VLM folder of one's own, such as the tiny VLM
pretrained by `retovla pretrain-vlm`) is an error that names the fix: the checkpoint carries the VLM's weights
but needs the folder's config and tokenizer (and, with `load_vlm_weights=true`, LeRobot reads its weights first).
Other names (hub repo ids, relative paths) are left to `transformers`.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from .tiny_vlm import PRESETS, build_tiny_vlm

TINY_DIR = "tiny-vlm"


def retovla_home() -> Path:
    """`$RETOVLA_HOME`, or `~/.cache/retovla` when unset."""
    return Path(os.environ.get("RETOVLA_HOME") or Path.home() / ".cache" / "retovla")


def tiny_vlm_path(preset: str = "tiny") -> Path:
    """The stable place of a tiny VLM preset on this machine (it may not be built yet)."""
    return retovla_home() / TINY_DIR / preset


def ensure_tiny_vlm(preset: str = "tiny", rebuild: bool = False) -> Path:
    """Build the tiny VLM `preset` at its stable place unless it is there already; return its path."""
    path = tiny_vlm_path(preset)
    if rebuild or not (path / "config.json").is_file() or not (path / "tokenizer.json").is_file():
        tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
        build_tiny_vlm(tmp, preset)
        if path.exists():
            shutil.rmtree(path)
        tmp.rename(path)  # a half-written build never sits at the stable place
    return path


def resolve_vlm_name(name: str) -> str:
    """Map a recorded VLM name to one that loads here (see the module docstring)."""
    path = Path(name)
    if path.exists():
        return name
    if path.parent.name == TINY_DIR and path.name in PRESETS:
        return str(ensure_tiny_vlm(path.name))
    if path.is_absolute():
        raise FileNotFoundError(
            f"The VLM folder {name} (vlm_model_name) is not on this machine. A policy checkpoint carries the VLM's "
            "weights but loads its config and tokenizer (and, with load_vlm_weights=true, first its weights) from "
            "that folder. Copy the folder to this path; or make it again here (a pretrained tiny VLM: the command in "
            "its record retovla_vlm_pretrain.json, `retovla pretrain-vlm ... --out <folder>`); or point "
            "vlm_model_name in the checkpoint's config.json and tokenizer_name in its policy_preprocessor.json at a "
            "folder with the same config and tokenizer (for a pretrained tiny VLM its base, `retovla tiny-vlm` "
            "prints where: the checkpoint's own VLM weights replace the folder's)."
        )
    return name

"""Where tiny VLM folders live, so that checkpoints made on them load on any machine.

A SmolVLA/RetoVLA checkpoint records its VLM as `vlm_model_name` (config.json) and as the
tokenizer's `tokenizer_name` (policy_preprocessor.json). For a hub model that is a repo id and
portable; for the offline tiny VLM it is a folder path, which breaks once the checkpoint moves.

The rule: tiny VLMs live at `$RETOVLA_HOME/tiny-vlm/<preset>` (RETOVLA_HOME defaults to
`~/.cache/retovla`). When a recorded path of that shape (`.../tiny-vlm/<preset>`) does not exist,
it is resolved to this machine's stable place and rebuilt there if missing. The build is
deterministic (config and tokenizer; the policy's own weights replace the VLM's), so the checkpoint
behaves identically. Any other missing path is left to `transformers`, which reports it.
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
    if path.exists() or path.parent.name != TINY_DIR or path.name not in PRESETS:
        return name
    return str(ensure_tiny_vlm(path.name))

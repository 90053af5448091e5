"""The export folder's format tag and file names, and its saved tokenizer as LeRobot's tokenizer step runs it
(the `tokenizers` library): written by writer.py, read by runtime.py; see the package docstring."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tokenizers import Tokenizer

FORMAT = "retovla-onnx/1"
PREFIX_FILE, STEP_FILE, META_FILE = "prefix.onnx", "flow_step.onnx", "policy.json"
STATS_FILE, TOKENIZER_FILE = "normalization.safetensors", "tokenizer.json"
#: the ONNX opset and torch's exporters (writer.py; here, so that `retovla export --help` loads no torch)
OPSET, EXPORTERS = 18, ("torchscript", "dynamo")


def load_tokenizer(path: Path):
    return Tokenizer.from_file(str(path))


def tokenize(tokenizer, info: dict, texts: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """LeRobot's TokenizerProcessorStep with the `tokenizers` library: truncation at max_length, padding to the
    longest prompt (or max_length), on the configured side. -> ids B x T int64, mask B x T bool."""
    tokenizer.no_padding()
    tokenizer.no_truncation()
    if info["truncation"]:
        tokenizer.enable_truncation(max_length=info["max_length"])
    length = info["max_length"] if info["padding"] == "max_length" else None
    tokenizer.enable_padding(
        direction=info["padding_side"], pad_id=info["pad_id"], pad_token=info["pad_token"] or "[PAD]", length=length
    )
    encoded = tokenizer.encode_batch(list(texts))
    ids = np.array([e.ids for e in encoded], dtype=np.int64)
    mask = np.array([e.attention_mask for e in encoded], dtype=bool)
    return ids, mask

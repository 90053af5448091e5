"""RetoVLA's processors: SmolVLA's, with a tokenizer step that finds a moved tiny VLM.

The pipelines are exactly `make_smolvla_pre_post_processors` (the registers need no extra input);
only the tokenizer step is a subclass whose `__post_init__` resolves `tokenizer_name` through
`vlm_home.resolve_vlm_name` before loading, so a saved `policy_preprocessor.json` keeps working
when its checkpoint moves to another folder or machine.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, ProcessorStepRegistry, TokenizerProcessorStep

from .configuration_retovla import RetoVLAConfig
from .vlm_home import resolve_vlm_name


@dataclasses.dataclass
@ProcessorStepRegistry.register(name="retovla_tokenizer_processor")
class RetoVLATokenizerStep(TokenizerProcessorStep):
    """LeRobot's `TokenizerProcessorStep`, resolving a recorded tiny-VLM path before loading."""

    def __post_init__(self):
        if self.tokenizer is None and self.tokenizer_name is not None:
            self.tokenizer_name = resolve_vlm_name(self.tokenizer_name)
        super().__post_init__()


def make_retovla_pre_post_processors(
    config: RetoVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """SmolVLA's pre/post-processor pipelines, with `RetoVLATokenizerStep` as the tokenizer step."""
    preprocessor, postprocessor = make_smolvla_pre_post_processors(config, dataset_stats)
    for i, step in enumerate(preprocessor.steps):
        if type(step) is TokenizerProcessorStep:
            fields = {f.name: getattr(step, f.name) for f in dataclasses.fields(step) if f.init}
            preprocessor.steps[i] = RetoVLATokenizerStep(**fields)
    return preprocessor, postprocessor

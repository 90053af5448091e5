"""RetoVLA's processors: SmolVLA's, with input checks and a tokenizer step that finds a moved tiny VLM.

The pipelines are `make_smolvla_pre_post_processors` (the registers need no extra input) with:
- `RawObservationCheckStep` right after the renaming step (so it sees the policy's key names) and
  before anything of LeRobot's reads a value: a malformed raw observation (a missing camera, a 7-wide
  state for a 4-wide policy, a 0-255 image, no task) is a `BatchError` naming the key, not a
  broadcasting error from the normalizer;
- `ActionCheckStep` at the head of the postprocessor: an action of the wrong width or with NaN is
  refused before the unnormaliser;
- the tokenizer step as a subclass whose `__post_init__` resolves `tokenizer_name` through
  `vlm_home.resolve_vlm_name` before loading, so a saved `policy_preprocessor.json` keeps working
  when its checkpoint moves to another folder or machine.
All three are registered steps, saved in the checkpoint's processor JSON files, so `lerobot-eval`,
record-style loops and `retovla serve` run them too.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors
from lerobot.processor import (
    EnvTransition,
    PolicyAction,
    PolicyActionProcessorStep,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    RenameObservationsProcessorStep,
    TokenizerProcessorStep,
    TransitionKey,
)

from .configuration_retovla import RetoVLAConfig
from .validation import InputSpec, check_action, check_observation
from .vlm_home import resolve_vlm_name


@dataclasses.dataclass
@ProcessorStepRegistry.register(name="retovla_raw_observation_check")
class RawObservationCheckStep(ProcessorStep):
    """Checks a raw observation and its task against what the policy reads (see `validation.check_observation`).

    Fields are the policy's `InputSpec`, as JSON: camera keys, each camera's H x W or None (resized), the
    state width and max_state_dim. Changes nothing.
    """

    cameras: list[str] = dataclasses.field(default_factory=list)
    image_sizes: dict[str, list[int]] | None = None
    state_dim: int | None = None
    max_state_dim: int = 32

    @classmethod
    def from_config(cls, config: RetoVLAConfig) -> RawObservationCheckStep:
        spec = InputSpec.from_config(config)
        sizes = None if spec.image_sizes is None else {k: list(v) for k, v in spec.image_sizes.items()}
        return cls(list(spec.cameras), sizes, spec.state_dim, spec.max_state_dim)

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        spec = InputSpec(tuple(self.cameras), self.image_sizes, self.state_dim, self.max_state_dim)
        task = (transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}).get("task")
        check_observation(transition.get(TransitionKey.OBSERVATION), task, spec)
        return transition

    def get_config(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@dataclasses.dataclass
@ProcessorStepRegistry.register(name="retovla_action_check")
class ActionCheckStep(PolicyActionProcessorStep):
    """Refuses an action the unnormaliser cannot take: not a float tensor of `action_dim` wide, or not finite."""

    action_dim: int = 0

    def action(self, action: PolicyAction) -> PolicyAction:
        check_action(action, self.action_dim)
        return action

    def get_config(self) -> dict[str, Any]:
        return {"action_dim": self.action_dim}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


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
    """SmolVLA's pre/post-processor pipelines with RetoVLA's steps (see the module docstring)."""
    preprocessor, postprocessor = make_smolvla_pre_post_processors(config, dataset_stats)
    for i, step in enumerate(preprocessor.steps):
        if type(step) is TokenizerProcessorStep:
            fields = {f.name: getattr(step, f.name) for f in dataclasses.fields(step) if f.init}
            preprocessor.steps[i] = RetoVLATokenizerStep(**fields)
    renamed = [i for i, step in enumerate(preprocessor.steps) if isinstance(step, RenameObservationsProcessorStep)]
    preprocessor.steps.insert(renamed[0] + 1 if renamed else 0, RawObservationCheckStep.from_config(config))
    if config.action_feature is not None:
        postprocessor.steps.insert(0, ActionCheckStep(action_dim=config.action_feature.shape[-1]))
    return preprocessor, postprocessor

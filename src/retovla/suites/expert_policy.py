"""A suite's scripted expert behind LeRobot's policy interface, to check an evaluation harness itself.

`ExpertPolicy` reads the true object poses from the envs it is bound to (`bind_expert`, once per batch),
never from the observation, so it measures what the harness reports for a known-good controller. Each
suite names its own subclass (`metaworld.evaluation.ScriptedExpertPolicy`, `sim.evaluation.SimExpertPolicy`);
they share one config, `ScriptedExpertConfig`, which is not registered as a policy type: it cannot be trained.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy


@dataclass
class ScriptedExpertConfig(PreTrainedConfig):
    """Config of the scripted-expert policies (not registered as a policy type: it cannot be trained)."""

    device: str | None = "cpu"

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self):
        raise NotImplementedError("the scripted expert is not trained")

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        pass


class ExpertPolicy(PreTrainedPolicy):
    """The scripted experts of the envs in `envs` (each with `expert_action()`), one action per env."""

    config_class = ScriptedExpertConfig
    name = "scripted_expert"

    def __init__(self, config: ScriptedExpertConfig | None = None):
        super().__init__(config or ScriptedExpertConfig())
        self.envs: list = []

    def reset(self) -> None:
        pass

    def get_optim_params(self) -> dict:
        return {}

    def forward(self, batch):
        raise NotImplementedError("the scripted expert is not trained")

    def predict_action_chunk(self, batch, **kwargs) -> torch.Tensor:
        """(n_envs, 1, action_dim): the experts' next actions as a chunk of one."""
        return self.select_action(batch)[:, None]

    def select_action(self, batch, **kwargs) -> torch.Tensor:
        """(n_envs, action_dim): each bound env's expert action, in env order (`batch` is not read)."""
        return torch.from_numpy(np.stack([env.expert_action() for env in self.envs]))


def bind_expert(policy, vec) -> None:
    """Point a scripted expert at the envs of this batch (`vec.envs`, under any wrappers); any other policy
    is left as it is."""
    if isinstance(policy, ExpertPolicy):
        policy.envs = [env.unwrapped for env in vec.envs]

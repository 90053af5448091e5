"""RetoVLA as a LeRobot policy plugin (`--policy.type=retovla`).

LeRobot imports this package at start-up (its distribution name starts with `lerobot_policy_`),
which registers `RetoVLAConfig` under "retovla". The modeling module is imported lazily by
LeRobot's factory (`modeling_retovla.RetoVLAPolicy`, by naming convention).
"""

from .configuration_retovla import RetoVLAConfig
from .processor_retovla import make_retovla_pre_post_processors


def __getattr__(name: str):
    if name == "RetoVLAPolicy":
        from .modeling_retovla import RetoVLAPolicy  # heavy (transformers' SmolVLM): LeRobot imports us at start-up

        return RetoVLAPolicy
    raise AttributeError(name)


__all__ = ["RetoVLAConfig", "RetoVLAPolicy", "make_retovla_pre_post_processors"]

"""LeRobot env plugin of this project: `--env.type=retovla_metaworld | retovla_libero | retovla_toy | retovla_sim`.

LeRobot 0.7's `lerobot-eval`, `lerobot-train` (and its other scripts) import this package at
start-up, before the command line is parsed, because its distribution name starts with
`lerobot_env_`; importing it registers the suites' `EnvConfig` subclasses and their simulator
integrations (`lerobot.sim.integrations.retovla_<suite>`) and does nothing else.
Why a distribution of its own, and what each type builds: `retovla.suites.lerobot_envs`.
"""

from retovla.suites.lerobot_envs import register_env_types

ENV_TYPES: dict[str, type] = register_env_types()

__all__ = ["ENV_TYPES"]

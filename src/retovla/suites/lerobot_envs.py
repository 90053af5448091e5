"""LeRobot env types of the suites: `lerobot-eval --env.type=retovla_<suite>` and `lerobot-train --env.type=...`.

Each suite folder may hold a `lerobot_env.py` that registers a LeRobot `EnvConfig` subclass
(`@EnvConfig.register_subclass("retovla_<suite>")`) and is, at the same time, the LeRobot simulator
integration that config names: the suite's own envs with its fast rendering, image size and cameras, so a
checkpoint trained on the suite's datasets evaluates with stock LeRobot commands and sees the observations
it was trained on.

How LeRobot 0.7 finds them. `lerobot-eval` and `lerobot-train` call `register_third_party_plugins()` in
`main()`, before `parser.wrap` hands the command line to draccus, and that imports every installed
distribution whose name starts with `lerobot_env_` (or `lerobot_policy_`, ...) by that name. This project
therefore ships a second, tiny distribution, `lerobot_env_retovla` (`packages/lerobot_env_retovla/`,
installed editable by `setup.sh`), whose import calls `register_env_types()`. The policy plugin does not do
it: `lerobot_policy_retovla` is the model alone and never imports this toolkit (`retovla`), and env types
are a property of the benchmarks, not of the policy (a stock SmolVLA checkpoint evaluates on them the same
way).

How LeRobot 0.7 builds them. `make_env` no longer calls a config's `create_envs`: it reads the config's
`sim_settings()`, whose `type` names a module `lerobot.sim.integrations.<type>` (`env_fns(task, n_envs,
**kwargs)` -> {group: {task id: [env factory, ...]}}, `canonical_observation(obs)`, optionally
`sim_settings(group, **kwargs)`), and runs each task in a `LocalVectorEnv`: no auto-reset (a finished env
is not stepped until the next rollout, so a batch costs its longest episode and LIBERO uses no init state
up), optionally one worker process per env, observations under LeRobot's keys. LeRobot looks integrations
up by that module name only and has no registry for out-of-tree ones (its EnvHub integration loads a
repository's `env.py` and builds every task's envs to read their factories), so `register_integration`
enters each suite's `lerobot_env` module in `sys.modules` under `lerobot.sim.integrations.retovla_<suite>`.

Importing this module, or a suite's `lerobot_env.py`, loads no simulator: the config classes import
LeRobot's config module only, and the envs are built (MuJoCo, hf-libero configured) by their factories.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys

from lerobot.envs.configs import EnvConfig
from lerobot.sim import LocalVectorEnv, SimSettings

from . import SUITES

#: The module each suite's env type lives in, relative to the suite's package (see `SUITES`).
MODULE = "lerobot_env"
#: The package LeRobot imports a simulator integration from (`SimSettings.type` names the module).
INTEGRATIONS = "lerobot.sim.integrations"


def register_env_types() -> dict[str, type]:
    """Import every suite's `lerobot_env` module (registration is all they do); return {env type: config class}.

    A suite without such a module simply has no LeRobot env type."""
    packages = tuple(target.partition(":")[0] for target in SUITES.values())
    for package in packages:
        if importlib.util.find_spec(f"{package}.{MODULE}") is not None:
            importlib.import_module(f"{package}.{MODULE}")
    known = EnvConfig.get_known_choices()
    return {name: cls for name, cls in known.items() if cls.__module__.startswith(tuple(f"{p}." for p in packages))}


def register_integration(env_type: str, module: str) -> None:
    """Make the (imported) module `module` LeRobot's simulator integration `env_type` in this process.

    Worker processes need nothing: LeRobot sends them the env factories, which unpickle from this project."""
    sys.modules.setdefault(f"{INTEGRATIONS}.{env_type}", sys.modules[module])


def suite_settings(config, control_mode: str = "delta", **kwargs) -> dict:
    """A suite config's `sim_settings()`: its integration (the env type), task, fps, what an action commands
    (`delta`: moves relative to the current pose, as in all the suites) and the integration's `kwargs`."""
    return {"type": config.type, "task": config.task, "fps": config.fps, "control_mode": control_mode, "kwargs": kwargs}


class SuiteVectorEnv(LocalVectorEnv):
    """LeRobot's `LocalVectorEnv` of one task with its envs in reach (`envs`), for the toolkit's own evaluation:
    the scripted experts and the gate trace read privileged state from them. In this process only."""

    @property
    def envs(self) -> list:
        """The task's envs (built now if not yet: their simulators load on the first reset)."""
        if self.use_async_envs:
            raise RuntimeError("the envs of an asynchronous vector env live in worker processes.")
        self._build()
        return list(self._envs)


def vector_env(
    settings: dict, n_envs: int, task_group: str | None = None, task_id: int | None = None, use_async_envs=False
):
    """`n_envs` envs of one task (`task_group` / `task_id`; None: the first) of a suite's `sim_settings()`,
    stepped together by LeRobot's `LocalVectorEnv` (`SuiteVectorEnv`): env j is reset with seed j of the
    rollout's seeds, and a finished env stays finished until the next rollout. In this process, or with
    `use_async_envs` each env in a LeRobot worker process (then `envs` is out of reach: no scripted expert)."""
    register_env_types()  # the integrations, also where the plugin was not imported (the toolkit, workers)
    return SuiteVectorEnv(SimSettings(**settings), n_envs, task_group, task_id, use_async_envs and n_envs > 1)


def parse_cameras(text: str, known: tuple[str, ...], most: int | None = None) -> tuple[str, ...]:
    """`"corner2,topview"` -> ("corner2", "topview"), checked against the suite's cameras (LeRobot's own env
    configs spell camera lists the same way, e.g. LIBERO's `camera_name`)."""
    cameras = tuple(c.strip() for c in str(text).split(",") if c.strip())
    unknown = [c for c in cameras if known and c not in known]
    if not cameras or unknown or (most is not None and len(cameras) > most):
        which = f"{f'at most {most} ' if most else ''}of {', '.join(known)}" if known else "one or more names"
        raise ValueError(f"cameras must be {which} (comma-separated); got {text!r}.")
    if len(set(cameras)) != len(cameras):
        raise ValueError(f"cameras are named twice in {text!r}.")
    return cameras

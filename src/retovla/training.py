"""Runs LeRobot's own training script (`lerobot-train`) on a local dataset with a RetoVLA policy.

Nothing here trains by hand: it builds the `lerobot-train` command line (the same one a user types)
and runs it in a subprocess, so every run is reproducible from the printed command.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

#: Settings that make the tiny offline model train sensibly on 2 CPU cores (see README).
TINY_POLICY_DEFAULTS: dict[str, object] = {
    "device": "cpu",
    "push_to_hub": False,
    # A frozen random VLM is no stand-in for a pretrained one: the tiny default trains everything.
    "train_expert_only": False,
    "freeze_vision_encoder": False,
}


def _cli_value(value: object) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list | tuple):
        return "[" + ",".join(str(v) for v in value) + "]"
    return str(value)


def lerobot_train_command(
    dataset_root: str | Path,
    output_dir: str | Path,
    policy: Mapping[str, object],
    *,
    repo_id: str = "local/retovla_toy",
    steps: int = 100,
    batch_size: int = 8,
    seed: int = 1000,
    save_freq: int | None = None,
    log_freq: int = 10,
    num_workers: int = 0,
    extra: Mapping[str, object] | None = None,
) -> list[str]:
    """The `lerobot-train` argument list; `policy` holds `--policy.*` fields (type included)."""
    args = [
        sys.executable,
        "-m",
        "lerobot.scripts.lerobot_train",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={dataset_root}",
        f"--output_dir={output_dir}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--seed={seed}",
        f"--save_freq={save_freq or steps}",
        f"--log_freq={log_freq}",
        f"--num_workers={num_workers}",
        "--wandb.enable=false",
    ]
    args += [f"--policy.{k}={_cli_value(v)}" for k, v in policy.items()]
    args += [f"--{k}={_cli_value(v)}" for k, v in (extra or {}).items()]
    return args


def run_lerobot_train(
    args: list[str], log_file: str | Path | None = None, env: Mapping[str, str] | None = None
) -> Path:
    """Run `lerobot-train`; return the last checkpoint's `pretrained_model` folder.

    Output goes to `log_file` when given (else it is inherited). Raises RuntimeError with the log's
    tail when training fails.
    """
    full_env = {**os.environ, "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1"), **(env or {})}
    output_dir = next(Path(a.split("=", 1)[1]) for a in args if a.startswith("--output_dir="))
    if log_file is None:
        code = subprocess.run(args, env=full_env).returncode
        tail = ""
    else:
        with open(log_file, "w") as log:
            code = subprocess.run(args, env=full_env, stdout=log, stderr=subprocess.STDOUT).returncode
        tail = "\n".join(Path(log_file).read_text().splitlines()[-30:])
    if code != 0:
        raise RuntimeError(f"lerobot-train failed with exit code {code}:\n{' '.join(args)}\n{tail}")
    return output_dir / "checkpoints" / "last" / "pretrained_model"

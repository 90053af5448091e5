"""Runs LeRobot's own training script (`lerobot-train`) on a local dataset with a RetoVLA policy.

Nothing here trains by hand: it builds the `lerobot-train` command line and runs it in a subprocess, so every
run is reproducible from the printed command. The script is started as `python -m retovla.frame_cache`:
LeRobot's `lerobot-train` with every frame decoded once (`retovla.frame_cache`), whose batches are LeRobot's
bit for bit, so `lerobot-train` with the same arguments (and thread count) is the same run.
"""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

#: Settings that make the tiny offline model train sensibly on 2 CPU cores (see README).
TINY_POLICY_DEFAULTS: dict[str, object] = {
    "device": "cpu",
    "push_to_hub": False,
    # A frozen random VLM is no stand-in for a pretrained one: the tiny default trains everything.
    "train_expert_only": False,
    "freeze_vision_encoder": False,
}


#: The module the commands start: lerobot-train with the frame cache (`RUNNERS`: either gives the same run).
TRAIN_MODULE = "retovla.frame_cache"
RUNNERS = (TRAIN_MODULE, "lerobot.scripts.lerobot_train")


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
        TRAIN_MODULE,
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={dataset_root}",
        f"--output_dir={output_dir}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--seed={seed}",
        f"--save_freq={save_freq or steps}",
        f"--log_freq={log_freq}",
        f"--num_workers={num_workers}",
        # LeRobot 0.7 tracks runs with Trackio (on by default, synced to a Hub Space): off, so nothing is
        # logged online and nothing needs a network; the log file has every logged step
        "--trackio.enable=false",
    ]
    args += [f"--policy.{k}={_cli_value(v)}" for k, v in policy.items()]
    args += [f"--{k}={_cli_value(v)}" for k, v in (extra or {}).items()]
    return args


#: A lerobot-train log line of one logged step (the progress bar and the report's curves read these).
LOG_LINE = r" step:\S+ smpl:"


def launcher(gpus: int = 1) -> list[str]:
    """How lerobot-train is started: this Python, or for `gpus` > 1 LeRobot 0.7's distributed launch, torchrun
    (`lerobot.distributed`: one process per GPU, data parallel; `--parallelism.*` for FSDP2/HSDP). With
    `--policy.device=cpu` the same launch runs that many CPU processes over gloo."""
    if gpus > 1:
        return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={gpus}"]
    return [sys.executable]


@dataclass(frozen=True)
class Progress:
    """A progress bar of a run: its total steps, the log frequency, a label and the steps already done."""

    total: int
    log_freq: int
    desc: str
    done: int = 0


def run_lerobot_train(
    args: list[str],
    log_file: str | Path | None = None,
    env: Mapping[str, str] | None = None,
    progress: Progress | None = None,
) -> Path | None:
    """Run `lerobot-train` (the one runner of this project); return the last checkpoint's `pretrained_model`
    folder (None for a `--config_path` resume, whose output folder is in its config).

    Output goes to `log_file` when given (else it is inherited); with `progress`, a bar (with ETA) follows
    the log. Raises RuntimeError with the log's tail when training fails; Ctrl-C stops the run.
    """
    full_env = {**os.environ, "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1"), **(env or {})}
    output = next((Path(a.split("=", 1)[1]) for a in args if a.startswith("--output_dir=")), None)
    with open(log_file, "w") if log_file is not None else contextlib.nullcontext() as log:
        proc = subprocess.Popen(args, env=full_env, stdout=log, stderr=subprocess.STDOUT if log else None)
        code = _follow(proc, log_file, progress)
    if code != 0:
        tail = "" if log_file is None else "\n".join(Path(log_file).read_text(errors="ignore").splitlines()[-30:])
        raise RuntimeError(f"lerobot-train failed with exit code {code}:\n{' '.join(args)}\n{tail}")
    return None if output is None else output / "checkpoints" / "last" / "pretrained_model"


def _follow(proc: subprocess.Popen, log_file: str | Path | None, progress: Progress | None) -> int:
    """Wait for `proc`, moving the progress bar as the log shows steps; return its exit code."""
    if progress is None or log_file is None:
        try:
            return proc.wait()
        except KeyboardInterrupt:
            proc.terminate()
            proc.wait()
            raise
    from tqdm import tqdm  # 0.2 s: loaded when a training is followed, not with the parser

    bar = tqdm(total=progress.total, initial=progress.done, desc=progress.desc, unit="step")
    try:
        while proc.poll() is None:
            time.sleep(1.0)
            seen = len(re.findall(LOG_LINE, Path(log_file).read_text(errors="ignore")))
            bar.n = min(progress.total, progress.done + seen * progress.log_freq)
            bar.refresh()
    except KeyboardInterrupt:
        proc.terminate()
        proc.wait()
        raise
    finally:
        bar.close()
    return proc.returncode

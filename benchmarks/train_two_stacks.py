"""The main job's training command on two (or more) installed stacks, side by side: steps/s, data_s, updt_s.

    .venv/bin/python benchmarks/train_two_stacks.py --data runs/main/data/metaworld_spatial \
        --stack new=.venv/bin/python --stack old=/path/to/venv061/bin/python:/path/to/checkout061/src \
        --steps 300 --reps 3 --out runs/bench/train_two_stacks.json

Each `--stack LABEL=PYTHON[:PYTHONPATH]` is a Python with LeRobot and this plugin installed (PYTHONPATH puts a
checkout of the project first, e.g. an older commit for an older LeRobot). Every run is the same lerobot-train
command, built by this checkout (`experiment.policy_fields`: RetoVLA K = 2 on the tiny VLM, batch 16,
`--num_workers=0`), on the same dataset folder, with the stack's own switch for online logging turned off
(`--wandb.enable` before LeRobot 0.7, `--trackio.enable` from 0.7). Stacks alternate within each repetition.
From lerobot-train's own log windows (averages over `--log-freq`
steps, the first window dropped: start-up) it reports per stack the median over repetitions of steps/s
(1 / step_s), data_s (with the preprocessor, as 0.6 counts it) and updt_s, their min and max, and the wall
time of the whole command. Run it on an
otherwise idle machine; the JSON names it (`retovla.machine`) and every stack's versions.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm
from retovla import machine
from retovla.experiment import ExperimentSettings, policy_fields
from retovla.training import lerobot_train_command

os.environ.setdefault("HF_HUB_OFFLINE", "1")
#: A logged window of lerobot-train: 0.7 prints data_s prep_s updt_s step_s; 0.6 data_s (preprocessor included)
#: and updt_s, with step_s = data_s + updt_s.
WINDOW = re.compile(r" step:\S+ smpl:.*")
FIELD = re.compile(r"(data_s|prep_s|updt_s|step_s):([\d.]+)")
VERSIONS = "import importlib.metadata as m, json; print(json.dumps({p: m.version(p) for p in ('lerobot', 'torch')}))"


def stack(spec: str) -> tuple[str, str, dict[str, str]]:
    """LABEL=PYTHON[:PYTHONPATH] -> (label, python, environment)."""
    label, _, rest = spec.partition("=")
    python, _, path = rest.partition(":")
    env = {**os.environ, **({"PYTHONPATH": path} if path else {})}
    return label, python, env


def command(python: str, data: Path, out: Path, steps: int, log_freq: int, lerobot: str) -> list[str]:
    """The main job's lerobot-train command for RetoVLA K = 2 (`experiment.policy_fields`), for `steps` steps."""
    s = ExperimentSettings(steps=steps)
    args = lerobot_train_command(
        data,
        out,
        policy_fields(s, ensure_tiny_vlm(), 2),
        repo_id="local/retovla_metaworld",
        steps=steps,
        batch_size=s.batch_size,
        log_freq=log_freq,
        num_workers=s.num_workers,
    )
    if int(lerobot.split(".")[1]) < 7:  # LeRobot before 0.7 logs to wandb
        args = ["--wandb.enable=false" if a == "--trackio.enable=false" else a for a in args]
    return [python, *args[1:]]


def one_run(cmd: list[str], env: dict) -> dict:
    start = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"lerobot-train failed:\n{' '.join(cmd)}\n{(done.stdout + done.stderr)[-3000:]}")
    windows = [
        dict((k, float(v)) for k, v in FIELD.findall(line)) for line in WINDOW.findall(done.stdout + done.stderr)
    ]
    windows = windows[1:]  # the first window holds the start-up
    if not windows:
        raise RuntimeError(f"no log windows after the first in:\n{(done.stdout + done.stderr)[-2000:]}")
    data_s = statistics.mean(w["data_s"] + w.get("prep_s", 0.0) for w in windows)  # as 0.6 counts it
    updt_s = statistics.mean(w["updt_s"] for w in windows)
    step_s = statistics.mean(w.get("step_s", w["data_s"] + w["updt_s"]) for w in windows)
    return {"steps_per_s": 1 / step_s, "data_s": data_s, "updt_s": updt_s, "wall_s": wall}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="a LeRobotDataset folder (the main job's data)")
    parser.add_argument("--stack", action="append", required=True, help="LABEL=PYTHON[:PYTHONPATH], twice or more")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--log-freq", type=int, default=50)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = parser.parse_args()
    stacks = [stack(s) for s in args.stack]
    versions = {
        label: json.loads(subprocess.run([py, "-c", VERSIONS], env=env, capture_output=True, text=True).stdout)
        for label, py, env in stacks
    }
    print(f"Machine: {machine.describe()}; stacks: {versions}")
    runs: dict[str, list[dict]] = {label: [] for label, _, _ in stacks}
    with tempfile.TemporaryDirectory(prefix="two-stacks-") as tmp:
        for rep in range(args.reps):
            for label, python, env in stacks:
                out = Path(tmp) / f"{label}-{rep}"
                cmd = command(python, args.data, out, args.steps, args.log_freq, versions[label]["lerobot"])
                runs[label].append(one_run(cmd, env) | {"command": " ".join(cmd)})
                print(f"rep {rep} {label}: {runs[label][-1]['steps_per_s']:.2f} steps/s", flush=True)
    print("| stack | lerobot | torch | steps/s median [min, max] | data_s | updt_s | wall s |")
    print("|---|---|---|---|---|---|---|")
    summary = {}
    for label, rs in runs.items():
        spread = {
            k: [min(r[k] for r in rs), statistics.median(r[k] for r in rs), max(r[k] for r in rs)]
            for k in rs[0]
            if k != "command"
        }
        summary[label] = {"versions": versions[label], "min_median_max": spread, "runs": rs}
        sps = spread["steps_per_s"]
        print(
            f"| {label} | {versions[label]['lerobot']} | {versions[label]['torch']} | {sps[1]:.2f} [{sps[0]:.2f}, "
            f"{sps[2]:.2f}] | {spread['data_s'][1]:.3f} | {spread['updt_s'][1]:.3f} | {spread['wall_s'][1]:.0f} |"
        )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        payload = {"machine": machine.describe(), "cpu": machine.cpu(), "steps": args.steps, "reps": args.reps}
        args.out.write_text(
            json.dumps(
                payload
                | {
                    "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                    "python": sys.executable,
                    "stacks": summary,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()

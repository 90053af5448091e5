"""The main job's training, as it is and as candidates, side by side: steps/s, data_s, updt_s, peak memory.

    .venv/bin/python benchmarks/train_throughput.py --data metaworld --steps 300 --reps 3 \
        --candidate today=runner=lerobot --candidate cache=runner=frame-cache \
        --out runs/bench/train_throughput_metaworld.json
    .venv/bin/python benchmarks/train_throughput.py --data-root DATA --loader-batches 300   # the loaders alone

Data: `--data metaworld` or `sim` builds the main job's default demonstrations of that suite once
(`metaworld:spatial`: 1 camera; `sim`, the paper's five tasks: 3 cameras; 10 per task at 64 px, noise 0.1),
`--data-root` reuses such a folder. Every run is the main job's lerobot-train command (`experiment.policy_fields`:
RetoVLA K = `--registers` on the tiny VLM, batch 16, the default settings) for `--steps` steps.

A candidate is `LABEL=KEY=VALUE[,KEY=VALUE...]`:
  runner=lerobot|frame-cache   LeRobot's `lerobot.scripts.lerobot_train`, or `retovla.frame_cache` (the same
                               script with every frame decoded once; identical batches)
  python=PATH[:PYTHONPATH]     another installed stack (e.g. a LeRobot 0.6.1 venv and a checkout of its commit)
  threads=N                    OMP_NUM_THREADS of each run (torch's intra-op threads)
  concurrent=N                 N identical runs started together (the cores split between them); `steps/s`
                               is then per run and `job steps/s` their sum
  workers=N, persistent=BOOL   `--num_workers`, `--persistent_workers` (LeRobot 0.7's loader settings)
Candidates alternate within each repetition. From lerobot-train's own log windows (averages over `--log-freq`
steps; the first window dropped: start-up; the frame cache's fill comes before the first step) it reports
per candidate min/median/max over repetitions of: steps/s (1 / step_s), data_s (LeRobot 0.6 counts the
preprocessor in it; 0.7 logs it apart as prep_s), updt_s, data_s / updt_s, peak resident memory of a run
(`wait4`'s ru_maxrss: its largest process) and the wall time of the whole command. Run it alone: the host has
2 cores and anything else running shifts every figure. The JSON names the machine (`retovla.machine`) and
every candidate's stack.
"""

from __future__ import annotations

import argparse
import itertools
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
from retovla import machine, training
from retovla.experiment import ExperimentSettings, policy_fields
from retovla.training import lerobot_train_command

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
WINDOW = re.compile(r" step:\S+ smpl:.*")
FIELD = re.compile(r"(data_s|prep_s|updt_s|step_s):([\d.]+)")
VERSIONS = "import importlib.metadata as m, json; print(json.dumps({p: m.version(p) for p in ('lerobot', 'torch')}))"
RUNNERS = {"lerobot": training.RUNNERS[1], "frame-cache": training.TRAIN_MODULE}
SUITES = {"metaworld": "metaworld:spatial", "sim": "sim"}


def candidate(spec: str) -> dict:
    """LABEL=KEY=VALUE,... -> {"label", "runner", "python", "env", "concurrent", "extra"} (see the module doc)."""
    label, _, rest = spec.partition("=")
    fields = dict(item.split("=", 1) for item in rest.split(",") if item)
    unknown = set(fields) - {"runner", "python", "threads", "concurrent", "workers", "persistent"}
    if not label or unknown or fields.get("runner", "lerobot") not in RUNNERS:
        raise SystemExit(f"--candidate {spec!r}: expected LABEL=runner=lerobot|frame-cache[,python=..,threads=..,...]")
    python, _, path = fields.get("python", sys.executable).partition(":")
    env = {**os.environ, **({"PYTHONPATH": path} if path else {})}
    if "threads" in fields:
        env["OMP_NUM_THREADS"] = fields["threads"]
    extra = {"num_workers": fields.get("workers", "0")}
    if "persistent" in fields:
        extra["persistent_workers"] = fields["persistent"]
    return {
        "label": label,
        "runner": RUNNERS[fields.get("runner", "lerobot")],
        "python": python,
        "env": env,
        "concurrent": int(fields.get("concurrent", 1)),
        "extra": extra,
        "spec": rest,
    }


def build_data(kind: str, root: Path) -> Path:
    from retovla.suites import DataBudget, get_suite

    get_suite(SUITES[kind]).build_data(root, DataBudget(episodes_per_task=10, image_size=64, action_noise=0.1))
    return root


def command(c: dict, version: str, data: Path, out: Path, steps: int, log_freq: int, k: int) -> list[str]:
    """The main job's lerobot-train command for candidate `c` (its runner, loader settings, Python)."""
    s = ExperimentSettings(steps=steps)
    args = lerobot_train_command(
        data, out, policy_fields(s, ensure_tiny_vlm(), k), repo_id="local/retovla_bench", steps=steps,
        batch_size=s.batch_size, log_freq=log_freq, num_workers=int(c["extra"]["num_workers"]),
        extra={k: v for k, v in c["extra"].items() if k != "num_workers"},
    )  # fmt: skip
    if int(version.split(".")[1]) < 7:  # LeRobot before 0.7 logs to wandb
        args = ["--wandb.enable=false" if a == "--trackio.enable=false" else a for a in args]
    return [c["python"], "-m", c["runner"], *args[3:]]


def summarise(log: str) -> dict:
    """steps/s, data_s, prep_s, updt_s of the log's windows after the first."""
    windows = [dict((k, float(v)) for k, v in FIELD.findall(line)) for line in WINDOW.findall(log)][1:]
    if not windows:
        raise RuntimeError(f"no log windows after the first in:\n{log[-2000:]}")
    step_s = statistics.mean(w.get("step_s", w["data_s"] + w["updt_s"]) for w in windows)
    row = {"steps_per_s": 1 / step_s}
    row |= {key: statistics.mean(w.get(key, 0.0) for w in windows) for key in ("data_s", "prep_s", "updt_s")}
    return row | {"data_over_updt": row["data_s"] / row["updt_s"]}


def one_round(cmds: list[list[str]], env: dict, logs: list[Path]) -> list[dict]:
    """Start `cmds` together; wait for each with wait4 (its peak RSS); return each run's figures."""
    start = time.perf_counter()
    procs = []
    for cmd, log in zip(cmds, logs, strict=True):
        with open(log, "w") as f:
            procs.append(subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT))
    rows = []
    for proc, log, cmd in zip(procs, logs, cmds, strict=True):
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        text = log.read_text(errors="ignore")
        if proc.returncode != 0:
            raise RuntimeError(f"lerobot-train failed:\n{' '.join(cmd)}\n{text[-3000:]}")
        rows.append(summarise(text) | {"peak_rss_gib": usage.ru_maxrss / 2**20, "command": " ".join(cmd)})
    wall = time.perf_counter() - start
    return [r | {"wall_s": wall} for r in rows]


def repetition(runs: list[dict]) -> dict:
    """One repetition of a candidate from its concurrent runs: their means, and job steps/s = their sum."""
    keys = [k for k in runs[0] if k != "command"]
    return {k: statistics.mean(r[k] for r in runs) for k in keys} | {
        "job_steps_per_s": sum(r["steps_per_s"] for r in runs)
    }


def spread(values: list[float]) -> list[float]:
    return [min(values), statistics.median(values), max(values)]


def report(payload: dict, baseline: str | None = None) -> str:
    """The markdown table of a record: per candidate min [median] max over repetitions, and the per-repetition
    ratios of steps/s and job steps/s to `baseline`'s (default: the first candidate)."""
    cands = payload["candidates"]
    baseline = baseline or next(iter(cands))
    reps = {label: [repetition(r) for r in c["repetitions"]] for label, c in cands.items()}
    lines = [
        f"{payload['data']}, K={payload['registers']}, {payload['steps']} steps, {payload['date']}",
        f"{payload['machine']}",
        f"min / median / max over {payload['reps']} repetitions; ratios per repetition against {baseline}",
        "",
        "| candidate | spec | steps/s | x | job steps/s | x | data_s | prep_s | updt_s | data/updt | peak GiB |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, rows in reps.items():
        cells = [label, cands[label]["spec"]]
        for key in ("steps_per_s", "job_steps_per_s"):
            cells.append("{:.2f} / {:.2f} / {:.2f}".format(*spread([r[key] for r in rows])))
            ratio = [r[key] / b[key] for r, b in zip(rows, reps[baseline], strict=True)]
            cells.append("{:.2f} / {:.2f} / {:.2f}".format(*spread(ratio)))
        keys = ("data_s", "prep_s", "updt_s", "data_over_updt", "peak_rss_gib")
        cells += [f"{statistics.median(r[k] for r in rows):.3f}" for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def loader(root: Path, batches: int, chunk: int = 10, seed: int = 1000) -> dict:
    """LeRobot's loader against the frame cache on `root`, as lerobot-train builds them for the main job (batch
    16, the action chunk as delta window, the sampler and generator of `seed`, no workers, epoch after epoch): ms
    per batch of each (median of 5 passes over `batches` batches) and whether all `batches` batches are equal bit
    for bit, keys and order included."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.sampler import EpisodeAwareSampler
    from lerobot.utils.utils import cycle

    from retovla.frame_cache import cache_frames

    def make() -> LeRobotDataset:
        fps = LeRobotDataset("local/retovla_bench", root=root).meta.fps
        deltas = {"action": [i / fps for i in range(chunk)]}
        return LeRobotDataset("local/retovla_bench", root=root, delta_timestamps=deltas, return_uint8=True)

    def batches_of(ds):
        """The loader's first `batches` batches, epoch after epoch, as lerobot-train's `cycle` gives them."""
        sampler = EpisodeAwareSampler(
            ds.meta.episodes["dataset_from_index"], ds.meta.episodes["dataset_to_index"], shuffle=True, seed=seed
        )
        loader = torch.utils.data.DataLoader(
            ds, batch_size=16, sampler=sampler, generator=torch.Generator().manual_seed(seed)
        )
        yield from itertools.islice(cycle(loader), batches)

    theirs, start = make(), time.perf_counter()
    ours, fill_s = cache_frames(make()), time.perf_counter() - start
    equal = all(
        list(a) == list(b) and all(torch.equal(a[k], b[k]) if torch.is_tensor(a[k]) else a[k] == b[k] for k in a)
        for a, b in zip(batches_of(ours), batches_of(theirs), strict=True)
    )
    timing = {}
    for name, ds in (("lerobot", theirs), ("frame_cache", ours)):
        passes = []
        for _ in range(5):
            start = time.perf_counter()
            for _ in batches_of(ds):
                pass
            passes.append((time.perf_counter() - start) / batches * 1e3)
        timing[f"{name}_ms_per_batch"] = statistics.median(passes)
    return {"batches": batches, "bit_equal": equal, "fill_s": fill_s, **timing}


def measure(args, cands: list[dict], versions: dict, tmp: Path) -> dict[str, list[list[dict]]]:
    """{label: [the runs of each repetition]}, candidates alternating within each repetition."""
    data = args.data_root or build_data(args.data, tmp / "data")
    runs: dict[str, list[list[dict]]] = {c["label"]: [] for c in cands}
    for rep in range(args.reps):
        for c in cands:
            outs = [tmp / f"{c['label']}-{rep}-{i}" for i in range(c["concurrent"])]
            version = versions[c["label"]]["lerobot"]
            cmds = [command(c, version, data, o, args.steps, args.log_freq, args.registers) for o in outs]
            runs[c["label"]].append(one_round(cmds, c["env"], [o.with_suffix(".log") for o in outs]))
            print(f"rep {rep} {c['label']}: {repetition(runs[c['label']][-1])['job_steps_per_s']:.2f} job steps/s")
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", choices=sorted(SUITES), default="metaworld", help="the suite whose data to build")
    parser.add_argument("--data-root", type=Path, default=None, help="an existing dataset folder (skips building)")
    parser.add_argument("--candidate", action="append", default=[], help="LABEL=KEY=VALUE,... (module doc)")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--log-freq", type=int, default=50)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--registers", type=int, default=2, help="K of the trained policy (0: SmolVLA)")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    parser.add_argument("--report", type=Path, default=None, help="print the table of a record; measure nothing")
    parser.add_argument("--baseline", default=None, help="the candidate the ratios are to (default: the first)")
    parser.add_argument(
        "--loader-batches", type=int, default=0, help="N > 0: compare LeRobot's loader and the frame cache alone "
        "on N batches of --data-root (bit for bit, ms per batch); no training",
    )  # fmt: skip
    args = parser.parse_args()
    if args.report is not None:
        print(report(json.loads(args.report.read_text()), args.baseline))
        return
    if args.loader_batches:
        result = {"machine": machine.describe(), "cpu": machine.cpu(), "date": time.strftime("%Y-%m-%d %H:%M UTC")}
        result |= {"data": str(args.data_root)} | loader(args.data_root, args.loader_batches)
        print(json.dumps(result, indent=2))
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(result, indent=2))
        return
    if not args.candidate:
        parser.error("give at least one --candidate (or --report RECORD)")
    cands = [candidate(s) for s in args.candidate]
    versions = {
        c["label"]: json.loads(subprocess.run([c["python"], "-c", VERSIONS], env=c["env"], capture_output=True).stdout)
        for c in cands
    }
    print(f"Machine: {machine.describe()}; stacks: {versions}", flush=True)
    with tempfile.TemporaryDirectory(prefix="train-throughput-") as tmp:
        runs = measure(args, cands, versions, Path(tmp))
    payload = {"machine": machine.describe(), "cpu": machine.cpu(), "date": time.strftime("%Y-%m-%d %H:%M UTC")}
    payload |= {"data": str(args.data_root or args.data), "registers": args.registers, "steps": args.steps}
    payload |= {"log_freq": args.log_freq, "reps": args.reps}
    payload["candidates"] = {
        c["label"]: {"spec": c["spec"], "versions": versions[c["label"]], "repetitions": runs[c["label"]]}
        for c in cands
    }
    print("\n" + report(payload, args.baseline))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(payload, indent=2))


if __name__ == "__main__":
    main()

"""The main job: SmolVLA (K=0) vs RetoVLA (K=2) on an offline benchmark, end to end.

Benchmarks: the Meta-World spatial suite (`benchmark="metaworld"`, the default preset) or
LIBERO-Spatial with scripted demonstrations (`benchmark="libero"`, the `libero` preset), evaluated
on LIBERO's fixed init states.

Phases, each a folder under `out/` that is reused when it was finished with the same settings:

  data/<key>/                 scripted-expert demonstrations (LeRobotDataset)    retovla_generation.json = done
  train/seed<s>/k<K>/         lerobot-train output (checkpoints every steps/4)   done.json = done
  eval/seed<s>/k<K>.json      closed-loop episodes on the held-out seeds         the file = done
  report/                     report.md, plots, config.json, commands.txt        always rewritten

An interrupted training (Ctrl-C, kill) resumes from its last checkpoint with LeRobot's own
`--resume=true`; `fresh=True` redoes everything.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from tqdm import tqdm

from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm

from .sim.metaworld import EnvSettings, suite_tasks
from .training import TINY_POLICY_DEFAULTS, lerobot_train_command


@dataclass
class ExperimentSettings:
    benchmark: str = "metaworld"  # or "libero"
    suite: str = "spatial"  # Meta-World suite or tasks; for LIBERO a suite name (libero_spatial, ...)
    libero_tasks: tuple[int, ...] | None = None  # LIBERO task indices (None: all 10)
    fast_render: bool = True  # LIBERO: no multisampling/reflections, for demos and evaluation alike
    cameras: tuple[str, ...] = ("corner2",)
    image_size: int = 64
    episodes_per_task: int = 10  # training demonstrations per task
    episode_length: int = 150
    action_noise: float = 0.1
    steps: int = 2000
    batch_size: int = 16
    lr: float = 5e-4
    chunk_size: int = 10
    n_action_steps: int = 5
    eval_episodes: int = 10  # held-out episodes per task
    eval_episode_length: int | None = None  # None: episode_length
    seeds: tuple[int, ...] = (0,)
    registers: tuple[int, ...] = (0, 2)
    register_layers: str = "last"
    device: str = "cpu"
    gpus: int = 1  # > 1: multi-GPU through accelerate launch
    num_workers: int = 0
    policy_extra: dict = field(default_factory=dict)

    def env(self) -> EnvSettings:
        return EnvSettings(cameras=tuple(self.cameras), image_size=self.image_size, episode_length=self.episode_length)


#: Named budgets. "default" fits 20 minutes on 2 CPU cores; "stats" is the statistically meaningful
#: run (3 training seeds, 50 held-out episodes per task); "minimal" is for tests.
PRESETS: dict[str, dict] = {
    "default": {},
    "stats": {"seeds": (0, 1, 2), "eval_episodes": 50, "episodes_per_task": 20, "steps": 4000},
    # LIBERO-Spatial, all 10 tasks: 10 scripted demos per task at 64 px, evaluation on init states 0-1
    "libero": {
        "benchmark": "libero",
        "suite": "libero_spatial",
        "episodes_per_task": 10,
        "action_noise": 0.0,
        "steps": 2000,
        "eval_episodes": 2,
        "eval_episode_length": 280,
    },
    "libero-stats": {
        "benchmark": "libero",
        "suite": "libero_spatial",
        "episodes_per_task": 20,
        "action_noise": 0.0,
        "steps": 6000,
        "eval_episodes": 50,
        "eval_episode_length": 280,
        "seeds": (0, 1, 2),
    },
    "libero-minimal": {
        "benchmark": "libero",
        "suite": "libero_spatial",
        "libero_tasks": (0,),
        "episodes_per_task": 1,
        "action_noise": 0.0,
        "steps": 2,
        "batch_size": 2,
        "eval_episodes": 1,
        "eval_episode_length": 5,
        "chunk_size": 4,
        "n_action_steps": 4,
    },
    "minimal": {
        "suite": "button-press-topdown-v3",
        "episodes_per_task": 1,
        "episode_length": 100,
        "steps": 4,
        "batch_size": 2,
        "eval_episodes": 2,
        "eval_episode_length": 10,
        "chunk_size": 4,
        "n_action_steps": 4,
    },
}


def preset(name: str, **overrides) -> ExperimentSettings:
    if name not in PRESETS:
        raise ValueError(f"Unknown preset {name!r}; choose one of {sorted(PRESETS)}.")
    s = replace(ExperimentSettings(**PRESETS[name]), **overrides)
    if s.benchmark not in ("metaworld", "libero"):
        raise ValueError(f"Unknown benchmark {s.benchmark!r}; choose metaworld or libero.")
    return s


def task_names(s: ExperimentSettings) -> list[str]:
    """The report's task names: Meta-World task names, or `<libero suite>/<task index>`."""
    if s.benchmark == "libero":
        from .sim.libero import check_suite

        check_suite(s.suite)
        return [f"{s.suite}/{t}" for t in (s.libero_tasks if s.libero_tasks is not None else range(10))]
    return list(suite_tasks(s.suite))


def _key(payload: dict) -> str:
    return hashlib.sha1(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:10]


# ------------------------------------------------------------------------------------------- phases
def build_data(s: ExperimentSettings, out: Path, fresh: bool = False) -> Path:
    if s.benchmark == "libero":
        return _build_libero_data(s, out, fresh)
    from .sim.demos import META_FILE, generate_dataset

    spec = {
        k: getattr(s, k)
        for k in ("suite", "cameras", "image_size", "episodes_per_task", "episode_length", "action_noise")
    }
    root = out / "data" / f"mw_{_key(spec)}"
    if (root / META_FILE).is_file() and not fresh:
        return root
    shutil.rmtree(root, ignore_errors=True)  # an unfinished generation is redone
    generate_dataset(root, suite_tasks(s.suite), s.episodes_per_task, s.env(), s.action_noise)
    return root


def _build_libero_data(s: ExperimentSettings, out: Path, fresh: bool) -> Path:
    from .sim.libero_demos import META_FILE, LiberoDemoSettings, generate_libero_dataset

    settings = LiberoDemoSettings(
        suite=s.suite,
        task_ids=None if s.libero_tasks is None else list(s.libero_tasks),
        episodes=s.episodes_per_task,
        image_size=s.image_size,
        fast_render=s.fast_render,
        action_noise=s.action_noise,
    )
    root = out / "data" / f"libero_{_key(asdict(settings))}"
    if (root / META_FILE).is_file() and not fresh:
        return root
    shutil.rmtree(root, ignore_errors=True)  # an unfinished generation is redone
    generate_libero_dataset(root, settings)
    return root


def policy_fields(s: ExperimentSettings, vlm: Path, k: int) -> dict:
    return {
        "type": "retovla",
        "vlm_model_name": str(vlm),
        "resize_imgs_with_padding": [s.image_size, s.image_size],
        "num_register_tokens": k,
        "register_layers": s.register_layers,
        "chunk_size": s.chunk_size,
        "n_action_steps": s.n_action_steps,
        "optimizer_lr": s.lr,
        "scheduler_warmup_steps": max(1, s.steps // 20),
        "scheduler_decay_steps": s.steps,
        **TINY_POLICY_DEFAULTS,
        "device": s.device,
        **s.policy_extra,
    }


def _launcher(s: ExperimentSettings) -> list[str]:
    if s.gpus > 1:
        return [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", f"--num_processes={s.gpus}"]
    return [sys.executable]


def _follow(proc: subprocess.Popen, log: Path, total: int, log_freq: int, desc: str, done_steps: int = 0) -> int:
    """Show a progress bar (with ETA) of a lerobot-train run by reading its log; return its exit code."""
    bar = tqdm(total=total, initial=done_steps, desc=desc, unit="step")
    try:
        while proc.poll() is None:
            time.sleep(1.0)
            seen = len(re.findall(r" step:\S+ smpl:", log.read_text(errors="ignore"))) if log.is_file() else 0
            bar.n = min(total, done_steps + seen * log_freq)
            bar.refresh()
    except KeyboardInterrupt:
        proc.terminate()
        proc.wait()
        raise
    finally:
        bar.close()
    return proc.returncode


def train(s: ExperimentSettings, data: Path, vlm: Path, seed: int, k: int, out: Path, fresh: bool = False) -> dict:
    run = out / "train" / f"seed{seed}" / f"k{k}"
    log_freq = max(1, min(50, s.steps // 20))
    args = lerobot_train_command(
        data,
        run / "lerobot",
        policy_fields(s, vlm, k),
        repo_id=f"local/retovla_{s.benchmark}",
        steps=s.steps,
        batch_size=s.batch_size,
        seed=1000 + seed,
        save_freq=max(1, s.steps // 4),
        log_freq=log_freq,
        num_workers=s.num_workers,
    )
    entry = _launcher(s) + args[1:3]  # [python | accelerate launch ...] -m lerobot.scripts.lerobot_train
    args = entry + args[3:]
    done = run / "done.json"
    if done.is_file() and not fresh:
        record = json.loads(done.read_text())
        if record["command"] == args[1:]:
            return record
    last = run / "lerobot" / "checkpoints" / "last" / "pretrained_model"
    resume = (last / "train_config.json").is_file() and not fresh and (run / "command.json").is_file()
    resume = resume and json.loads((run / "command.json").read_text()) == args[1:]
    if resume:
        step = json.loads((last.parent / "training_state" / "training_step.json").read_text())["step"]
        command = [*entry, f"--config_path={last / 'train_config.json'}", "--resume=true"]
    else:
        shutil.rmtree(run, ignore_errors=True)
        run.mkdir(parents=True)
        (run / "command.json").write_text(json.dumps(args[1:]))
        step, command = 0, args
    log = run / ("train.log" if not resume else f"train.resume{step}.log")
    started = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.Popen(command, stdout=fh, stderr=subprocess.STDOUT, env=_env())
        code = _follow(proc, log, s.steps, log_freq, f"train seed {seed} K={k}", step)
    if code != 0:
        tail = "\n".join(log.read_text(errors="ignore").splitlines()[-20:])
        raise RuntimeError(f"lerobot-train failed (exit {code}); log {log}:\n{tail}")
    logs = sorted(run.glob("train*.log"), key=lambda p: p.stat().st_mtime)
    record = {
        "command": args[1:],
        "checkpoint": str(last),
        "seconds": time.perf_counter() - started,
        "log_freq": log_freq,
        "logs": [str(p) for p in logs],
    }
    done.write_text(json.dumps(record, indent=2))
    return record


def _env() -> dict:
    import os

    return {**os.environ, "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1")}


def evaluate_run(s: ExperimentSettings, record: dict, seed: int, k: int, out: Path, fresh: bool = False) -> dict:
    from .evaluation import evaluate, load_checkpoint, settings_for_policy

    path = out / "eval" / f"seed{seed}" / f"k{k}.json"
    spec = {"checkpoint": record["checkpoint"], "trained": record["command"], "episodes": s.eval_episodes}
    horizon = s.eval_episode_length or s.episode_length
    spec.update(n_action_steps=s.n_action_steps, episode_length=horizon)
    if path.is_file() and not fresh:
        cached = json.loads(path.read_text())
        if cached.get("spec") == spec:
            return cached
    policy, pre, post = load_checkpoint(record["checkpoint"], s.n_action_steps, s.device)
    if s.benchmark == "libero":
        results = _evaluate_libero(s, policy, pre, post, horizon)
    else:
        env = settings_for_policy(policy, horizon)
        results = evaluate(
            policy, pre, post, suite_tasks(s.suite), s.eval_episodes, env, progress=f"eval seed {seed} K={k}"
        )
    results["spec"] = spec
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2))
    return results


def _evaluate_libero(s: ExperimentSettings, policy, pre, post, horizon: int) -> dict:
    """LIBERO results, with records also in the report's shape (task name, `seed` = init state)."""
    from .libero_eval import evaluate_libero

    tasks = None if s.libero_tasks is None else list(s.libero_tasks)
    results = evaluate_libero(
        policy, pre, post, s.suite, tasks, s.eval_episodes, fast_render=s.fast_render, episode_length=horizon
    )
    results["libero_tasks"] = results["tasks"]
    for ep in results["episodes"]:
        ep["task"], ep["seed"] = f"{ep['suite']}/{ep['task_id']}", ep["init_state"]
    results["tasks"] = {f"{s.suite}/{t}": v for t, v in results["libero_tasks"].items()}
    return results


def run_experiment(s: ExperimentSettings, out: str | Path, fresh: bool = False, command: str = "") -> Path:
    """Run (or resume) every phase and write the report; return the report's path."""
    from .report import write_report

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    vlm = ensure_tiny_vlm("tiny")
    data = build_data(s, out, fresh)
    runs = []
    for seed in s.seeds:
        for k in s.registers:
            record = train(s, data, vlm, seed, k, out, fresh)
            results = evaluate_run(s, record, seed, k, out, fresh)
            runs.append({"seed": seed, "k": k, "train": record, "eval": results})
    wall = time.perf_counter() - started
    return write_report(s, runs, out / "report", wall_s=wall, command=command, data=data)

"""The main job: SmolVLA (K=0) vs RetoVLA (K>0) on any suite of the registry, end to end.

The suite (`--suite metaworld:spatial`, `libero:libero_spatial`, `toy`; see `retovla.suites`) records
the demonstrations and runs the evaluation; this module only orders the phases. Each phase is a folder
under `out/` that is reused when it was finished with the same settings:

  data/<suite key>/           scripted-expert demonstrations (LeRobotDataset)    retovla_generation.json = done
  train/seed<s>/<arm>/        lerobot-train output (checkpoints every steps/4)   done.json = done
                              (done.json records each checkpoint's step and sigmoid(g): finished
                              evaluations and the report need no checkpoint, so they outlive deleted ones)
  eval/seed<s>/<arm>.json     the last checkpoint on the suite's held-out test starts  the file = done
  eval/seed<s>/<arm>_validation_step<N>.json   every saved checkpoint on the validation starts
  eval/seed<s>/<arm>_best.json the best checkpoint on validation, on the test starts (when it is not the last)
  eval/seed<s>/<arm>_videos.json the chosen test pairs' episodes re-run with videos (`retovla.pairs`)
  report/                     report.md, report.html, plots, config.json, commands.txt   always rewritten
  report/videos/              those episodes' videos, the page's side-by-side pairs

An arm is a register count K and, for K > 0, a gate mode (`retovla.arms`): `k0`, `k2` (the paper's
scalar gate), `k2_logit`, `k2_query` with `gates=("scalar", "logit", "query")`.

The training runs go first, side by side (`ExperimentSettings.concurrent_training`: on CPU cores // train_threads
at a time, each with OMP_NUM_THREADS = train_threads), then the evaluations, one after another in one pool of
worker processes kept for the job (`parallel.EvalPool`, one worker per core by default). An interrupted
training (Ctrl-C, kill) resumes from its last checkpoint with LeRobot's own `--resume=true`; `fresh=True`
redoes everything.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm

from .arms import DEFAULT_GATE, Arm, plan_arms
from .checkpoint_evaluation import PolicySource, eval_workers, evaluate_checkpoint, save_results
from .checkpoints import best_step, record_checkpoints
from .pairs import batch_spec, record_pair_videos
from .parallel import EvalPool
from .presets import preset_settings
from .records import check_data, data_listing_path
from .report import write_report
from .suites import DataBudget, EvalRun, Suite, get_suite
from .suites.base import GENERATION_FILE
from .training import RUNNERS, TINY_POLICY_DEFAULTS, Progress, launcher, lerobot_train_command, run_lerobot_train
from .vlm_pretrain import check_vlm_folder


@dataclass
class ExperimentSettings:
    suite: str = "metaworld:spatial"  # `<suite>[:<selection>]` of the registry (retovla.suites)
    tasks: str | None = None  # a subset of the suite's tasks (LIBERO: task indices "0,3")
    suite_options: dict = field(default_factory=dict)  # the suite's own settings (its Options dataclass)
    image_size: int = 64
    episodes_per_task: int = 10  # training demonstrations per task
    action_noise: float = 0.1
    steps: int = 2000
    batch_size: int = 16
    lr: float = 5e-4
    chunk_size: int = 10
    n_action_steps: int = 5
    eval_episodes: int = 10  # held-out episodes per task
    eval_episode_length: int | None = None  # None: the suite's own
    eval_workers: int | None = None  # evaluation processes (None: one per core); the episodes do not depend on it
    # envs stepped together in one process, one policy call for all (EvalRun.batch_size); the policy's noise is
    # seeded per batch, so the episodes depend on it (recorded in each evaluation's spec when it is not 1)
    eval_batch_size: int = 1
    val_episodes: int = 5  # validation episodes per task for every saved checkpoint (0: evaluate `last` only)
    # the suite's shifts (Suite.shifts: e.g. Meta-World placement, camera) the last and the best checkpoint are
    # also evaluated under, on the same test starts: generalisation beyond the training distribution
    shifts: tuple[str, ...] = ()
    seeds: tuple[int, ...] = (0,)
    registers: tuple[int, ...] = (0, 2)
    # gate modes to compare (retovla.arms): each K > 0 trained once per mode, K = 0 once; None: one arm per K
    # with the scalar gate's names (`k2`), the gate `policy_extra` may set
    gates: tuple[str, ...] | None = None
    register_layers: str = "last"
    device: str = "cpu"
    gpus: int = 1  # > 1: data parallel over that many processes (torchrun, LeRobot 0.7's launch)
    num_workers: int = 0
    # torch threads of each training run on CPU (OMP_NUM_THREADS; 0: torch's default, one per core). The
    # result depends on it (the matmuls' reductions), so it is pinned, not taken from the machine; runs
    # train side by side, cores // train_threads at a time (docs/performance.md, "Training throughput")
    train_threads: int = 1
    policy_extra: dict = field(default_factory=dict)
    # per task, the test pairs (SmolVLA and each RetoVLA arm from one start) shown on video in report.html: up to
    # this many discordant and as many concordant ones, re-run with videos after the evaluations (0: none)
    video_pairs: int = 2
    # a VLM folder both arms start from (`retovla pretrain-vlm`: the tiny VLM pretrained on the suite's own frames),
    # with load_vlm_weights=true; None: the tiny VLM's folder, its random weights (load_vlm_weights=false)
    vlm: str | None = None

    def vlm_folder(self) -> Path:
        """The VLM folder the policies are built on: `vlm` checked (`vlm_pretrain.check_vlm_folder`), or the tiny
        VLM at its stable place (built if missing)."""
        if self.vlm is None:
            return ensure_tiny_vlm("tiny")
        return check_vlm_folder(self.vlm)

    def make_suite(self) -> Suite:
        return get_suite(self.suite, self.suite_options, self.tasks)

    def concurrent_training(self) -> int:
        """How many training runs go at once: on CPU one per `train_threads` cores, else one."""
        if self.device != "cpu" or self.gpus > 1 or self.train_threads < 1:
            return 1
        return max(1, len(os.sched_getaffinity(0)) // self.train_threads)

    def train_env(self) -> dict[str, str]:
        """The environment each training run gets on top of this one's (its thread count)."""
        return {"OMP_NUM_THREADS": str(self.train_threads)} if self.device == "cpu" and self.train_threads else {}

    def data(self) -> DataBudget:
        return DataBudget(self.episodes_per_task, self.image_size, self.action_noise)

    def eval_run(self, progress: str | None = None, shift: str | None = None) -> EvalRun:
        return EvalRun(
            self.eval_episodes,
            episode_length=self.eval_episode_length,
            batch_size=self.eval_batch_size,
            progress=progress,
            shift=shift,
        )

    def arms(self) -> list[Arm]:
        """Every arm the job trains per seed (`retovla.arms.plan_arms`), the settings checked."""
        if self.gates is not None and "register_gate" in self.policy_extra:
            raise ValueError(
                f"register_gate is set twice: by gates {','.join(self.gates)} and by policy_extra "
                f"register_gate={self.policy_extra['register_gate']!r}. Drop register_gate from policy_extra "
                "(gates sets it per arm), or drop gates to train one gate mode through policy_extra."
            )
        return plan_arms(self.registers, self.gates)


def preset(name: str, **overrides) -> ExperimentSettings:
    """The settings of a preset (`retovla.presets`: the general ones and each suite's), with `overrides`, checked."""
    s = replace(ExperimentSettings(**preset_settings(name)), **overrides)
    suite = s.make_suite()  # an unknown suite, task or option fails here, before anything runs
    s.arms()  # and so do unknown gate modes
    if s.video_pairs < 0:
        raise ValueError(f"video_pairs (--video-pairs) is a count of pairs per task, 0 for none; got {s.video_pairs}.")
    for shift in s.shifts:  # and shifts the suite does not offer
        suite.batches(s.eval_run(shift=shift))
    return s


# ------------------------------------------------------------------------------------------- phases
def build_data(s: ExperimentSettings, suite: Suite, out: Path, fresh: bool = False) -> Path:
    root = out / "data" / suite.data_key(s.data())
    if fresh:  # the run is redone: a records listing kept beside the data no longer describes it
        data_listing_path(root).unlink(missing_ok=True)
    if fresh or not (root / GENERATION_FILE).is_file():
        shutil.rmtree(root, ignore_errors=True)  # an unfinished generation is redone
        suite.build_data(root, s.data())
    check_data(root)  # the data of a run's records (retovla records): the same as its finished trainings saw
    return root


def policy_fields(s: ExperimentSettings, vlm: Path, k: int, gate: str = DEFAULT_GATE) -> dict:
    """The `--policy.*` fields of one arm; `register_gate` only off the scalar default, so the paper's arms
    keep the command lines (and hence the finished runs) of before."""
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
        # a pretrained VLM (`vlm`): LeRobot loads its weights (in bfloat16, as for SmolVLM2); only then, so the runs
        # of before keep their command lines
        **({"load_vlm_weights": True} if s.vlm is not None else {}),
        "device": s.device,
        **s.policy_extra,
        **({"register_gate": gate} if gate != DEFAULT_GATE else {}),
    }


def train(
    s: ExperimentSettings,
    suite: Suite,
    data: Path,
    vlm: Path,
    seed: int,
    k: int,
    out: Path,
    fresh: bool = False,
    gate: str = DEFAULT_GATE,
) -> dict:
    arm = Arm(k, gate)
    run = out / "train" / f"seed{seed}" / arm.name
    log_freq = max(1, min(50, s.steps // 20))
    args = lerobot_train_command(
        data,
        run / "lerobot",
        policy_fields(s, vlm, k, gate),
        repo_id=f"local/retovla_{suite.name}",
        steps=s.steps,
        batch_size=s.batch_size,
        seed=1000 + seed,
        save_freq=max(1, s.steps // 4),
        log_freq=log_freq,
        num_workers=s.num_workers,
    )
    entry = launcher(s.gpus) + args[1:3]  # [python | torchrun ...] -m retovla.frame_cache
    args = entry + args[3:]
    done = run / "done.json"
    if done.is_file() and not fresh:
        record = json.loads(done.read_text())
        if same_command(record["command"], args[1:]):
            if "saved" not in record:  # a record of before: its checkpoints' steps and gates added
                record = record_checkpoints(record)
                done.write_text(json.dumps(record, indent=2))
            return record
    last = run / "lerobot" / "checkpoints" / "last" / "pretrained_model"
    resume = (last / "train_config.json").is_file() and not fresh and (run / "command.json").is_file()
    resume = resume and same_command(json.loads((run / "command.json").read_text()), args[1:])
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
    progress = Progress(s.steps, log_freq, f"train seed {seed} {_progress_name(arm)}", step)
    run_lerobot_train(command, log_file=log, env=s.train_env(), progress=progress)
    logs = sorted(run.glob("train*.log"), key=lambda p: p.stat().st_mtime)
    record = {
        "command": args[1:],
        "env": s.train_env(),
        "concurrent": s.concurrent_training(),
        "checkpoint": str(last),
        "seconds": time.perf_counter() - started,
        "log_freq": log_freq,
        "logs": [str(p) for p in logs],
    }
    record = record_checkpoints(record)
    done.write_text(json.dumps(record, indent=2))
    return record


#: lerobot-train arguments that name folders: a relative and an absolute spelling of one folder are one run
PATH_ARGUMENTS = ("--dataset.root", "--output_dir", "--policy.vlm_model_name", "--config_path")


def same_command(recorded: list[str], args: list[str]) -> bool:
    """Whether a recorded lerobot-train command is `args`, with folder arguments compared as absolute paths
    (relative ones against the current folder), so `--out runs/x` and `--out $PWD/runs/x` reuse one training;
    LeRobot's script and the frame cache's (`training.RUNNERS`: the same batches) are one runner."""

    def absolute(arg: str) -> str:
        if arg in RUNNERS:
            return RUNNERS[0]
        key, sep, value = arg.partition("=")
        return f"{key}={Path(value).resolve()}" if sep and key in PATH_ARGUMENTS else arg

    return [absolute(a) for a in recorded] == [absolute(a) for a in args]


def same_spec(cached: dict, spec: dict) -> bool:
    """Whether a cached evaluation's spec is `spec`, its checkpoint folder and training command compared as
    absolute paths (`same_command`)."""
    cached, spec = dict(cached), dict(spec)
    if not same_command(cached.pop("trained", []), spec.pop("trained", [])):
        return False
    checkpoints = [str(Path(s.pop("checkpoint", "")).resolve()) for s in (cached, spec)]
    return checkpoints[0] == checkpoints[1] and cached == spec


def evaluate_run(
    s: ExperimentSettings,
    suite: Suite,
    checkpoint: str,
    record: dict,
    path: Path,
    run: EvalRun,
    fresh: bool = False,
    pool=None,
    batches: list | None = None,
) -> dict:
    """One checkpoint on one split (or on `batches` of its grid, with `run.videos`: `pairs.replay`), cached in
    `path` (reused when made with the same settings); in `pool` (`parallel.EvalPool`) when given."""
    spec = {"checkpoint": checkpoint, "trained": record["command"], "episodes": run.episodes, "split": run.split}
    spec.update(n_action_steps=s.n_action_steps, episode_length=s.eval_episode_length, suite=suite.spec)
    spec["noise"] = "seeded per batch"  # the grid of `Suite.batches` (results before it seeded per task)
    if run.shift is not None:  # only then: the files of before keep their spec
        spec["shift"] = run.shift
    if run.batch_size != 1:  # the policy's noise is seeded per batch: another batch size, other episodes
        spec["batch_size"] = run.batch_size
    if batches is not None:  # a re-run of some batches with videos (`pairs.replay`; where they go changes nothing)
        spec |= {"batches": batch_spec(batches), "videos": run.videos}
    if path.is_file() and not fresh:
        cached = json.loads(path.read_text())
        if same_spec(cached.get("spec", {}), spec):
            return cached  # whether or not the checkpoint is still there
    if not (Path(checkpoint) / "config.json").is_file():
        raise FileNotFoundError(
            f"The checkpoint {checkpoint} is gone and {path} holds no evaluation of it with these settings. "
            "Restore the checkpoint, or pass --fresh to train again."
        )
    source = PolicySource(checkpoint, s.n_action_steps, s.device)
    results = evaluate_checkpoint(suite, source, run, s.eval_workers, pool=pool, batches=batches)
    results["spec"] = spec
    save_results(results, path)
    return results


def _progress_name(arm: Arm) -> str:
    return f"K={arm.k}" if arm.gate == DEFAULT_GATE else f"K={arm.k} {arm.gate} gate"


def evaluate_policy(
    s: ExperimentSettings,
    suite: Suite,
    record: dict,
    seed: int,
    k: int,
    out: Path,
    fresh: bool = False,
    gate: str = DEFAULT_GATE,
    pool=None,
) -> dict:
    """The last checkpoint on the test split; with `val_episodes`, every saved checkpoint on the validation
    split and the best of them (`checkpoints.best_step`) on the test split too; each of those under every shift
    of `s.shifts` on the test starts (entry["shifts"][shift] = {"last": .., "best": ..}); in `pool` when given."""
    arm = Arm(k, gate)
    folder, name, stem = out / "eval" / f"seed{seed}", f"seed {seed} {_progress_name(arm)}", arm.name
    test = s.eval_run(progress=f"eval {name}")
    entry = {"seed": seed, "k": k, "gate": gate, "train": record}
    entry["eval"] = evaluate_run(s, suite, record["checkpoint"], record, folder / f"{stem}.json", test, fresh, pool)
    if not s.val_episodes:
        return entry | _shifted(s, suite, record, {"last": record["checkpoint"]}, folder, stem, name, fresh, pool)
    saved = {int(step): model for step, model in record["saved"].items()}  # recorded: the files may be gone
    val = replace(test, episodes=s.val_episodes, split="validation", progress=f"validation {name}")
    validation = {
        step: evaluate_run(
            s, suite, str(model), record, folder / f"{stem}_validation_step{step}.json", val, fresh, pool
        )
        for step, model in saved.items()
    }
    best, last = best_step(validation), max(saved)
    best_eval = entry["eval"]
    if best != last:
        best_eval = evaluate_run(s, suite, str(saved[best]), record, folder / f"{stem}_best.json", test, fresh, pool)
    entry |= {"validation": validation, "best": {"step": best, "last_step": last, "eval": best_eval}}
    models = {"last": record["checkpoint"], "best": str(saved[best]) if best != last else None}
    return entry | _shifted(s, suite, record, models, folder, stem, name, fresh, pool)


def _shifted(s, suite, record, models: dict, folder: Path, stem: str, name: str, fresh: bool, pool) -> dict:
    """{"shifts": {shift: {"last": result, "best": result}}} of the checkpoints `models` ({"last": folder,
    "best": folder or None when it is the last}) on the test starts under each of `s.shifts`; {} without any."""
    if not s.shifts:
        return {}
    out = {}
    for shift in s.shifts:
        run = s.eval_run(progress=f"eval {name} {shift} shift", shift=shift)
        last = evaluate_run(s, suite, models["last"], record, folder / f"{stem}_{shift}.json", run, fresh, pool)
        best = last
        if models.get("best"):
            path = folder / f"{stem}_best_{shift}.json"
            best = evaluate_run(s, suite, models["best"], record, path, run, fresh, pool)
        out[shift] = {"last": last, "best": best}
    return {"shifts": out}


def run_experiment(s: ExperimentSettings, out: str | Path, fresh: bool = False, command: str = "") -> Path:
    """Run (or resume) every phase and write the report; return the report's path."""
    out = Path(out).resolve()  # every recorded command names absolute folders
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    suite, arms = s.make_suite(), s.arms()
    vlm = s.vlm_folder()
    data = build_data(s, suite, out, fresh)
    plan = [(seed, arm) for seed in s.seeds for arm in arms]
    with ThreadPoolExecutor(max_workers=s.concurrent_training()) as pool:  # each thread waits on a lerobot-train
        records = list(pool.map(lambda p: train(s, suite, data, vlm, p[0], p[1].k, out, fresh, p[1].gate), plan))
    workers = eval_workers(s.eval_workers, s.device)  # one pool of workers for every evaluation of the job
    with EvalPool(suite, workers) if workers > 1 else contextlib.nullcontext() as pool:
        runs = [
            evaluate_policy(s, suite, record, seed, arm.k, out, fresh, gate=arm.gate, pool=pool)
            for record, (seed, arm) in zip(records, plan, strict=True)
        ]
        videos = record_pair_videos(s, suite, runs, out, evaluate_run, fresh, pool)
    wall = time.perf_counter() - started
    return write_report(s, suite, runs, out / "report", wall_s=wall, command=command, data=data, videos=videos)

"""What every suite's evaluation shares: loading a checkpoint, running the suite's grid of batches in
worker processes or as one shard of it, merging shards, the per-task summary and the one result writer
(atomic). The closed-loop rollouts themselves are the suites' (`suites/<name>/`, `Suite.rollouts`).

Every batch of the grid seeds its own noise (`Suite.batches`), so the episodes of a run do not depend on how
it is split: `workers=N`, `shard=(i, n)` + `merge_shards` and the serial run give the same records.
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

from .parallel import default_workers, evaluate_in_workers
from .stats import SE_LABEL, mean_and_standard_error, percent_points, wilson_interval


def check_checkpoint_folder(checkpoint: str | Path, or_else: str = "") -> None:
    """FileNotFoundError, naming the fix, unless `checkpoint` is a folder with a config.json (`or_else`: another
    accepted value to name in the message, such as ", or 'expert'")."""
    if not (Path(checkpoint) / "config.json").is_file():
        raise FileNotFoundError(
            f"{checkpoint} is not a policy checkpoint folder (no config.json); pass a folder such as "
            f"outputs/train/<run>/checkpoints/last/pretrained_model{or_else}."
        )


def load_checkpoint(
    checkpoint: str | Path, n_action_steps: int | None = None, device: str = "cpu", float32: bool = False
):
    """(policy, preprocessor, postprocessor) of a LeRobot checkpoint folder, any policy type; `float32` casts
    every weight to float32 (exact for bfloat16 weights; for CPUs without bfloat16 instructions)."""
    # heavy (LeRobot, torch): loaded with a checkpoint; the grid and result files need neither
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # as lerobot-eval does: plugin policy types (retovla) register themselves
    checkpoint = Path(checkpoint)
    check_checkpoint_folder(checkpoint)
    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.device = device
    cfg.pretrained_path = checkpoint
    if n_action_steps is not None:
        if not 1 <= n_action_steps <= cfg.chunk_size:
            raise ValueError(
                f"n_action_steps must be between 1 and the chunk size {cfg.chunk_size}; got {n_action_steps}."
            )
        cfg.n_action_steps = n_action_steps
    policy = get_policy_class(cfg.type).from_pretrained(checkpoint, config=cfg)
    if float32:
        policy.float()
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=str(checkpoint), preprocessor_overrides={"device_processor": {"device": device}}
    )
    return policy, pre, post


@dataclass(frozen=True)
class PolicySource:
    """What a worker loads: a checkpoint folder (or "expert": the suite's scripted expert), the actions
    executed per chunk, the torch device, the paper's register-noise test (scale; 0: off), and whether to
    cast the weights to float32 first."""

    checkpoint: str
    n_action_steps: int | None = None
    device: str = "cpu"
    register_noise: float = 0.0
    float32: bool = False

    def check(self) -> None:
        """Fail here, with the fix, rather than in a worker process."""
        config = Path(self.checkpoint) / "config.json"
        if self.checkpoint != "expert":
            check_checkpoint_folder(self.checkpoint, or_else=", or 'expert'")
        if self.register_noise and (self.checkpoint == "expert" or _registers(config) == 0):
            raise ValueError("--register-noise needs a RetoVLA checkpoint with registers (K > 0).")

    @contextlib.contextmanager
    def open(self, suite):
        """(policy, preprocessor, postprocessor), with register noise applied while open."""
        if self.checkpoint == "expert":
            yield suite.expert()
            return
        policy, pre, post = load_checkpoint(self.checkpoint, self.n_action_steps, self.device, self.float32)
        if not self.register_noise:
            yield policy, pre, post
            return
        from .register_noise import register_noise  # torch: this module loads without it

        with register_noise(policy, scale=self.register_noise, seed=None):
            yield policy, pre, post


def _registers(config: Path) -> int:
    """K of a checkpoint's config.json (0 for policies without registers)."""
    return int(json.loads(config.read_text()).get("num_register_tokens", 0) or 0)


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """ "i/n" (0 <= i < n) -> (i, n); None -> None."""
    if text is None:
        return None
    index, _, count = text.partition("/")
    try:
        i, n = int(index), int(count)
    except ValueError:
        i, n = -1, 0
    if not 0 <= i < n:
        raise ValueError(f"--shard takes i/n with 0 <= i < n (e.g. 0/4 ... 3/4); got {text!r}.")
    return i, n


def eval_workers(workers: int | None, device: str) -> int:
    """Evaluation processes: `workers`, or None: one per core on CPU, one on an accelerator."""
    return workers if workers is not None else default_workers() if device == "cpu" else 1


def evaluate_checkpoint(
    suite,
    source: PolicySource,
    run,
    workers: int | None = None,
    shard: tuple[int, int] | None = None,
    pool=None,
    batches: list | None = None,
) -> dict:
    """Evaluate `source` on the suite's grid (`suite.batches(run)`, or `batches` of it), or on shard i of n of
    it (every n-th batch from the i-th), in `workers` processes (`eval_workers`), or in the started `pool`
    (`parallel.EvalPool` of this suite, kept across evaluations); the result file's content."""
    source.check()
    batches = suite.batches(run) if batches is None else batches
    if shard is not None:
        batches = batches[shard[0] :: shard[1]]
    workers = pool.workers if pool is not None else max(1, min(eval_workers(workers, source.device), len(batches)))
    if workers == 1:
        with source.open(suite) as (policy, pre, post):
            results = suite.evaluate(policy, pre, post, run, batches)
    elif pool is not None:
        results = pool.evaluate(source, run, batches)
    else:
        results = evaluate_in_workers(suite, source, run, batches, workers)
    results |= {"checkpoint": source.checkpoint, "register_noise": source.register_noise, "workers": workers}
    results["split"] = run.split  # test, or validation (choosing a checkpoint: `checkpoints.best_checkpoint`)
    if shard is not None:
        results["shard"] = {"index": shard[0], "count": shard[1], "batches": [asdict(b) for b in batches]}
    return results


def merge_shards(shards: list[dict]) -> dict:
    """The result a single run gives, from the files of shards 0..n-1 of one evaluation (any order)."""
    if not shards or any("shard" not in s for s in shards):
        raise ValueError("merge takes the files written by `retovla evaluate --shard i/n`, one per shard.")
    count = shards[0]["shard"]["count"]
    indices = sorted(s["shard"]["index"] for s in shards)
    if indices != list(range(count)):
        raise ValueError(f"shards {indices} given; an evaluation in {count} shards needs 0..{count - 1} once each.")
    same = ("suite", "tasks", "protocol", "checkpoint", "register_noise", "split")
    for s in shards[1:]:
        differ = [k for k in same if s.get(k) != shards[0].get(k)]
        if differ or s["shard"]["count"] != count:
            raise ValueError(f"the shards are of different evaluations (they differ in {differ or ['shard count']}).")
    order = {task: i for i, task in enumerate(shards[0]["tasks"])}
    episodes = sorted((e for s in shards for e in s["episodes"]), key=lambda e: (order[e["task"]], e["start"]))
    merged = {k: shards[0].get(k) for k in same} | {"episodes": episodes, "seconds": sum(s["seconds"] for s in shards)}
    return merged | {"workers": max(s.get("workers", 1) for s in shards), "shards": count}


def summarize_tasks(records: list[dict], tasks: list[str] | tuple[str, ...] | None = None) -> dict[str, dict]:
    """Per task: successes, episodes, rate and 95% Wilson interval (records with "task" and "success")."""
    tasks = list(dict.fromkeys(r["task"] for r in records)) if tasks is None else list(tasks)
    out = {}
    for task in tasks:
        wins = [bool(r["success"]) for r in records if r["task"] == task]
        n = len(wins)
        out[task] = {
            "successes": sum(wins),
            "episodes": n,
            "rate": sum(wins) / n if n else 0.0,
            "ci95": list(wilson_interval(sum(wins), n)),
        }
    return out


def save_results(results: dict, path: str | Path) -> Path:
    """Write `results` as JSON atomically (a temporary file renamed into place): a run cut short leaves the
    previous file or none, never half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(results, indent=2, default=str))
    tmp.replace(path)
    return path


def load_results(path: str | Path) -> dict:
    """An evaluation file written by `save_results`, or a clear error naming what is wrong with it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such evaluation file; write one with `retovla evaluate`.")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err}); rerun the evaluation.") from None
    if not isinstance(data, dict) or "episodes" not in data:
        raise ValueError(f"{path} has no 'episodes' records; it is not an evaluation result.")
    return data


def results_table(per_task: dict[str, dict]) -> str:
    """Markdown table of per-task success (a `summarize_tasks` result) with 95% Wilson intervals."""
    lines = ["| Task | Success | 95% Wilson CI |", "|---|---|---|"]
    for task, r in per_task.items():
        low, high = r["ci95"]
        rate = f"{r['successes']}/{r['episodes']} ({100 * r['rate']:.0f}%)"
        lines.append(f"| {task} | {rate} | [{100 * low:.0f}%, {100 * high:.0f}%] |")
    mean, se = mean_and_standard_error([r["rate"] for r in per_task.values()])
    lines.append(f"| mean over tasks | {100 * mean:.1f}% ± {percent_points(se)} ({SE_LABEL}) | |")
    return "\n".join(lines)

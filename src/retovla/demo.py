"""The quick demo: SmolVLA (K=0) vs RetoVLA (K=2) on the toy spatial task, trained with lerobot-train.

This is the main job until the Meta-World benchmark lands. Phases, each a folder on disk and skipped
when already done with the same settings:

  tiny VLM -> toy dataset (train seed) -> lerobot-train per policy -> closed-loop rollouts on held-out
  seeds -> report.md + results.json
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm

from . import synthetic
from .stats import wilson_interval
from .training import TINY_POLICY_DEFAULTS, lerobot_train_command, run_lerobot_train


@dataclass
class DemoSettings:
    out: Path = Path("runs/demo")
    steps: int = 2000
    batch_size: int = 16
    episodes: int = 40
    frames: int = 12
    eval_episodes: int = 40
    image_size: int = 64
    seed: int = 0
    eval_seed: int = 10_000  # rollouts start from seeds the training data never used
    registers: tuple[int, ...] = (0, 2)
    fresh: bool = False
    policy: dict = field(
        default_factory=lambda: {"chunk_size": 4, "n_action_steps": 4, "optimizer_lr": 5e-4, "num_steps": 10}
    )


def _policy_fields(settings: DemoSettings, vlm: Path, k: int) -> dict:
    size = settings.image_size
    return {
        "type": "retovla",
        "vlm_model_name": str(vlm),
        "resize_imgs_with_padding": [size, size],
        "num_register_tokens": k,
        "scheduler_warmup_steps": max(1, settings.steps // 20),
        "scheduler_decay_steps": settings.steps,
        **TINY_POLICY_DEFAULTS,
        **settings.policy,
    }


def _train(settings: DemoSettings, dataset: Path, vlm: Path, k: int) -> tuple[Path, float]:
    run = settings.out / "train" / f"k{k}"
    args = lerobot_train_command(
        dataset,
        run / "lerobot",
        _policy_fields(settings, vlm, k),
        steps=settings.steps,
        batch_size=settings.batch_size,
        seed=1000 + settings.seed,
        log_freq=50,
    )
    done = run / "done.json"
    if done.is_file() and not settings.fresh:
        record = json.loads(done.read_text())
        if record["command"] == args[1:]:
            return Path(record["checkpoint"]), record["seconds"]
    shutil.rmtree(run, ignore_errors=True)  # lerobot-train refuses an existing output folder
    run.mkdir(parents=True)
    print(f"[demo] training K={k}: {' '.join(args)}")
    start = time.perf_counter()
    ckpt = run_lerobot_train(args, log_file=run / "train.log")
    seconds = time.perf_counter() - start
    done.write_text(json.dumps({"command": args[1:], "checkpoint": str(ckpt), "seconds": seconds}, indent=2))
    return ckpt, seconds


def _evaluate(settings: DemoSettings, ckpt: Path) -> list[bool]:
    import torch
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy

    policy = RetoVLAPolicy.from_pretrained(ckpt)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))

    def act(obs):
        with torch.no_grad():
            return post(policy.select_action(pre(obs)))[0].numpy()

    results = []
    torch.manual_seed(settings.eval_seed)  # the flow-matching noise: a rerun gives the same rollouts
    rng_seeds = range(settings.eval_seed, settings.eval_seed + settings.eval_episodes)
    for seed in rng_seeds:  # one episode per seed; reset the action queue between episodes
        policy.reset()
        results += synthetic.rollout_success(
            act, episodes=1, frames=settings.frames, image_size=settings.image_size, seed=seed, progress=False
        )
    return results


def run_demo(settings: DemoSettings) -> Path:
    """Run every phase (reusing finished ones) and return the report's path."""
    started = time.perf_counter()
    settings.out.mkdir(parents=True, exist_ok=True)
    vlm = ensure_tiny_vlm("tiny")
    dataset = settings.out / "data" / f"toy_s{settings.seed}_e{settings.episodes}_f{settings.frames}"
    if settings.fresh or not (dataset / "meta" / "info.json").is_file():
        shutil.rmtree(dataset, ignore_errors=True)
        synthetic.make_toy_dataset(dataset, settings.episodes, settings.frames, settings.image_size, seed=settings.seed)
    rows = []
    for k in settings.registers:
        ckpt, seconds = _train(settings, dataset, vlm, k)
        successes = _evaluate(settings, ckpt)
        n, s = len(successes), sum(successes)
        low, high = wilson_interval(s, n)
        rows.append({"K": k, "successes": s, "episodes": n, "rate": s / n, "ci95": [low, high], "train_s": seconds})
        print(f"[demo] K={k}: {s}/{n} successes, 95% CI [{low:.2f}, {high:.2f}]")
    results = {"settings": {**asdict(settings), "out": str(settings.out)}, "rows": rows}
    results["wall_s"] = time.perf_counter() - started
    (settings.out / "results.json").write_text(json.dumps(results, indent=2))
    report = settings.out / "report.md"
    lines = [
        "# RetoVLA quick demo: toy spatial task",
        "",
        "SmolVLA (K=0) and RetoVLA (K=2) on the offline tiny VLM, trained with `lerobot-train` on "
        f"{settings.episodes} scripted episodes for {settings.steps} steps (batch {settings.batch_size}), "
        f"evaluated closed-loop on {settings.eval_episodes} held-out starts (seeds from {settings.eval_seed}).",
        "This is a smoke-scale run, not the paper's benchmark; its intervals are wide.",
        "",
        "| Policy | K | Success | 95% Wilson CI | Train time (s) |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        name = "SmolVLA" if row["K"] == 0 else "RetoVLA"
        low, high = row["ci95"]
        lines.append(
            f"| {name} | {row['K']} | {row['successes']}/{row['episodes']} ({100 * row['rate']:.0f}%) "
            f"| [{100 * low:.0f}%, {100 * high:.0f}%] | {row['train_s']:.0f} |"
        )
    lines += ["", f"Wall time of this invocation: {results['wall_s']:.0f} s."]
    report.write_text("\n".join(lines) + "\n")
    return report

"""The scripted LIBERO expert's success per task, by LIBERO's own predicate, without writing a dataset.

    .venv/bin/python benchmarks/libero_expert_rates.py libero_goal:0:0,1,2 libero_10:3:0,1 > rates.jsonl

Each argument is `suite:task:seeds`. Every episode runs through the generator's own path
(`demos.run_expert_episode`: LIBERO's random placement from the training seed, never a benchmark init
state) at 64 px with fast rendering; one JSON line per episode gives `success` (LeRobot's `is_success`,
i.e. LIBERO's `check_success()`), `predicate_at_end` (`check_success()` asked again after the episode),
the steps, or `refused` with the expert's reason.

    .venv/bin/python benchmarks/libero_expert_rates.py --out rates libero_spatial:0:0-19 libero_goal:5:0-19

writes each task's lines to `rates/<suite>_<task>.jsonl` instead, skipping the seeds that file holds
already, so an interrupted run goes on where it stopped when started again.

    .venv/bin/python benchmarks/libero_expert_rates.py --seeds 100-109 --out heldout libero_goal:3 libero_10

`--seeds` gives the seeds of every argument that names none: `suite:task`, or a whole `suite` (each of its
tasks); an argument's own seeds (`suite:task:seeds`) still win.

    .venv/bin/python benchmarks/libero_expert_rates.py --table rates/*.jsonl > rates.md

prints the per-task table of such lines (several files, one task per file or mixed): successes / attempts
by LIBERO's predicate with the 95% Wilson interval, the seeds that failed, the mean steps of the successes,
and whether the rate reaches the issue's 90%; a seed run twice counts once (its last line).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from retovla.suites.libero.demos import run_expert_episode
from retovla.suites.libero.env import make_env
from retovla.suites.libero.expert import UnsupportedTaskError


def episodes(suite: str, task: int, seeds: list[int]):
    """One row (dict) per episode of `task` of `suite`, from each training seed's random placement."""
    env = make_env(suite, task, image_size=64, init_states=False, fast_render=True)
    try:
        for seed in seeds:
            started, row = time.perf_counter(), {"suite": suite, "task": task, "seed": seed}
            try:
                _, _, success, steps = run_expert_episode(env, seed)
                row.update(success=bool(success), predicate_at_end=bool(env.problem._check_success()), steps=steps)
            except UnsupportedTaskError as why:
                row["refused"] = str(why)
            row.update(language=env.task_description, seconds=round(time.perf_counter() - started, 1))
            yield row
    finally:
        env.close()


def read_rows(paths: list[str]) -> list[dict]:
    """The episode lines of the files (LIBERO prints other lines to stdout, and a killed run leaves half a line)."""
    rows = []
    for path in paths:
        for line in Path(path).read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(row, dict) and "seed" in row:
                rows.append(row)
    return rows


def rate_table(rows: list[dict]) -> str:
    """Markdown: one line per (suite, task) of episode lines, in suite then task order."""
    from retovla.stats import wilson_interval

    by_task: dict[tuple[str, int], dict[int, dict]] = {}
    for row in rows:
        by_task.setdefault((row["suite"], row["task"]), {})[row["seed"]] = row  # a rerun seed: its last line
    lines = [
        "| Suite / task | Instruction | Successes / attempts | 95% CI | >= 90% | Failed seeds | Mean steps (won) |",
        "|---|---|---|---|---|---|---|",
    ]
    for (suite, task), seeds in sorted(by_task.items()):
        name, language = f"{suite.removeprefix('libero_')}/{task}", next(iter(seeds.values()))["language"]
        refused = [r["refused"] for r in seeds.values() if "refused" in r]
        if refused:
            lines.append(f"| {name} | {language} | refused | | no | | {refused[0]} |")
            continue
        wins = [r["steps"] for r in seeds.values() if r["success"]]
        low, high = wilson_interval(len(wins), len(seeds))
        failed = ",".join(str(s) for s, r in sorted(seeds.items()) if not r["success"]) or "none"
        steps = f"{sum(wins) / len(wins):.0f}" if wins else ""
        enough = "yes" if len(wins) >= 0.9 * len(seeds) else "no"
        ci = f"[{100 * low:.0f}%, {100 * high:.0f}%]"
        lines.append(f"| {name} | {language} | {len(wins)}/{len(seeds)} | {ci} | {enough} | {failed} | {steps} |")
    return "\n".join(lines) + "\n"


def seed_list(text: str) -> list[int]:
    """`0,1,2` or `0-19` or a mix (`0-4,7`) -> the seeds in order."""
    seeds = []
    for part in text.split(","):
        first, _, last = part.partition("-")
        seeds += range(int(first), int(last or first) + 1)
    return seeds


def task_spec(text: str, seeds: list[int] | None = None) -> list[tuple[str, int, list[int]]]:
    """`suite:task:seeds` -> [(suite, task, seeds)], e.g. `libero_goal:0:0,1,2` or `libero_goal:0:0-19`; with
    `seeds` (`--seeds`) also `suite:task`, and `suite` alone for each of its tasks."""
    parts = text.split(":")
    try:
        if len(parts) == 3:
            return [(parts[0], int(parts[1]), seed_list(parts[2]))]
        if seeds and len(parts) == 2:
            return [(parts[0], int(parts[1]), seeds)]
        if seeds and len(parts) == 1 and parts[0]:
            from retovla.suites.libero.env import task_languages

            return [(parts[0], task, seeds) for task in range(len(task_languages(parts[0])))]
        raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not suite:task:seeds (e.g. libero_goal:0:0,1,2 or libero_goal:0:0-19: the task's index,"
            " then seeds, comma-separated or as a range; with --seeds also suite:task or suite)"
        ) from None


def run_to_folder(out: Path, suite: str, task: int, seeds: list[int]) -> None:
    """Append the episodes of the seeds `out/<suite>_<task>.jsonl` does not hold yet to that file."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{suite}_{task}.jsonl"
    done = {row["seed"] for row in read_rows([str(path)])} if path.exists() else set()
    todo = [seed for seed in seeds if seed not in done]
    if todo:
        with path.open("a") as file:
            if path.stat().st_size and not path.read_text().endswith("\n"):
                file.write("\n")  # a killed run's half line stays a line of its own, skipped when read
            for row in episodes(suite, task, todo):
                file.write(json.dumps(row) + "\n")
                file.flush()


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("specs", nargs="*", metavar="suite:task:seeds", help="episodes to run")
    p.add_argument("--seeds", type=seed_list, metavar="SEEDS", help="seeds of the arguments naming none (100-109)")
    p.add_argument("--table", nargs="+", metavar="FILE", help="print the rate table of these JSON-line files instead")
    p.add_argument(
        "--out", type=Path, metavar="DIR", help="append to DIR/<suite>_<task>.jsonl, skipping seeds it holds already"
    )
    args = p.parse_args(argv)
    if bool(args.specs) == bool(args.table):
        p.error("give either suite:task:seeds arguments (run episodes) or --table FILE ... (print their table)")
    try:
        args.specs = [spec for text in args.specs for spec in task_spec(text, args.seeds)]
    except argparse.ArgumentTypeError as why:
        p.error(str(why))
    return args


if __name__ == "__main__":
    args = parse_args()
    if args.table:
        print(rate_table(read_rows(args.table)), end="")
    for spec in args.specs:
        if args.out:
            run_to_folder(args.out, *spec)
            continue
        for row in episodes(*spec):
            print(json.dumps(row), flush=True)

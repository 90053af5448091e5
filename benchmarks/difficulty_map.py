"""The difficulty map: how far SmolVLA (K = 0) gets on a candidate task set at a CPU budget (issue 34).

    .venv/bin/python benchmarks/difficulty_map.py run --name mw-precision-64 \
        --suite metaworld:pick-place-v3,peg-insert-side-v3 --option episode_length=200 \
        --image-size 64 --episodes 20 --steps 10000 --out runs/map
    .venv/bin/python benchmarks/difficulty_map.py report runs/map --record docs/results/difficulty_map.jsonl

`run` is one candidate, through the main job's own phases (`retovla.experiment`: the suite's scripted-expert
demos, lerobot-train through the frame cache at one thread, K = 0 only), then closed-loop episodes on the
suite's **validation** starts (never a test or training start: the map chooses the tasks of a comparison
whose test starts it must not have seen). The last checkpoint gets `--val-episodes` per task, the middle one
`--curve-episodes` (more steps, or not). Every phase is reused when rerun with the same settings, so an
interrupted candidate resumes. Two candidates at once fill the 2 cores (one training thread, one evaluation
worker each); run no other heavy job beside them.

`report` gathers the finished candidates into one JSONL record per (candidate, task) and prints the
markdown table of docs/benchmark.md ("The difficulty map"): task, demos, steps, image size, success with its
95% Wilson interval, the phases' minutes, and the machine.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from retovla import machine
from retovla.experiment import ExperimentSettings, build_data, evaluate_run, train
from retovla.stats import wilson_interval
from retovla.suites import EvalRun


def options(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise SystemExit(f"--option {pair!r}: write KEY=VALUE, e.g. episode_length=200")
        out[key] = int(value) if value.isdigit() else value
    return out


def run_candidate(a: argparse.Namespace) -> Path:
    from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm

    s = ExperimentSettings(
        suite=a.suite,
        tasks=a.tasks,
        suite_options=options(a.option),
        image_size=a.image_size,
        episodes_per_task=a.episodes,
        action_noise=a.action_noise,
        steps=a.steps,
        registers=(0,),
        eval_workers=1,
        n_action_steps=a.n_action_steps,
        chunk_size=a.chunk_size,
    )
    out = Path(a.out).resolve() / a.name
    suite, times = s.make_suite(), {}
    started = time.perf_counter()
    data = build_data(s, suite, out)
    times["data_s"] = time.perf_counter() - started
    record = train(s, suite, data, ensure_tiny_vlm("tiny"), 0, 0, out)
    times["train_s"] = record["seconds"]
    saved = {int(step): model for step, model in record["saved"].items()}
    last, middle = max(saved), sorted(saved)[len(saved) // 2 - 1]
    evals = {}
    for step, episodes in ((last, a.val_episodes), (middle, a.curve_episodes)):
        if not episodes:
            continue
        run = EvalRun(episodes, split="validation", progress=f"{a.name} step {step}")
        started = time.perf_counter()
        path = out / "eval" / f"k0_validation_step{step}.json"
        evals[step] = evaluate_run(s, suite, str(saved[step]), record, path, run)
        times[f"eval_step{step}_s"] = time.perf_counter() - started
    summary = {
        "name": a.name,
        "suite": a.suite,
        "tasks": suite.tasks(),
        "options": s.suite_options,
        "image_size": s.image_size,
        "demos_per_task": s.episodes_per_task,
        "action_noise": s.action_noise,
        "steps": s.steps,
        "chunk_size": s.chunk_size,
        "n_action_steps": s.n_action_steps,
        "split": "validation",
        "last_step": last,
        "per_step": {str(step): per_task(r["episodes"]) for step, r in evals.items()},
        "seconds": times,
        "data": json.loads((Path(data) / "retovla_generation.json").read_text()).get("report"),
        "machine": machine.describe(),
    }
    path = out / "map.json"
    path.write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: summary[k] for k in ("name", "per_step", "seconds")}, indent=1))
    return path


def per_task(episodes: list[dict]) -> dict[str, dict]:
    tasks: dict[str, list[bool]] = {}
    for e in episodes:
        tasks.setdefault(e["task"], []).append(bool(e["success"]))
    return {t: {"successes": sum(v), "episodes": len(v)} for t, v in tasks.items()}


def rows(summary: dict) -> list[dict]:
    """One row per task of a finished candidate: the last checkpoint's validation success, the middle's."""
    steps = sorted(summary["per_step"], key=int)
    last = summary["per_step"][str(summary["last_step"])]
    out = []
    for task, cell in last.items():
        k, n = cell["successes"], cell["episodes"]
        low, high = wilson_interval(k, n)
        middle = {s: summary["per_step"][s][task] for s in steps if int(s) != summary["last_step"]}
        out.append(
            {
                "candidate": summary["name"],
                "task": task,
                "demos": summary["demos_per_task"],
                "steps": summary["steps"],
                "image_size": summary["image_size"],
                "options": summary["options"],
                "split": summary["split"],
                "successes": k,
                "episodes": n,
                "rate": k / n,
                "wilson95": [low, high],
                "earlier": {s: c["successes"] / c["episodes"] for s, c in middle.items()},
                "minutes": {key: round(v / 60, 1) for key, v in summary["seconds"].items()},
                "machine": summary["machine"],
            }
        )
    return out


def report(a: argparse.Namespace) -> None:
    found = [json.loads(p.read_text()) for p in sorted(Path(a.folder).glob("*/map.json"))]
    table = [r for s in found for r in rows(s)]
    if a.record:
        Path(a.record).write_text("".join(json.dumps(r) + "\n" for r in table))
    print("| candidate | task | demos | steps | px | SmolVLA success (validation) [95% CI] | earlier checkpoint |")
    print("|---|---|---|---|---|---|---|")
    for r in table:
        earlier = ", ".join(f"{v:.0%} at {s}" for s, v in r["earlier"].items()) or "-"
        low, high = r["wilson95"]
        print(
            f"| {r['candidate']} | {r['task']} | {r['demos']} | {r['steps']} | {r['image_size']} | "
            f"{r['successes']}/{r['episodes']} ({r['rate']:.0%}) [{low:.0%}, {high:.0%}] | {earlier} |"
        )
    for s in found:
        minutes = ", ".join(f"{k[:-2]} {v / 60:.1f}" for k, v in s["seconds"].items())
        print(f"\n{s['name']}: minutes {minutes}; {s['machine']}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="train and measure one candidate (resumable)")
    r.add_argument("--name", required=True, help="the candidate's folder under --out")
    r.add_argument("--suite", required=True, help="SUITE[:SELECTION], as retovla run takes it")
    r.add_argument("--tasks", default=None, help="some of the suite's tasks")
    r.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="a suite option, repeatable")
    r.add_argument("--image-size", type=int, default=64)
    r.add_argument("--episodes", type=int, default=20, help="scripted demonstrations per task")
    r.add_argument("--action-noise", type=float, default=0.1)
    r.add_argument("--steps", type=int, default=10000, help="training steps")
    r.add_argument("--chunk-size", type=int, default=10)
    r.add_argument("--n-action-steps", type=int, default=5)
    r.add_argument("--val-episodes", type=int, default=20, help="validation episodes per task, last checkpoint")
    r.add_argument("--curve-episodes", type=int, default=10, help="... at the middle checkpoint (0: none)")
    r.add_argument("--out", default="runs/map")
    p = sub.add_parser("report", help="the table of the finished candidates")
    p.add_argument("folder", help="the --out of the runs")
    p.add_argument("--record", default=None, help="write the rows as JSONL here (docs/results/...)")
    a = parser.parse_args(argv)
    run_candidate(a) if a.command == "run" else report(a)


if __name__ == "__main__":
    main()

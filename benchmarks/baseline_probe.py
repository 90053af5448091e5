"""Does SmolVLA (K=0) learn a suite at a budget? The main job's own phases, for the baseline alone; and the
difficulty map built from such probes (issue 34).

    .venv/bin/python benchmarks/baseline_probe.py --suite sim:pick_place --episodes 30 --steps 3000 \\
        --eval-episodes 10 --horizons 5,1,10 --out runs/probe_pick
    .venv/bin/python benchmarks/baseline_probe.py --suite metaworld:pick-place-v3,peg-insert-side-v3 \\
        --option episode_length=200 --episodes 20 --steps 10000 --split validation --eval-episodes 20 \\
        --earlier-episodes 10 --eval-workers 1 --batch-size 10 --out runs/map/mw-precision-64px
    .venv/bin/python benchmarks/baseline_probe.py --table runs/map/* --record docs/results/difficulty_map.jsonl

Before a comparison is worth its hours, its baseline has to get off zero: this trains K=0 once
(`experiment.build_data` and `experiment.train`, so the data, the lerobot-train command and the resume
rules are the main job's) and evaluates the last checkpoint at each execution horizon (`n_action_steps`; the
policy replans after that many actions), reusing finished phases under `--out` as the main job does, so an
interrupted probe resumes. `--split validation` evaluates on the suite's validation starts instead of its test
starts: a probe that chooses the tasks of a later comparison must not see that comparison's test starts.
`--earlier-episodes N` also evaluates the middle saved checkpoint (would more steps help?). Prints one JSON
line per horizon: successes and episodes per task, the training seconds and the last logged loss; writes
them, the settings, the phases' seconds and the machine to OUT/probe.json.

`--table FOLDER...` gathers finished probes into the difficulty map (docs/benchmark.md): one row per task
(demos, steps, image size, success with its 95% Wilson interval, the earlier checkpoint's), as markdown, and
with `--record` as JSONL. Two probes at once fill 2 cores with `--eval-workers 1` (one training thread each);
run no other heavy job beside them.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", help="<suite>[:<selection>], e.g. sim:pick_place, libero:libero_spatial")
    p.add_argument("--tasks", default=None, help="a subset of the suite's tasks (LIBERO: indices, e.g. 0)")
    p.add_argument("--preset", default="default", help="the main job's preset the other settings start from")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="a suite option, repeatable")
    p.add_argument("--episodes", type=int, default=None, help="training demonstrations per task")
    p.add_argument("--action-noise", type=float, default=None, help="DART noise of the demonstrations")
    p.add_argument("--steps", type=int, default=None, help="training steps")
    p.add_argument("--image-size", type=int, default=None, help="camera image size in px")
    p.add_argument("--eval-episodes", type=int, default=None, help="episodes per task of the last checkpoint")
    p.add_argument("--split", choices=("test", "validation"), default="test", help="the starts evaluated on")
    p.add_argument("--earlier-episodes", type=int, default=0, help="episodes per task of the middle checkpoint")
    p.add_argument("--eval-workers", type=int, default=None, help="evaluation processes (default: the preset's)")
    p.add_argument("--batch-size", type=int, default=1, help="envs stepped together, one policy call for all")
    p.add_argument(
        "--horizons", default=None, help="n_action_steps values to evaluate, e.g. 5,1,10 (default: the preset's)"
    )
    p.add_argument(
        "--vlm",
        default=None,
        metavar="DIR",
        help="a VLM folder to start from (`retovla pretrain-vlm`), load_vlm_weights=true (default: the tiny VLM)",
    )
    p.add_argument("--out", help="the probe's folder (finished phases in it are reused)")
    p.add_argument("--table", nargs="+", metavar="FOLDER", help="print the map of these finished probes instead")
    p.add_argument("--record", default=None, help="with --table: write its rows as JSONL to this file")
    args = p.parse_args(argv)
    if not args.table and not (args.suite and args.out):
        p.error("a probe needs --suite and --out (or give --table FOLDER... to print finished probes)")
    return args


def settings(args: argparse.Namespace):
    from retovla.experiment import preset
    from retovla.presets import preset_settings
    from retovla.suite_args import parse_options

    given = {"episodes_per_task": args.episodes, "steps": args.steps, "image_size": args.image_size}
    given |= {"eval_episodes": args.eval_episodes, "action_noise": args.action_noise}
    given |= {"eval_workers": args.eval_workers, "vlm": args.vlm}
    if args.option:
        given["suite_options"] = preset_settings(args.preset).get("suite_options", {}) | parse_options(args.option)
    overrides = {key: value for key, value in given.items() if value is not None}
    return preset(args.preset, suite=args.suite, tasks=args.tasks, val_episodes=0, **overrides)


def last_loss(record: dict) -> float | None:
    from retovla.report import training_curves

    loss = training_curves(record).get("loss", {})
    return loss[max(loss)] if loss else None


def eval_path(out: Path, split: str, step: int | None, horizon: int, default_horizon: int) -> Path:
    """The main job's names where they exist (`k0_validation_step<N>`), `_horizon<h>` off its horizon."""
    if split == "test":
        name = "k0" + (f"_step{step}" if step is not None else "") + f"_horizon{horizon}"
    else:
        name = f"k0_validation_step{step}" + (f"_horizon{horizon}" if horizon != default_horizon else "")
    return out / "eval" / f"{name}.json"


def probe(args: argparse.Namespace) -> list[dict]:
    from retovla import machine
    from retovla.checkpoint_evaluation import summarize_tasks
    from retovla.experiment import build_data, evaluate_run, train
    from retovla.suites.base import GENERATION_FILE

    s, out = settings(args), Path(args.out).resolve()
    suite = s.make_suite()
    data = build_data(s, suite, out)
    seconds = {"data": json.loads((data / GENERATION_FILE).read_text())["seconds"]}  # when each phase ran
    record = train(s, suite, data, s.vlm_folder(), 0, 0, out)  # training seed 0, K = 0
    seconds["training"] = record["seconds"]
    saved = {int(step): model for step, model in record["saved"].items()}
    last, middle = max(saved), sorted(saved)[max(0, len(saved) // 2 - 1)]
    horizons = [int(h) for h in args.horizons.split(",")] if args.horizons else [s.n_action_steps]
    plan = [(last, h, s.eval_episodes) for h in horizons]
    plan += [(middle, h, args.earlier_episodes) for h in horizons if args.earlier_episodes and middle != last]
    rows = []
    for step, horizon, episodes in plan:
        at = replace(s, n_action_steps=horizon)
        run = replace(at.eval_run(f"eval step {step} horizon {horizon}"), episodes=episodes, split=args.split)
        run = replace(run, batch_size=args.batch_size)
        at_step = None if step == last and args.split == "test" else step  # the names of before for the test split
        path = eval_path(out, args.split, at_step, horizon, s.n_action_steps)
        results = evaluate_run(at, suite, str(saved[step]), record, path, run)
        seconds[path.stem] = results["seconds"]
        per_task = summarize_tasks(results["episodes"], suite.tasks())
        rows.append(
            {
                "suite": suite.spec,
                "step": step,
                "n_action_steps": horizon,
                "split": args.split,
                "per_task": {task: f"{r['successes']}/{r['episodes']}" for task, r in per_task.items()},
                "training_seconds": round(record["seconds"], 1),
                "last_loss": last_loss(record),
            }
        )
    budget = {"demos_per_task": s.episodes_per_task, "action_noise": s.action_noise, "steps": s.steps}
    budget |= {"image_size": s.image_size, "batch_size": s.batch_size, "suite_options": s.suite_options}
    budget |= {"eval_batch_size": args.batch_size}
    if s.vlm is not None:  # only then: the probes of before keep their budget
        budget["vlm"] = str(s.vlm_folder())
    summary = {"name": out.name, "budget": budget, "rows": rows, "seconds": seconds, "machine": machine.describe()}
    (out / "probe.json").write_text(json.dumps(summary, indent=2))
    return rows


def map_rows(summary: dict) -> list[dict]:
    """One row per task of a finished probe: its last checkpoint at the first horizon, the same checkpoint at the
    other horizons evaluated, and its earlier checkpoint."""
    from retovla.stats import wilson_interval

    rows = summary["rows"]
    last = max(r["step"] for r in rows)
    first = next(r for r in rows if r["step"] == last)
    earlier = [r for r in rows if r["step"] != last and r["n_action_steps"] == first["n_action_steps"]]
    horizons = [r for r in rows if r["step"] == last and r is not first]
    out = []
    for task, cell in first["per_task"].items():
        k, n = (int(x) for x in cell.split("/"))
        out.append(
            {
                "probe": summary["name"],
                "task": task,
                **summary["budget"],
                "n_action_steps": first["n_action_steps"],
                "split": first["split"],
                "successes": k,
                "episodes": n,
                "wilson95": list(wilson_interval(k, n)),
                "earlier": {str(r["step"]): r["per_task"][task] for r in earlier},
                "other_horizons": {str(r["n_action_steps"]): r["per_task"][task] for r in horizons},
                "minutes": {key: round(v / 60, 1) for key, v in summary["seconds"].items()},
                "machine": summary["machine"],
            }
        )
    return out


def table(folders: list[str], record: str | None = None) -> str:
    found = [Path(f) / "probe.json" for f in folders]
    missing = [str(p) for p in found if not p.is_file()]
    if missing:
        raise SystemExit(f"No finished probe in {', '.join(missing)}: run the probe there first (it resumes).")
    summaries = [json.loads(p.read_text()) for p in found]
    rows = [row for s in summaries for row in map_rows(s)]
    if record:
        Path(record).write_text("".join(json.dumps(r) + "\n" for r in rows))
    lines = ["| probe | task | demos | steps | px | horizon | SmolVLA success [95% CI] | other horizons | earlier |"]
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        low, high = r["wilson95"]
        earlier = ", ".join(f"{cell} at {step}" for step, cell in r["earlier"].items()) or "-"
        others = ", ".join(f"{cell} at {h}" for h, cell in r.get("other_horizons", {}).items()) or "-"
        lines.append(
            f"| {r['probe']} | {r['task']} | {r['demos_per_task']} | {r['steps']} | {r['image_size']} | "
            f"{r['n_action_steps']} | {r['successes']}/{r['episodes']} ({r['successes'] / r['episodes']:.0%}) "
            f"[{low:.0%}, {high:.0%}] | {others} | {earlier} |"
        )
    for s in summaries:
        minutes = ", ".join(f"{key} {v / 60:.1f}" for key, v in s["seconds"].items())
        lines.append(f"\n{s['name']} ({s['rows'][0]['split']} starts): minutes {minutes}; {s['machine']}")
    return "\n".join(lines)


if __name__ == "__main__":
    arguments = parse_args()
    if arguments.table:
        print(table(arguments.table, arguments.record))
    else:
        for row in probe(arguments):
            print(json.dumps(row), flush=True)
